//! The index's unit tests.
use std::sync::OnceLock;
use std::time::Instant;

use rand::Rng;

use std::path::Path;

use super::*;
use crate::simd::dot;
use crate::tensorfile::{Kind, Tensor, TensorFile};

const N: usize = 20_000;
const DIM: usize = 64;
const QUERIES: usize = 100;

fn gauss(rng: &mut ChaCha8Rng) -> f32 {
    let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
    ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
}

fn normalise(x: &mut [f32]) {
    let n = dot(x, x).sqrt();
    x.iter_mut().for_each(|v| *v /= n);
}

/// `n` unit vectors around `clusters` random unit centres, with noise of norm
/// about `noise` before normalisation.
fn clustered(n: usize, dim: usize, clusters: usize, noise: f32, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut centres = vec![0f32; clusters * dim];
    for c in centres.chunks_exact_mut(dim) {
        c.iter_mut().for_each(|v| *v = gauss(&mut rng));
        normalise(c);
    }
    let scale = noise / (dim as f32).sqrt();
    let mut out = vec![0f32; n * dim];
    for x in out.chunks_exact_mut(dim) {
        let c = rng.random_range(0..clusters);
        for (v, &cv) in x.iter_mut().zip(&centres[c * dim..(c + 1) * dim]) {
            *v = cv + scale * gauss(&mut rng);
        }
        normalise(x);
    }
    out
}

struct Fixture {
    data: Vec<f32>,
    queries: Vec<f32>,
    index: Index,
}

/// One trained and filled index shared by the tests (training is the slow part).
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let mut all = clustered(N + QUERIES, DIM, 300, 0.6, 1);
        let queries = all.split_off(N * DIM);
        let t = Instant::now();
        let mut index = Index::train(&all, DIM, &IndexParams { pq_bytes: 16, ..Default::default() }).unwrap();
        let trained = t.elapsed();
        index.add(&all, 0).unwrap();
        eprintln!("fixture: {} lists, trained in {trained:.2?}, added in {:.2?}", index.lists(), t.elapsed() - trained);
        Fixture { data: all, queries, index }
    })
}

/// Exact top `k` rows of `data` by inner product with `q`, (score desc, row asc).
fn exact_top(data: &[f32], dim: usize, q: &[f32], k: usize) -> Vec<u32> {
    let mut all: Vec<(f32, u32)> = data.chunks_exact(dim).enumerate().map(|(i, x)| (dot(q, x), i as u32)).collect();
    all.sort_unstable_by(rank);
    all.iter().take(k).map(|p| p.1).collect()
}

/// The candidates re-ranked exactly, top `k` rows.
fn rerank(data: &[f32], dim: usize, q: &[f32], cands: &[(u32, f32)], k: usize) -> Vec<u32> {
    let mut s: Vec<(f32, u32)> =
        cands.iter().map(|&(r, _)| (dot(q, &data[r as usize * dim..(r as usize + 1) * dim]), r)).collect();
    s.sort_unstable_by(rank);
    s.iter().take(k).map(|p| p.1).collect()
}

fn recall(f: &Fixture, index: &Index, params: &SearchParams) -> (f64, usize) {
    let (mut scratch, mut out) = (SearchScratch::default(), Vec::new());
    let (mut hits, mut returned) = (0, 0);
    for q in f.queries.chunks_exact(DIM) {
        index.search(q, params, &mut scratch, &mut out);
        returned = returned.max(out.len());
        assert!(out.windows(2).all(|w| rank(&(w[0].1, w[0].0), &(w[1].1, w[1].0)).is_lt()), "not sorted");
        let truth = exact_top(&f.data, DIM, q, 10);
        let got = rerank(&f.data, DIM, q, &out, 10);
        hits += truth.iter().filter(|t| got.contains(t)).count();
    }
    (hits as f64 / (10 * QUERIES) as f64, returned)
}

fn bits(v: &[(u32, f32)]) -> Vec<(u32, u32)> {
    v.iter().map(|&(r, s)| (r, s.to_bits())).collect()
}

fn all_results(index: &Index, queries: &[f32], params: &SearchParams) -> Vec<Vec<(u32, u32)>> {
    let (mut scratch, mut out) = (SearchScratch::default(), Vec::new());
    queries
        .chunks_exact(index.dim())
        .map(|q| {
            index.search(q, params, &mut scratch, &mut out);
            bits(&out)
        })
        .collect()
}

#[test]
fn recall_after_exact_rerank() {
    let f = fixture();
    assert_eq!(f.index.len(), N);
    assert_eq!(f.index.list_sizes().iter().sum::<usize>(), N);
    let (r, returned) = recall(f, &f.index, &SearchParams { nprobe: 16, candidates: 200 });
    eprintln!("recall@10 after re-rank, nprobe 16, 200 candidates: {r:.3}");
    assert!(r >= 0.95, "recall {r}");
    assert_eq!(returned, 200);
    // With no more candidates than the re-rank keeps, recall is the PQ estimate's
    // own ranking quality: this catches a broken table or code even where the
    // coarse lists alone would find the neighbours.
    let (r, _) = recall(f, &f.index, &SearchParams { nprobe: 16, candidates: 10 });
    eprintln!("recall@10 of the PQ estimate alone: {r:.3}");
    assert!(r >= 0.5, "recall {r} with 10 candidates");
    let (r, returned) = recall(f, &f.index, &SearchParams { nprobe: f.index.lists(), candidates: N });
    assert_eq!(r, 1.0);
    assert_eq!(returned, N);
}

#[test]
fn search_edge_cases() {
    let f = fixture();
    let (mut scratch, mut out) = (SearchScratch::default(), vec![(7, 7.0)]);
    let q = &f.queries[..DIM];
    f.index.search(q, &SearchParams { nprobe: 0, candidates: 10 }, &mut scratch, &mut out);
    assert!(out.is_empty());
    f.index.search(q, &SearchParams { nprobe: 4, candidates: 0 }, &mut scratch, &mut out);
    assert!(out.is_empty());
    f.index.empty_like().search(q, &SearchParams::default(), &mut scratch, &mut out);
    assert!(out.is_empty());
    // nprobe beyond the lists is all lists.
    f.index.search(q, &SearchParams { nprobe: usize::MAX, candidates: 3 }, &mut scratch, &mut out);
    assert_eq!(out.len(), 3);
}

#[test]
fn pq_reconstruction() {
    let f = fixture();
    let mut mean = vec![0f64; DIM];
    for x in f.data.chunks_exact(DIM) {
        mean.iter_mut().zip(x).for_each(|(m, &v)| *m += v as f64 / N as f64);
    }
    let var: f64 = f
        .data
        .chunks_exact(DIM)
        .map(|x| x.iter().zip(&mean).map(|(&v, m)| (v as f64 - m).powi(2)).sum::<f64>())
        .sum::<f64>()
        / N as f64;
    let mse: f64 = f
        .data
        .chunks_exact(DIM)
        .enumerate()
        .map(|(i, x)| crate::simd::sq_dist(x, &f.index.decode(i as u32).unwrap()) as f64)
        .sum::<f64>()
        / N as f64;
    eprintln!("PQ reconstruction: mse {mse:.4}, data variance {var:.4}");
    assert!(mse < 0.1 * var, "mse {mse} variance {var}");
    assert!(f.index.decode(N as u32).is_none());

    // A vector that is exactly a centre plus codewords codes to itself, when its
    // nearest centre is that centre.
    let mut again = f.index.empty_like();
    let decoded: Vec<f32> = (0..200).flat_map(|r| f.index.decode(r).unwrap()).collect();
    again.add(&decoded, 0).unwrap();
    let list_of = |ix: &Index, row: u32| ix.rows.iter().position(|r| r.contains(&row));
    let mut same = 0;
    for (r, y) in decoded.chunks_exact(DIM).enumerate() {
        if list_of(&again, r as u32) == list_of(&f.index, r as u32) {
            same += 1;
            assert_eq!(again.decode(r as u32).unwrap(), y, "row {r}");
        }
    }
    assert!(same >= 100, "only {same} of 200 reconstructions kept their list");
}

#[test]
fn batching_does_not_matter() {
    let f = fixture();
    let cut = 7_000;
    let mut two = f.index.empty_like();
    two.add(&f.data[cut * DIM..], cut as u32).unwrap();
    two.add(&f.data[..cut * DIM], 0).unwrap();
    assert_eq!(two.len(), N);
    assert_eq!(two.rows, f.index.rows);
    assert_eq!(two.codes, f.index.codes);
    let p = SearchParams { nprobe: 16, candidates: 100 };
    assert_eq!(all_results(&two, &f.queries, &p), all_results(&f.index, &f.queries, &p));

    // A row already present is refused, leaving the index as it was.
    let e = two.add(&f.data[..2 * DIM], N as u32 - 1).unwrap_err().to_string();
    assert!(e.contains("overlap"), "{e}");
    assert_eq!(two.len(), N);
    assert_eq!(two.rows, f.index.rows);
}

#[test]
fn shards_merge_exactly() {
    let f = fixture();
    let half = N / 2;
    let (mut a, mut b) = (f.index.empty_like(), f.index.empty_like());
    a.add(&f.data[..half * DIM], 0).unwrap();
    b.add(&f.data[half * DIM..], half as u32).unwrap();
    for p in [SearchParams { nprobe: 16, candidates: 200 }, SearchParams { nprobe: 3, candidates: 7 }] {
        let (ra, rb) = (all_results(&a, &f.queries, &p), all_results(&b, &f.queries, &p));
        let whole = all_results(&f.index, &f.queries, &p);
        for ((ra, rb), whole) in ra.into_iter().zip(rb).zip(whole) {
            let mut merged: Vec<(u32, u32)> = ra.into_iter().chain(rb).collect();
            merged.sort_by(|x, y| rank(&(f32::from_bits(x.1), x.0), &(f32::from_bits(y.1), y.0)));
            merged.truncate(p.candidates);
            assert_eq!(merged, whole);
        }
    }
}

#[test]
fn params_are_checked() {
    let data = clustered(300, 30, 4, 0.5, 3);
    let e = Index::train(&data, 30, &IndexParams { pq_bytes: 8, ..Default::default() }).unwrap_err().to_string();
    assert!(e.contains("pq_bytes 8") && e.contains("divide"), "{e}");
    let e = Index::train(&data[..100 * 30], 30, &IndexParams { pq_bytes: 10, ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("256"), "{e}");
    let e = Index::train(&data[..31], 30, &IndexParams::default()).unwrap_err().to_string();
    assert!(e.contains("dimension 30"), "{e}");
    // More vectors than train_rows: trained on a sample, lists clamped to it.
    let ix = Index::train(&data, 30, &IndexParams { pq_bytes: 10, train_rows: 260, ..Default::default() }).unwrap();
    assert_eq!(ix.lists(), 260 / 39);
    let mut ix2 = ix.empty_like();
    let e = ix2.add(&data[..29], 0).unwrap_err().to_string();
    assert!(e.contains("dimension 30"), "{e}");
    let mut bad = data[..60].to_vec();
    bad[40] = f32::NAN;
    let e = ix2.add(&bad, 10).unwrap_err().to_string();
    assert!(e.contains("row 11"), "{e}");
    let e = ix2.add(&data[..60], u32::MAX).unwrap_err().to_string();
    assert!(e.contains("32 bits"), "{e}");
    assert!(ix2.is_empty());
}

/// A small index for the file tests (they load it many times).
fn small() -> Index {
    let data = clustered(2_000, 32, 20, 0.5, 7);
    let mut ix = Index::train(&data, 32, &IndexParams { lists: 8, pq_bytes: 8, ..Default::default() }).unwrap();
    ix.add(&data, 0).unwrap();
    ix.database = "sha256:feed".into();
    ix
}

#[test]
fn save_load_round_trip() {
    let f = fixture();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.index");
    let mut ix = f.index.clone();
    ix.database = "sha256:0123".into();
    ix.save(&path).unwrap();
    let back = Index::load(&path).unwrap();
    assert_eq!(back.database, ix.database);
    assert_eq!(back.params(), ix.params());
    assert_eq!((back.len(), back.dim(), back.lists(), back.pq_bytes()), (N, DIM, ix.lists(), 16));
    assert_eq!(back.bytes(), ix.bytes());
    assert_eq!(back.bytes_per_entry(), 20);
    assert_eq!(back.decode(123), ix.decode(123));
    for p in [SearchParams { nprobe: 16, candidates: 200 }, SearchParams::default()] {
        assert_eq!(all_results(&back, &f.queries, &p), all_results(&ix, &f.queries, &p));
    }
    // Loaded, it still refuses rows it holds and takes new ones.
    let mut back = back;
    assert!(back.add(&f.data[..DIM], 5).is_err());
    back.add(&f.data[..DIM], N as u32).unwrap();

    let empty = small().empty_like();
    empty.save(&path).unwrap();
    let e = Index::load(&path).unwrap();
    assert!(e.is_empty());
    assert_eq!(e.lists(), 8);
}

fn load_error(path: &Path) -> String {
    let e = Index::load(path).expect_err("a damaged file must not load").to_string();
    let name = path.file_name().unwrap().to_str().unwrap();
    assert!(e.contains(name), "{e}");
    e
}

#[test]
fn damaged_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.index");
    small().save(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    Index::load(&good).unwrap();

    let path = dir.path().join("truncated.index");
    for len in [0, 7, 8, 100, bytes.len() / 2, bytes.len() - 1] {
        std::fs::write(&path, &bytes[..len]).unwrap();
        load_error(&path);
    }

    // Every header byte and a spread of data bytes: each flip is caught.
    let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let path = dir.path().join("flipped.index");
    let mut flipped = bytes.clone();
    for at in (0..header).chain((header..bytes.len()).step_by(97)) {
        flipped[at] ^= 0x01;
        std::fs::write(&path, &flipped).unwrap();
        let e = load_error(&path);
        assert!(e.contains("index"), "{e}");
        flipped[at] = bytes[at];
    }

    let path = dir.path().join("codebook.safetensors");
    Codebook::new(2, 32, vec![0.5; 64], String::new()).save(&path).unwrap();
    let e = load_error(&path);
    assert!(e.contains("not a camal index"), "{e}");
    load_error(&dir.path().join("missing.index"));
}

/// Files with a valid checksum but inconsistent contents (a foreign writer, or a
/// bug) are still refused: every bound is checked.
#[test]
fn inconsistent_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.index");
    small().save(&good).unwrap();
    let path = dir.path().join("inconsistent.index");
    type Edit = Box<dyn Fn(&mut TensorFile)>;
    let edits: Vec<(&str, Edit)> = vec![
        (
            "offsets",
            Box::new(|f| {
                if let Some(Tensor::I64 { data, .. }) = f.tensors.get_mut("offsets") {
                    data[3] = 1 << 40;
                }
            }),
        ),
        (
            "outside",
            Box::new(|f| {
                if let Some(Tensor::I64 { data, .. }) = f.tensors.get_mut("rows") {
                    data[0] = -1;
                }
            }),
        ),
        (
            "sorted",
            Box::new(|f| {
                if let Some(Tensor::I64 { data, .. }) = f.tensors.get_mut("rows") {
                    data.swap(0, 1);
                }
            }),
        ),
        (
            "codes",
            Box::new(|f| {
                f.tensors.insert("codes".into(), Tensor::U8 { shape: vec![3, 8], data: vec![0; 24] });
            }),
        ),
        (
            "PQ",
            Box::new(|f| {
                f.tensors.insert("pq".into(), Tensor::F32 { shape: vec![8, 255, 4], data: vec![0.0; 8 * 255 * 4] });
            }),
        ),
        (
            "parameters",
            Box::new(|f| {
                let p = IndexParams { lists: 9, pq_bytes: 8, ..Default::default() };
                f.metadata.insert("camal.params".into(), serde_json::to_string(&p).unwrap());
            }),
        ),
        (
            "non-finite",
            Box::new(|f| {
                if let Some(Tensor::F32 { data, .. }) = f.tensors.get_mut("coarse") {
                    data[5] = f32::INFINITY;
                }
            }),
        ),
    ];
    for (what, edit) in edits {
        let mut f = TensorFile::read(&good, Kind::Index).unwrap();
        edit(&mut f);
        let sum = checksum(&f);
        f.metadata.insert("camal.checksum".into(), sum);
        f.write(&path).unwrap();
        let e = load_error(&path);
        assert!(e.contains(what), "{what}: {e}");
    }
}

/// Scale check, run by hand:
/// `cargo test --release --lib index::tests::scale -- --ignored --nocapture`.
#[test]
#[ignore]
fn scale() {
    let (n, dim, queries) = (200_000, 512, 200);
    let t = Instant::now();
    let mut all = clustered(n + queries, dim, 4_000, 0.8, 11);
    let qs = all.split_off(n * dim);
    eprintln!("data in {:.1?}", t.elapsed());
    let t = Instant::now();
    let mut ix = Index::train(&all, dim, &IndexParams::default()).unwrap();
    eprintln!("trained {} lists x {} bytes in {:.1?}", ix.lists(), ix.pq_bytes(), t.elapsed());
    let t = Instant::now();
    ix.add(&all, 0).unwrap();
    eprintln!("added {n} in {:.1?}, {} MB", t.elapsed(), ix.bytes() >> 20);
    let f = Fixture { data: all, queries: qs, index: ix };
    for p in [
        SearchParams::default(),
        SearchParams { nprobe: 16, candidates: 256 },
        SearchParams { nprobe: 64, candidates: 512 },
    ] {
        let (mut scratch, mut out) = (SearchScratch::default(), Vec::new());
        let t = Instant::now();
        for q in f.queries.chunks_exact(dim) {
            f.index.search(q, &p, &mut scratch, &mut out);
        }
        let per = t.elapsed() / queries as u32;
        let (mut hits, mut total) = (0, 0);
        for q in f.queries.chunks_exact(dim) {
            f.index.search(q, &p, &mut scratch, &mut out);
            let truth = exact_top(&f.data, dim, q, 10);
            let got = rerank(&f.data, dim, q, &out, 10);
            hits += truth.iter().filter(|t| got.contains(t)).count();
            total += 10;
        }
        eprintln!("{p:?}: {per:.2?} per query (one thread), recall@10 {:.3}", hits as f64 / total as f64);
    }
}
