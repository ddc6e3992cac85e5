//! Large maps: the projection against an independent computation, the index and its
//! shards through `camal index`, appending a drive, and damaged databases.

mod common;

use std::path::{Path, PathBuf};

use camal::database::Database;
use camal::index::{Index, SearchParams, SearchScratch};
use camal::matcher::{rerank, search_shards, Shard};
use common::camal;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A pipeline on the sample drive writing into `dir`: `extra` is appended.
fn pipeline(dir: &Path, name: &str, extra: &str) -> PathBuf {
    let logs = root().join("sample_logs");
    let text = format!(
        "[input]\nreference = {:?}\nquery = {:?}\n[model]\npath = \"default\"\n\
         [[layers]]\nname = \"b9.dw\"\nscale = 30.0\n[[layers]]\nname = \"b10.dw\"\nscale = 30.0\n\
         [regions]\nn = 300\n[vlad]\nwords = 32\n[ground_truth]\nfile = {:?}\n[output]\ndir = {:?}\nmcap = false\n{extra}",
        logs.join("reference.mcap"),
        logs.join("query.mcap"),
        logs.join("ground_truth.csv"),
        dir.join("out"),
    );
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn run(args: &[&str]) -> std::process::Output {
    let out = camal().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "camal {args:?}:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The projection of real descriptors (nordland-dev, every 8th frame) against numpy,
/// learned from fewer frames than the map holds: `train_frames` evenly spaced ones, the
/// others projected as queries are.
#[test]
fn the_projection_of_real_descriptors_matches_numpy_learned_from_evenly_spaced_frames() {
    let Some(shared) = common::shared() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let summer = shared.join("data/nordland-dev/summer");
    let write = |name: &str, extra: &str| {
        let text = format!(
            "[input]\nreference = {summer:?}\n[model]\npath = \"default\"\n\
             [[layers]]\nname = \"b9.dw\"\nscale = 30.0\n[[layers]]\nname = \"b10.dw\"\nscale = 30.0\n\
             [regions]\nn = 300\n[vlad]\nwords = 32\n[output]\ndir = {:?}\nmcap = false\n{extra}",
            d.join("out")
        );
        std::fs::write(d.join(name), text).unwrap();
        d.join(name)
    };
    let full = write("full.toml", "");
    let proj = write("proj.toml", "[descriptor]\ndims = 32\ntrain_frames = 60\n");
    let (full_db, proj_db) = (d.join("full.camaldb"), d.join("proj.camaldb"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    run(&["index", &s(&full), "--every", "8", "--database", &s(&full_db)]);
    let out = run(&["index", &s(&proj), "--every", "8", "--database", &s(&proj_db)]);
    let err = String::from_utf8_lossy(&out.stderr);
    // 60 of the 125 frames (a stride of 3 would have given 42).
    assert!(err.contains("from 60 frames"), "{err}");
    let whitening = camal::projection::WHITENING.to_string();
    let args = [full_db.as_os_str(), proj_db.as_os_str(), whitening.as_ref(), "60".as_ref()];
    common::python_check("check_projection.py", &args);
}

const PROJECTED: &str = "[descriptor]\ndims = 48\n";
const INDEXED: &str = "[descriptor]\ndims = 48\n[index]\npq_bytes = 8\nnprobe = 4\ncandidates = 64\n";

#[test]
fn projection_index_shards_and_append() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let full = pipeline(d, "full.toml", "");
    let plain = pipeline(d, "plain.toml", PROJECTED);
    let proj = pipeline(d, "proj.toml", INDEXED);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (full_db, proj_db, shard_db) = (d.join("full.camaldb"), d.join("proj.camaldb"), d.join("shard.camaldb"));
    run(&["index", &s(&full), "--database", &s(&full_db)]);
    run(&["index", &s(&plain), "--database", &s(&proj_db)]);

    // The projection, against numpy's SVD of the same descriptors.
    let before = Database::open(&proj_db).unwrap();
    assert_eq!(before.dim, 48);
    assert_eq!(before.bytes_per_reference(), 96);
    let whitening = camal::projection::WHITENING.to_string();
    common::python_check("check_projection.py", &[full_db.as_os_str(), proj_db.as_os_str(), whitening.as_ref()]);

    // Too small a map for an index is refused with a reason.
    let out = camal().args(["index", &s(&proj), "--database", &s(&d.join("small.camaldb"))]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("256"));

    // Appending the query drive: the old rows stay bit for bit, the new ones follow
    // the old traverse, and the index covers them all. The same map again as shards.
    std::fs::copy(&proj_db, &shard_db).unwrap();
    let q = root().join("sample_logs/query.mcap");
    run(&["index", &s(&proj), "--database", &s(&proj_db), "--append", "--reference", &s(&q)]);
    run(&["index", &s(&proj), "--database", &s(&shard_db), "--append", "--reference", &s(&q), "--shards", "2"]);
    let single = Database::load(&proj_db).unwrap();
    assert_eq!(single.identity, before.identity);
    assert_eq!(single.len(), 2 * before.len());
    for i in [0, before.len() / 2, before.len() - 1] {
        assert_eq!(single.descriptor_f32(i), before.descriptor_f32(i));
    }
    assert_eq!(single.frame_index(before.len()), before.traverse_len());
    let index = Index::load(&proj_db.with_extension("camalidx")).unwrap();
    assert_eq!(index.len(), single.len());
    assert_eq!(index.database, single.content_id());

    // Shards: each a valid database with its own index; searched together they answer
    // exactly as the single database does (same rows, same score bits).
    let shards: Vec<Shard> = (0..2)
        .map(|i| {
            let p = d.join(format!("shard-{i:02}-of-02.camaldb"));
            let db = Database::load(&p).unwrap();
            let index = Some(std::sync::Arc::new(Index::load(&p.with_extension("camalidx")).unwrap()));
            Shard { db, index }
        })
        .collect();
    assert_eq!(shards[0].db.len() + shards[1].db.len(), single.len());
    assert_eq!(shards[1].db.first_row, shards[0].db.len());
    let params = SearchParams { nprobe: 4, candidates: 64 };
    let (mut scratch, mut cands, mut out, mut merged) = (SearchScratch::default(), Vec::new(), Vec::new(), Vec::new());
    for q in 0..single.len() {
        let query = single.descriptor_f32(q);
        index.search(&query, &params, &mut scratch, &mut cands);
        rerank(&single, &query, &cands, &mut out).unwrap();
        search_shards(&shards, &query, &params, &mut scratch, &mut cands, &mut merged).unwrap();
        assert_eq!(merged.len(), out.len());
        for (a, b) in merged.iter().zip(&out) {
            assert_eq!((a.reference, a.score.to_bits()), (b.reference, b.score.to_bits()), "query {q}");
        }
    }
    // And through the command line, with the index and exhaustively.
    for (pipeline, what) in [(&proj, "indexed"), (&plain, "exhaustive")] {
        let one = d.join(format!("one-{what}"));
        let two = d.join(format!("two-{what}"));
        run(&["match", &s(pipeline), "--database", &s(&proj_db), "-o", &s(&one)]);
        let (a, b) = (s(&d.join("shard-00-of-02.camaldb")), s(&d.join("shard-01-of-02.camaldb")));
        run(&["match", &s(pipeline), "--database", &b, "--database", &a, "-o", &s(&two)]);
        let cols = |p: &Path| -> Vec<String> {
            std::fs::read_to_string(p.join("matches.csv"))
                .unwrap()
                .lines()
                .map(|l| l.split(',').take(8).collect::<Vec<_>>().join(","))
                .collect()
        };
        assert_eq!(cols(&one), cols(&two), "{what}: shards answer as the single database");
    }
    // `camal info` describes a shard and its index.
    let out = run(&["info", &s(&d.join("shard-01-of-02.camaldb")), "--json"]);
    let info: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(info["references"], shards[1].db.len());
    assert_eq!(info["first_row"], shards[0].db.len());
    assert_eq!(info["index"]["current"], true);

    // One shard alone is not the map (issue 32, item 10: it was answered from); nor is a
    // shard given twice.
    let b = s(&d.join("shard-01-of-02.camaldb"));
    let out = camal().args(["match", &s(&plain), "--database", &b, "-o", &s(&d.join("alone"))]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("first shard is missing"), "{err}");
    let out = camal().args(["match", &s(&plain), "--database", &b, "--database", &b]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("starts at row"), "{err}");

    // Matching through the index: every query finds its own frame among the
    // appended ones (the query drive is in the map now), so each best answer is a
    // reference position past the first drive's.
    let out = run(&["match", &s(&proj), "--database", &s(&proj_db), "--json", "--no-sequence"]);
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["references"], 400, "{summary}");
    let csv = std::fs::read_to_string(d.join("out/matches.csv")).unwrap();
    let answers: Vec<usize> = csv.lines().skip(1).map(|l| l.split(',').nth(2).unwrap().parse().unwrap()).collect();
    assert_eq!(answers.len(), 200);
    let own = answers.iter().enumerate().filter(|&(i, &r)| r == before.traverse_len() + i).count();
    assert!(own >= 195, "{own} of 200 queries found their own frame");
    run(&["match", &s(&proj), "--database", &s(&proj_db)]);

    // Another map's index beside the database is refused as stale.
    std::fs::copy(d.join("shard-00-of-02.camalidx"), proj_db.with_extension("camalidx")).unwrap();
    let out = camal().args(["match", &s(&proj), "--database", &s(&proj_db)]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("stale"), "{err}");
}

/// A truncated or damaged database is a clear error naming the file, never a panic.
#[test]
fn damaged_maps_are_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let proj = pipeline(d, "proj.toml", PROJECTED);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let db = d.join("m.camaldb");
    run(&["index", &s(&proj), "--database", &s(&db)]);
    let good = std::fs::read(&db).unwrap();
    for (what, bytes) in [
        ("truncated", good[..good.len() * 2 / 3].to_vec()),
        ("flipped", {
            let mut b = good.clone();
            let at = b.len() - 300;
            b[at] ^= 0x20;
            b
        }),
    ] {
        std::fs::write(&db, &bytes).unwrap();
        let out = camal().args(["match", &s(&proj), "--database", &s(&db)]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("m.camaldb") && !err.contains("panicked"), "{what}: {err}");
    }
}
