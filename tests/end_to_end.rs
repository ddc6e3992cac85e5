//! The README's main job on the sample logs, and the index/match path, through the
//! binary.

mod common;

use std::path::Path;

use common::{camal, json};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn sample_run_recognises_the_night_drive() {
    let out = tempfile::tempdir().unwrap();
    // The recording goes to the temporary folder too, not to the pipeline's path.
    let rrd = out.path().join("sample.rrd");
    let run = camal()
        .args(["run", "pipelines/sample.toml", "--output"])
        .arg(out.path())
        .arg("--rerun-save")
        .arg(&rrd)
        .current_dir(repo())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert!(stdout.contains("R@1") && stdout.contains("M_f"), "{stdout}");

    let s = json(&out.path().join("summary.json"));
    assert_eq!(s["queries"], 200);
    assert_eq!(s["references"], 200);
    let r1 = s["recall_at"]["1"].as_f64().unwrap();
    assert!(r1 >= 0.95, "R@1 {r1} on the sample logs");
    for k in ["5", "10"] {
        assert!(s["recall_at"][k].as_f64().unwrap() >= r1);
    }
    for k in ["auc_pr", "extended_precision"] {
        let v = s[k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{k} = {v}");
    }
    for k in ["cnn", "regions", "vlad", "encode", "match_per_reference", "retrieval"] {
        assert!(s["timing_ms"][k].as_f64().unwrap() > 0.0, "timing {k}");
    }

    let csv = std::fs::read_to_string(out.path().join("matches.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "query_index,query_stamp_ns,reference_index,reference_stamp_ns,score,top_references,top_scores,image_reference_index,image_score,error_m,query_x,query_y,reference_x,reference_y"
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 200);
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r.len(), 14);
        assert_eq!(r[0], i.to_string());
        let top: Vec<&str> = r[5].split(';').collect();
        let scores: Vec<f64> = r[6].split(';').map(|s| s.parse().unwrap()).collect();
        assert_eq!(top.len(), 10);
        assert_eq!(top[0], r[2], "best reference first");
        assert!(scores.windows(2).all(|w| w[0] >= w[1]), "scores sorted: {:?}", scores);
    }

    assert!(rrd.is_file(), "the README's main job writes a Rerun recording");
    assert!(out.path().join("results.mcap").is_file(), "and an MCAP log");
    // A second run reuses the cached codebook and database and gives the same matches.
    let again = camal()
        .args(["run", "pipelines/sample.toml", "--no-rerun", "--output"])
        .arg(out.path())
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("reusing"));
    assert_eq!(std::fs::read_to_string(out.path().join("matches.csv")).unwrap(), csv);
}

#[test]
fn index_then_match_with_json() {
    let out = tempfile::tempdir().unwrap();
    let p = repo().join("pipelines/sample.toml");
    let idx = camal().arg("index").arg(&p).arg("--output").arg(out.path()).output().unwrap();
    assert!(idx.status.success(), "{}", String::from_utf8_lossy(&idx.stderr));
    assert!(out.path().join("reference.camaldb").is_file());
    let m = camal().arg("match").arg(&p).args(["--json", "--no-rerun", "--output"]).arg(out.path()).output().unwrap();
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
    let s: serde_json::Value = serde_json::from_slice(&m.stdout).unwrap();
    assert!(s["recall_at"]["1"].as_f64().unwrap() >= 0.95, "{s}");
    // Every core on each frame instead of one frame per core: the same results, bit
    // for bit (the CNN's sums do not depend on its threads).
    let matches = std::fs::read_to_string(out.path().join("matches.csv")).unwrap();
    let m = camal()
        .arg("match")
        .arg(&p)
        .args(["--cnn-mode", "latency", "--no-rerun", "--no-mcap", "--output"])
        .arg(out.path())
        .output()
        .unwrap();
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
    assert_eq!(std::fs::read_to_string(out.path().join("matches.csv")).unwrap(), matches);
    let db = camal::database::Database::load(&out.path().join("reference.camaldb")).unwrap();
    assert_eq!(db.len(), 200);
    assert_eq!(db.names[0], "/camera/image/compressed");
    assert_eq!(db.stamps_ns[1] - db.stamps_ns[0], 100_000_000, "10 Hz log times");
    for i in 0..db.len() {
        let n: f32 = db.descriptor_f32(i).iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 2e-3, "descriptor {i} has norm^2 {n}");
    }
}

#[test]
fn help_explains_every_command() {
    let out = camal().arg("--help").output().unwrap();
    let h = String::from_utf8_lossy(&out.stdout);
    for c in ["run", "index", "match", "vocab", "model"] {
        assert!(h.contains(c), "{h}");
    }
    let out = camal().args(["run", "--help"]).output().unwrap();
    let h = String::from_utf8_lossy(&out.stdout);
    for f in ["--reference", "--query", "--ground-truth", "--tolerance", "--output"] {
        assert!(h.contains(f), "{h}");
    }
}

/// `--log` of another drive: streamed in turns with the sample drive, its frames/s as a
/// share of the sample's, and the CPU per frame of each (structure, not speed).
#[test]
fn bench_compares_a_log_with_the_sample_drive_in_turns() {
    let run = camal()
        .args(["bench", "--quick", "--frames", "3", "--json", "--log", "sample_logs/reference.mcap"])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let b: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let v = &b["versus_sample"];
    assert!(v["sample"].as_str().unwrap().ends_with("sample_logs/query.mcap"), "{v}");
    for k in ["sample_frames_per_second", "log_frames_per_second", "sample_cpu_ms_per_frame", "log_cpu_ms_per_frame"] {
        let turns = v[k].as_array().unwrap();
        assert!(turns.len() == 3 && turns.iter().all(|t| t.as_f64().unwrap() > 0.0), "{k}: {v}");
    }
    assert!(v["ratio"].as_f64().unwrap() > 0.0 && v["cpu_ratio"].as_f64().unwrap() > 0.0, "{v}");
    assert!(b["stream"].as_array().unwrap().iter().all(|s| s["cores_busy"].as_f64().unwrap() > 0.0), "{b}");
}

#[test]
fn bench_reports_every_stage_of_both_models_as_json() {
    // Structure, not speed: each figure is there, positive and consistent (min <=
    // median <= max), and the forward pass is reported beside M_f, which holds it.
    let run = camal()
        .args(["bench", "--quick", "--no-stream", "--frames", "3", "--json"])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let b: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let models = b["models"].as_array().unwrap();
    assert_eq!(models.len(), 2, "{b}");
    for m in models {
        for k in ["m_f", "forward", "m_e", "m_v", "t_e", "m_m_single"] {
            let s = &m[k];
            let (lo, mid, hi) = (s["min"].as_f64().unwrap(), s["median"].as_f64().unwrap(), s["max"].as_f64().unwrap());
            assert!(lo > 0.0 && lo <= mid && mid <= hi && hi.is_finite(), "{} {k}: {s}", m["name"]);
        }
        assert!(m["cnn_gflop"].as_f64().unwrap() > 0.1, "{}", m["name"]);
        // Where the cores were while the CNN was timed: a round trip each side of it.
        if b["cores"].as_u64().unwrap() >= 2 {
            let trips = m["core_round_trip_ns"].as_array().unwrap();
            assert!(trips.len() == 2 && trips.iter().all(|t| t.as_f64().unwrap() > 0.0), "{}", m["core_round_trip_ns"]);
        }
    }
    assert!(b["sgemm_gflops"].as_f64().unwrap() > 0.0);
    // What the log's frames cost before the CNN: the sample's are small, so decoded as
    // they are (192x144 both ways).
    let f = &b["frame_costs"];
    assert_eq!((f["source"].as_str(), f["decoded"].as_str()), (Some("192x144"), Some("192x144")), "{f}");
    for k in ["decode_ms", "full_decode_ms", "resize_ms", "full_resize_ms"] {
        assert!(f[k]["median"].as_f64().unwrap() > 0.0, "{k}: {f}");
    }
    assert!(b["versus_sample"].is_null(), "no --log: nothing to compare");

    // The probe alone, as tools/peer_bench.py asks for it between its rounds.
    let run = camal().args(["bench", "--core-round-trip", "--json"]).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let p: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    if b["cores"].as_u64().unwrap() >= 2 {
        assert!(p["core_round_trip_ns"].as_f64().unwrap() > 0.0, "{p}");
    }
}
