//! Large maps (`--large-map`): what a map of 10^4..10^6 references costs to open,
//! build an index for, search exactly and search through the IVF-PQ index, and how
//! much recall the index gives up.
//!
//! No drive log is long enough to make such a map, and uniform random vectors are a
//! poor stand-in: in high dimension they are all nearly orthogonal, so every list of
//! the coarse quantiser is equally likely and nearest neighbours are barely nearer
//! than anything else, which makes an index look worse than it is on real
//! descriptors. So the maps are grown from real descriptors (`--map-from`, projected
//! databases from `camal index`): reference `i` is
//!
//! ```text
//! normalize(a * b_j + (1 - a) * b_{j+1} + sigma * g)
//! ```
//!
//! where `(b_j, b_{j+1})` are consecutive real rows of one database (pair `i mod P`
//! of the `P` such pairs, in order), `a` is uniform in [0, 1] and `g` is standard
//! Gaussian noise. Consecutive synthetic frames thus look like frames between
//! consecutive real ones, and the map keeps the real descriptors' clustering along
//! the route. Queries are made the same way from their own seed, on pairs spread
//! evenly over the route: another drive past the same places.
//!
//! `sigma` is the median distance between consecutive real rows divided by
//! `sqrt(dim)`: `|g|` is about `sqrt(dim)`, so the noise moves a row about as far as
//! one real frame step, enough that the references made from one pair do not
//! collapse onto one point, little enough that the route's structure survives.
//!
//! Everything is seeded (ChaCha8), so a size gives the same map on every run. The
//! map is saved and re-opened memory-mapped, as `camal match` uses it; f32 copies of
//! rows exist only per training sample and per batch added, so memory stays near the
//! f16 map itself.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::{peak_rss_mib, time_ms, Stat};
use crate::database::{widen, Database};
use crate::error::{Error, Result};
use crate::index::{Index, IndexParams, SearchParams, SearchScratch};
use crate::matcher::{rerank, score_many, score_one, top_k, BlockMatcher, Candidate, Search, BLOCK};
use std::sync::Arc;

/// The widest descriptors a `--map-from` database may hold: projected ones (the map of
/// 1,000,000 references is built in memory).
const MAX_SEED_DIMS: usize = 8192;

/// Queries per size: enough for a recall estimate good to a percent or so.
const QUERIES: usize = 200;
/// Recall is measured at this depth.
const K: usize = 10;
/// Rows widened to f32 per `Index::add` call: bounds the f32 copy to 16 MiB at 512
/// dimensions.
const ADD_BATCH: usize = 8192;
/// Single-query exact scans timed (each one full pass over the map).
const SINGLE_QUERIES: usize = 5;
const MAP_SEED: u64 = 0x1a76e;
const QUERY_SEED: u64 = 0x9e7a;

/// The (nprobe, candidates) settings reported, from fast to thorough.
const SETTINGS: [(usize, usize); 3] = [(16, 256), (32, 256), (64, 512)];

/// One index search setting at one map size.
#[derive(Debug, Serialize)]
pub(crate) struct IvfBench {
    pub nprobe: usize,
    pub candidates: usize,
    /// Search plus exact re-rank of the candidates, one query at a time on one thread.
    pub ms_per_query: Stat,
    /// |approximate top-10 ∩ exact top-10| / 10, averaged over the queries.
    pub recall_at_10: f64,
}

/// Everything measured at one synthetic map size.
#[derive(Debug, Serialize)]
pub(crate) struct LargeMapBench {
    pub references: usize,
    pub dim: usize,
    /// Real rows the map was grown from, and the noise scale used.
    pub seed_rows: usize,
    pub sigma: f64,
    pub generate_s: f64,
    pub save_s: f64,
    pub database_file_bytes: u64,
    /// `Database::open` of the saved map (memory-mapped), and resident memory just after.
    pub open_ms: f64,
    pub rss_after_open_mib: f64,
    pub bytes_per_reference_f16: usize,
    /// PQ code plus row id.
    pub bytes_per_reference_pq: usize,
    pub index_bytes: usize,
    pub index_file_bytes: u64,
    pub lists: usize,
    pub pq_bytes: usize,
    pub train_rows: usize,
    pub train_s: f64,
    pub add_s: f64,
    /// Train plus add.
    pub build_s: f64,
    /// Exact scan, queries in blocks of 32 (GEMM), per query.
    pub exact_batched_ms_per_query: f64,
    /// Exact scan of one query (all threads).
    pub exact_single_ms: Stat,
    pub ivf: Vec<IvfBench>,
    /// Rayon threads for the parallel parts (the exact scans, training, adding).
    pub threads: usize,
    /// The process's peak resident memory after this size.
    pub peak_rss_mib: f64,
    /// The query stream against this map, as one drive and as two (reported in the
    /// bench's `end_to_end`).
    #[serde(skip)]
    pub end_to_end: Vec<EndToEnd>,
}

/// A query drive streamed against one map size: index search and exact re-rank (one
/// block of queries at a time, as `camal run` does), the sequence stage scoring its own
/// places from the mapped rows, and the answers.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct EndToEnd {
    pub references: usize,
    /// Drives the map is split into (1: one drive; 2: its halves, linked where the
    /// first ends at a place the second shows).
    pub drives: usize,
    pub frames: usize,
    /// The sequence stage's time per frame (M_s), mean and distribution.
    pub sequence_ms_per_frame: f64,
    pub sequence_ms: Stat,
    /// Frames per second of the stream from descriptors to answers (matching and the
    /// sequence stage; the CNN's share is the same at every map size and in `stages`).
    pub stream_fps: f64,
    /// The supported places of the stage's belief, mean over the frames.
    pub support_places: f64,
    /// The process's resident memory before the stream, and its peak after it.
    pub rss_before_mb: f64,
    pub peak_rss_mb: f64,
}

/// The real descriptors the maps are grown from.
pub(super) struct Seeds {
    dim: usize,
    /// `n x dim`, row-major, f32.
    rows: Vec<f32>,
    /// `j` such that rows `j` and `j + 1` are consecutive frames of one database.
    pairs: Vec<usize>,
    sigma: f32,
}

impl Seeds {
    /// Loads and checks every `--map-from` database; they must share the dimension.
    pub(super) fn load(paths: &[PathBuf]) -> Result<Seeds> {
        if paths.is_empty() {
            return Err(Error::Usage(
                "--large-map needs --map-from DB...: databases from `camal index` of a pipeline with \
                 `[descriptor] dims` (projected descriptors), e.g. the nordland-dev summer and winter databases"
                    .into(),
            ));
        }
        let (mut dim, mut rows, mut pairs) = (0usize, Vec::new(), Vec::new());
        for p in paths {
            // Mapped first: the size is checked before any row is read.
            let db = Database::open(p)?;
            if db.dim > MAX_SEED_DIMS {
                return Err(Error::Usage(format!(
                    "--map-from: {} holds unprojected {}-dimensional descriptors; the large maps are made of \
                     projected ones (a pipeline with `[descriptor] dims`, at most {MAX_SEED_DIMS}): a million of \
                     these would take {:.0} GB",
                    p.display(),
                    db.dim,
                    db.dim as f64 * 2.0 * 1e6 / 1e9
                )));
            }
            db.verify()?;
            if dim == 0 {
                dim = db.dim;
            } else if db.dim != dim {
                return Err(Error::Usage(format!(
                    "--map-from: {} holds {}-dimensional descriptors, {} {dim}-dimensional; \
                     the databases must come from pipelines with the same `[descriptor] dims`",
                    p.display(),
                    db.dim,
                    paths[0].display()
                )));
            }
            let first = rows.len() / dim.max(1);
            let mut row = vec![0f32; db.dim];
            for i in 0..db.len() {
                widen(&db.descriptors, db.dim, i, &mut row);
                rows.extend_from_slice(&row);
            }
            pairs.extend(first..first + db.len().saturating_sub(1));
        }
        if pairs.is_empty() {
            return Err(Error::Usage(
                "--map-from: the databases hold no two consecutive references to grow a map from".into(),
            ));
        }
        let mut steps: Vec<f64> = pairs
            .iter()
            .map(|&j| {
                let (a, b) = (&rows[j * dim..(j + 1) * dim], &rows[(j + 1) * dim..(j + 2) * dim]);
                a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt()
            })
            .collect();
        steps.sort_by(f64::total_cmp);
        let sigma = (crate::timing::median(&steps) / (dim as f64).sqrt()) as f32;
        Ok(Seeds { dim, rows, pairs, sigma })
    }

    fn len(&self) -> usize {
        self.rows.len() / self.dim
    }
}

/// Seeded synthetic rows (see the module documentation).
struct Synth<'a> {
    seeds: &'a Seeds,
    rng: ChaCha8Rng,
    /// The second value of the last Box-Muller pair.
    spare: Option<f32>,
}

impl<'a> Synth<'a> {
    fn new(seeds: &'a Seeds, seed: u64) -> Self {
        Synth { seeds, rng: ChaCha8Rng::seed_from_u64(seed), spare: None }
    }

    fn gaussian(&mut self) -> f32 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        // 1 - u keeps the logarithm's argument in (0, 1].
        let u1 = 1.0 - self.rng.random::<f64>();
        let u2 = self.rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = std::f64::consts::TAU * u2;
        self.spare = Some((r * t.sin()) as f32);
        (r * t.cos()) as f32
    }

    /// A row between the real rows of pair `pair` into `out`.
    fn row(&mut self, pair: usize, out: &mut [f32]) {
        let (s, dim) = (self.seeds, self.seeds.dim);
        let j = s.pairs[pair % s.pairs.len()];
        let (b0, b1) = (&s.rows[j * dim..(j + 1) * dim], &s.rows[(j + 1) * dim..(j + 2) * dim]);
        let a = self.rng.random::<f32>();
        for (o, (x, y)) in out.iter_mut().zip(b0.iter().zip(b1)) {
            *o = a * x + (1.0 - a) * y;
        }
        for o in out.iter_mut() {
            *o += s.sigma * self.gaussian();
        }
        let n = crate::simd::dot(out, out).sqrt();
        if n > 0.0 {
            out.iter_mut().for_each(|v| *v /= n);
        }
    }
}

/// Removes the scratch directory however the section ends.
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Current resident memory in MiB (`/proc/self/statm`; 0 where unavailable).
fn rss_mib() -> f64 {
    // SAFETY: sysconf only reads a configuration value.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(1) as f64;
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<f64>().ok())
        .map(|pages| pages * page / (1024.0 * 1024.0))
        .unwrap_or(0.0)
}

fn file_len(path: &Path) -> u64 {
    std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)
}

/// Runs the section at 10^4 and 10^5 references (and 10^6 with `large`).
pub(super) fn bench_large_maps(seeds: &Seeds, large: bool) -> Result<Vec<LargeMapBench>> {
    let dir = TempDir(std::env::temp_dir().join(format!("camal-bench-{}", std::process::id())));
    std::fs::create_dir_all(&dir.0).map_err(|e| Error::io(&dir.0, e))?;
    let mut sizes = vec![10_000, 100_000];
    if large {
        sizes.push(1_000_000);
    }
    let mut out = Vec::new();
    for r in sizes {
        eprintln!("large map, {r} references ...");
        out.push(bench_size(seeds, r, &dir.0)?);
    }
    Ok(out)
}

/// Stops the section at a signal (it runs for minutes at a million references): its
/// temporary maps are removed on the way out.
fn stop_if_interrupted() -> Result<()> {
    match crate::pipeline::INTERRUPTED.load(std::sync::atomic::Ordering::Relaxed) {
        true => Err(Error::InterruptedBefore { doing: "benchmarking large maps" }),
        false => Ok(()),
    }
}

fn bench_size(seeds: &Seeds, references: usize, dir: &Path) -> Result<LargeMapBench> {
    let dim = seeds.dim;
    let db_path = dir.join(format!("map-{references}.camaldb"));
    let index_path = dir.join(format!("map-{references}.camalidx"));

    // Queries first: they do not depend on the map size, only on their seed.
    let mut synth = Synth::new(seeds, QUERY_SEED);
    let mut queries = vec![0f32; QUERIES * dim];
    for (q, row) in queries.chunks_exact_mut(dim).enumerate() {
        synth.row(q * seeds.pairs.len() / QUERIES, row);
    }

    let t = Instant::now();
    let mut built = Database::new(dim, "bench".into(), "{}".into());
    let mut synth = Synth::new(seeds, MAP_SEED);
    let mut row = vec![0f32; dim];
    for i in 0..references {
        if i % 4096 == 0 {
            stop_if_interrupted()?;
        }
        synth.row(i, &mut row);
        built.push(&row, i as i64, 0, "");
    }
    stop_if_interrupted()?;
    let generate_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    built.save(&db_path)?;
    let save_s = t.elapsed().as_secs_f64();
    drop(built);

    let t = Instant::now();
    let db = Database::open(&db_path)?;
    let open_ms = t.elapsed().as_secs_f64() * 1e3;
    let rss_after_open_mib = rss_mib();

    // Exact truth, batched as `camal match` scores a known query log.
    let (mut scores, mut order, mut cands) = (Vec::new(), Vec::new(), Vec::new());
    let mut exact: Vec<Vec<usize>> = Vec::with_capacity(QUERIES);
    let t = Instant::now();
    for block in queries.chunks(BLOCK * dim) {
        stop_if_interrupted()?;
        score_many(&db, block, &mut scores);
        for s in scores.chunks_exact(references) {
            top_k(s, K, &mut order, &mut cands);
            exact.push(cands.iter().map(|c| c.reference).collect());
        }
    }
    let exact_batched_ms_per_query = t.elapsed().as_secs_f64() * 1e3 / QUERIES as f64;
    let mut next = 0;
    let exact_single_ms = time_ms(
        || {
            score_one(&db, &queries[next * dim..(next + 1) * dim], &mut scores);
            next = (next + 1) % QUERIES;
        },
        1,
        SINGLE_QUERIES,
    );
    drop(scores);

    // Build the index from the mapped rows, evenly spaced for training.
    stop_if_interrupted()?;
    let params = IndexParams::default();
    let train_rows = references.min(params.train_rows);
    let t = Instant::now();
    let mut sample = vec![0f32; train_rows * dim];
    for (k, row) in sample.chunks_exact_mut(dim).enumerate() {
        widen(&db.descriptors, dim, k * references / train_rows, row);
    }
    let mut index = Index::train(&sample, dim, &params)?;
    drop(sample);
    let train_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut batch = vec![0f32; ADD_BATCH * dim];
    for start in (0..references).step_by(ADD_BATCH) {
        stop_if_interrupted()?;
        let n = ADD_BATCH.min(references - start);
        for (k, row) in batch[..n * dim].chunks_exact_mut(dim).enumerate() {
            widen(&db.descriptors, dim, start + k, row);
        }
        index.add(&batch[..n * dim], start as u32)?;
    }
    drop(batch);
    let add_s = t.elapsed().as_secs_f64();
    index.save(&index_path)?;
    let index = Arc::new(index);

    let mut scratch = SearchScratch::default();
    let (mut found, mut ranked): (Vec<(u32, f32)>, Vec<Candidate>) = (Vec::new(), Vec::new());
    let mut ivf = Vec::new();
    for (nprobe, candidates) in SETTINGS {
        stop_if_interrupted()?;
        let sp = SearchParams { nprobe, candidates };
        // The first pass scores recall and also checks the CRC blocks that the
        // re-rank touches, so the timed pass measures steady-state search.
        let mut hits = 0usize;
        for (q, truth) in queries.chunks_exact(dim).zip(&exact) {
            index.search(q, &sp, &mut scratch, &mut found);
            rerank(&db, q, &found, &mut ranked)?;
            hits += ranked.iter().take(K).filter(|c| truth.contains(&c.reference)).count();
        }
        let mut times = Vec::with_capacity(QUERIES);
        for q in queries.chunks_exact(dim) {
            let t = Instant::now();
            index.search(q, &sp, &mut scratch, &mut found);
            rerank(&db, q, &found, &mut ranked)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(&ranked);
        }
        ivf.push(IvfBench {
            nprobe,
            candidates,
            ms_per_query: Stat::of(&times),
            recall_at_10: hits as f64 / (K * QUERIES) as f64,
        });
    }

    let mut end_to_end = vec![stream(&db, &index, seeds, &[])?];
    // The same map as two drives (its halves): the stage's bookkeeping at a boundary and
    // the links between them cost nothing measurable per frame.
    end_to_end.push(stream(&db, &index, seeds, &[references / 2])?);
    let bench = LargeMapBench {
        end_to_end,
        references,
        dim,
        seed_rows: seeds.len(),
        sigma: seeds.sigma as f64,
        generate_s,
        save_s,
        database_file_bytes: file_len(&db_path),
        open_ms,
        rss_after_open_mib,
        bytes_per_reference_f16: db.bytes_per_reference(),
        bytes_per_reference_pq: index.bytes_per_entry(),
        index_bytes: index.bytes(),
        index_file_bytes: file_len(&index_path),
        lists: index.lists(),
        pq_bytes: index.pq_bytes(),
        train_rows,
        train_s,
        add_s,
        build_s: train_s + add_s,
        exact_batched_ms_per_query,
        exact_single_ms,
        ivf,
        threads: rayon::current_num_threads(),
        peak_rss_mib: peak_rss_mib(),
    };
    drop((db, index));
    let _ = std::fs::remove_file(&db_path);
    let _ = std::fs::remove_file(&index_path);
    Ok(bench)
}

/// The end-to-end lines: per map size, the stream's frames/s (and its share of the
/// smallest map's), M_s and memory.
fn end_to_end_table(b: &[LargeMapBench]) -> String {
    let Some(first) = b.first().and_then(|m| m.end_to_end.first()) else { return String::new() };
    let mut s =
        format!("end to end ({} query frames, index 32/256, sequence stage scoring its own places):\n", first.frames);
    for e in b.iter().flat_map(|m| &m.end_to_end) {
        s += &format!(
            "  R = {:>9}, {} drive(s): {:>7.1} frames/s ({:.2} of R = {}), M_s {:.3} ms (median {:.3}), support {:.0} \
             places, RSS {:.0} MB before, peak {:.0} MB\n",
            e.references,
            e.drives,
            e.stream_fps,
            e.stream_fps / first.stream_fps.max(1e-9),
            first.references,
            e.sequence_ms_per_frame,
            e.sequence_ms.median,
            e.support_places,
            e.rss_before_mb,
            e.peak_rss_mb
        );
    }
    s
}

/// Frames of the end-to-end stream.
const STREAM_FRAMES: usize = 400;

/// Streams a query drive along the map (one place a frame, from a seeded start) through
/// the index, the sequence stage and a sink.
fn stream(db: &Database, index: &Arc<Index>, seeds: &Seeds, drives: &[usize]) -> Result<EndToEnd> {
    use crate::answer::Answer;
    use crate::sequence::{SequenceParams, SequenceStage};
    let dim = db.dim;
    let r = db.len();
    let mut synth = Synth::new(seeds, QUERY_SEED ^ 0x5e9);
    let start = r / 3;
    let mut queries = vec![0f32; STREAM_FRAMES * dim];
    for (f, row) in queries.chunks_exact_mut(dim).enumerate() {
        // The query shows the map's place `start + f` (the rows grow along the pairs).
        synth.row(start + f, row);
    }
    let params = SearchParams { nprobe: 32, candidates: 256 };
    let mut matcher: BlockMatcher<Answer> =
        BlockMatcher::new(10, BLOCK).with_search(Search::Index(index.clone(), params));
    let mut stage = SequenceStage::new(&SequenceParams::default(), r, 10, BLOCK)
        .with_drives(drives)
        .with_links(&crate::map::drive_links_at(db, drives));
    let mut seq_ms = Vec::with_capacity(STREAM_FRAMES);
    let mut support = 0usize;
    let rss_before_mb = rss_mib() * 1.048576;
    let mut answered = 0usize;
    let t = Instant::now();
    {
        let mut sink = |a: &Answer| -> Result<()> {
            seq_ms.push(a.times.sequence);
            answered += 1;
            Ok(())
        };
        let mut done = |m: crate::matcher::Matched<'_, Answer>| -> Result<()> {
            let mut failed = None;
            let mut score = |rows: &[usize], out: &mut Vec<f32>| {
                if let Err(e) = crate::matcher::score_rows(db, m.query, rows, out) {
                    failed.get_or_insert(e);
                }
            };
            stage.push(m.tag, m.scores, m.candidates, Some(&mut score), &|row| row, &mut sink)?;
            support += stage.support();
            failed.map_or(Ok(()), Err)
        };
        for (f, q) in queries.chunks_exact(dim).enumerate() {
            stop_if_interrupted()?;
            let tag = Answer { seq: f, query_index: f, ..Default::default() };
            matcher.push(db, q, tag, &mut done)?;
        }
        matcher.flush(db, &mut done)?;
    }
    stage.finish(&|row| row, &mut |a: &Answer| -> Result<()> {
        seq_ms.push(a.times.sequence);
        answered += 1;
        Ok(())
    })?;
    let wall = t.elapsed().as_secs_f64();
    Ok(EndToEnd {
        references: r,
        drives: drives.len() + 1,
        frames: answered,
        sequence_ms_per_frame: seq_ms.iter().sum::<f64>() / seq_ms.len().max(1) as f64,
        sequence_ms: Stat::of(&seq_ms),
        stream_fps: answered as f64 / wall.max(1e-9),
        support_places: support as f64 / STREAM_FRAMES as f64,
        rss_before_mb,
        peak_rss_mb: peak_rss_mib() * 1.048576,
    })
}

/// The section of the text report: one line per size and index setting.
pub(super) fn table(b: &[LargeMapBench]) -> String {
    let Some(first) = b.first() else { return String::new() };
    let mut s = format!(
        "\nlarge maps grown from {} real {}-dimensional descriptors (sigma {:.4}), {} queries, {} threads:\n",
        first.seed_rows, first.dim, first.sigma, QUERIES, first.threads
    );
    s += &format!(
        "{:>9} {:>14} {:>13} {:>8} {:>8} {:>16} {:>26} {:>9} {:>12}\n",
        "refs",
        "bytes/ref(f16)",
        "bytes/ref(pq)",
        "open ms",
        "build s",
        "exact ms/query",
        "ivf ms/query (nprobe/cand)",
        "recall@10",
        "peak RSS MiB"
    );
    for m in b {
        for (i, v) in m.ivf.iter().enumerate() {
            let ivf = format!("{:.3} ({}/{})", v.ms_per_query.median, v.nprobe, v.candidates);
            if i == 0 {
                s += &format!(
                    "{:>9} {:>14} {:>13} {:>8.2} {:>8.1} {:>16} {:>26} {:>9.3} {:>12.0}\n",
                    m.references,
                    m.bytes_per_reference_f16,
                    m.bytes_per_reference_pq,
                    m.open_ms,
                    m.build_s,
                    format!("{:.3} / {:.3}", m.exact_single_ms.median, m.exact_batched_ms_per_query),
                    ivf,
                    v.recall_at_10,
                    m.peak_rss_mib
                );
            } else {
                s += &format!(
                    "{:>9} {:>14} {:>13} {:>8} {:>8} {:>16} {:>26} {:>9.3}\n",
                    "", "", "", "", "", "", ivf, v.recall_at_10
                );
            }
        }
    }
    s += "exact ms/query: one query (all threads) / batched in blocks of 32, per query. ivf: median of one query at\n";
    s += &end_to_end_table(b);
    s += "a time on one thread, search plus exact re-rank. bytes/ref(pq): code + row id.\n";
    for m in b {
        s += &format!(
            "  R = {}: files {:.1} MB map + {:.1} MB index ({:.1} MB in memory, {} lists x {} B codes, \
             trained on {} rows in {:.1} s, added in {:.1} s); generated in {:.1} s, saved in {:.1} s; \
             RSS after open {:.0} MiB\n",
            m.references,
            m.database_file_bytes as f64 / 1e6,
            m.index_file_bytes as f64 / 1e6,
            m.index_bytes as f64 / 1e6,
            m.lists,
            m.pq_bytes,
            m.train_rows,
            m.train_s,
            m.add_s,
            m.generate_s,
            m.save_s,
            m.rss_after_open_mib
        );
    }
    s
}
