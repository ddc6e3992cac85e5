//! The sequence stage end to end: on the sample drive (which changes speed and stops)
//! through MCAP logs and image folders, and on drive variants of the Nordland
//! development set made by `camal::variants` (speed changes and stops, detours through
//! places the map does not hold).

mod common;

use std::path::{Path, PathBuf};

use camal::variants::{Kind, Variant};
use common::{camal, json, shared};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn rows(csv: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(csv).unwrap().lines().skip(1).map(|l| l.split(',').map(str::to_string).collect()).collect()
}

#[test]
fn the_sample_drive_is_followed_through_logs_and_folders() {
    let out = tempfile::tempdir().unwrap();
    let s_log = out.path().join("log");
    let run = camal()
        .args(["run", "pipelines/sample.toml", "--no-rerun", "--output"])
        .arg(&s_log)
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let report = String::from_utf8_lossy(&run.stdout);
    assert!(report.contains("sequence:") && report.contains("single images:"), "{report}");
    let s = json(&s_log.join("summary.json"));
    let seq = s["recall_at"]["1"].as_f64().unwrap();
    let image = s["single_image"]["recall_at"]["1"].as_f64().unwrap();
    assert!(seq >= 0.97 && seq >= image - 0.01, "sequence R@1 {seq}, single images {image}");
    assert!(s["sequence"]["lag"].is_number(), "the summary names the stage's settings: {s}");
    assert!(s["timing_ms"]["sequence"].as_f64().unwrap() > 0.0);
    let log_rows = rows(&s_log.join("matches.csv"));
    assert_eq!(log_rows.len(), 200);
    for (i, r) in log_rows.iter().enumerate() {
        assert_eq!(r.len(), 14);
        assert_eq!(r[0], i.to_string(), "frame order");
        let confidence: f64 = r[4].parse().unwrap();
        assert!((0.0..=1.0).contains(&confidence), "score is the confidence: {confidence}");
    }
    // The same drive as image folders gives the same answers (the folders' positions are
    // CSVs, not the logs' topic: tests/positions.rs runs them).
    let s_dir = out.path().join("dir");
    let run = camal()
        .args(["run", "pipelines/sample.toml", "--no-rerun", "--reference", "sample_logs/reference"])
        .args(["--no-poses", "--ground-truth", "sample_logs/ground_truth.csv"])
        .args(["--query", "sample_logs/query", "--output"])
        .arg(&s_dir)
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let dir_rows = rows(&s_dir.join("matches.csv"));
    let same = log_rows.iter().zip(&dir_rows).filter(|(a, b)| a[2] == b[2]).count();
    assert!(same >= 198, "{same} of 200 answers agree between the log and the folders");
}

#[test]
fn lag_zero_is_causal_and_streams_in_order() {
    let out = tempfile::tempdir().unwrap();
    let mut r1 = Vec::new();
    for lag in ["0", "10"] {
        let dir = out.path().join(lag);
        let run = camal()
            .args(["run", "pipelines/sample.toml", "--no-rerun", "--lag", lag, "--output"])
            .arg(&dir)
            .current_dir(repo())
            .output()
            .unwrap();
        assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
        let r = rows(&dir.join("matches.csv"));
        assert_eq!(r.len(), 200, "lag {lag}: every frame answered");
        assert!(r.iter().enumerate().all(|(i, row)| row[0] == i.to_string()), "lag {lag}: in frame order");
        r1.push(json(&dir.join("summary.json"))["recall_at"]["1"].as_f64().unwrap());
    }
    assert!(r1[0] >= 0.9, "causal R@1 {}", r1[0]);
    let off = camal()
        .args(["run", "pipelines/sample.toml", "--no-rerun", "--no-sequence", "--json", "--output"])
        .arg(out.path().join("off"))
        .current_dir(repo())
        .output()
        .unwrap();
    let s: serde_json::Value = serde_json::from_slice(&off.stdout).unwrap();
    assert!(s.get("single_image").is_none() && s.get("sequence").is_none(), "off: today's behaviour");
}

/// Writes a variant of the first `frames` Nordland frames and runs camal on it.
fn nordland_variant(kind: Kind, frames: usize, work: &Path, name: &str) -> serde_json::Value {
    let data = shared().unwrap().join("data/nordland-dev");
    let v = Variant::make(kind, frames, 2, 11);
    // The traverses cut to `frames`, then the variant of them.
    let cut = |season: &str| -> PathBuf {
        let dir = work.join(format!("cut-{season}"));
        if !dir.exists() {
            std::fs::create_dir_all(&dir).unwrap();
            let mut files: Vec<PathBuf> =
                std::fs::read_dir(data.join(season)).unwrap().map(|e| e.unwrap().path()).collect();
            files.sort();
            for f in files.iter().take(frames) {
                std::fs::copy(f, dir.join(f.file_name().unwrap())).unwrap();
            }
        }
        dir
    };
    let (summer, winter) = (cut("summer"), cut("winter"));
    let dir = work.join(name);
    let reference = v.write(&summer, &winter, &dir).unwrap();
    let run = camal()
        .args(["run", "pipelines/camal.toml", "--no-rerun", "--no-mcap", "--json"])
        .arg("--reference")
        .arg(&reference)
        .arg("--query")
        .arg(dir.join("query"))
        .arg("--ground-truth")
        .arg(dir.join("ground_truth.csv"))
        // One output folder per reference, so the codebook and database are reused.
        .arg("--output")
        .arg(work.join(if reference == summer { "out-full" } else { "out-detours" }))
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(run.status.success(), "{name}: {}", String::from_utf8_lossy(&run.stderr));
    let mut s: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    s["variant_ground_truth"] = serde_json::json!(v.ground_truth);
    s["matches"] = serde_json::json!(rows(
        &work.join(if reference == summer { "out-full" } else { "out-detours" }).join("matches.csv")
    ));
    s
}

#[test]
fn nordland_variants_speed_changes_stops_and_detours() {
    let Some(_) = shared() else { return };
    let work = tempfile::tempdir().unwrap();
    for (name, kind, min_r1) in [("aligned", Kind::Aligned, 0.93), ("speed", Kind::Speed, 0.87)] {
        let s = nordland_variant(kind, 999, work.path(), name);
        let (seq, image) =
            (s["recall_at"]["1"].as_f64().unwrap(), s["single_image"]["recall_at"]["1"].as_f64().unwrap());
        eprintln!("{name}: sequence R@1 {seq:.3}, single images {image:.3}");
        assert!(seq >= min_r1 && seq > image + 0.1, "{name}: sequence R@1 {seq}, single images {image}");
    }
    let s = nordland_variant(Kind::Detours, 999, work.path(), "detours");
    let gt = s["variant_ground_truth"].as_array().unwrap();
    let matches = s["matches"].as_array().unwrap();
    let (mut lost, mut confident) = (0, 0);
    for (g, m) in gt.iter().zip(matches) {
        if g.as_array().unwrap().is_empty() {
            lost += 1;
            let confidence: f64 = m[4].as_str().unwrap().parse().unwrap();
            confident += (confidence >= 0.5) as usize;
        }
    }
    assert!(lost > 100, "{lost} detour frames");
    let share = confident as f64 / lost as f64;
    eprintln!("detours: {confident} of {lost} detour frames confident, sequence R@1 {}", s["recall_at"]["1"]);
    assert!(share <= 0.02, "{confident} of {lost} detour frames reported as confident matches");
}
