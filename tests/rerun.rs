//! Rerun recordings: written on the sample logs, read back with the official
//! rerun-sdk (0.36.3): every entity present with one row per query frame, failures
//! listed, the log's clock as a timeline, and the review layout.
#![cfg(feature = "rerun")]

mod common;

use std::path::Path;

use common::camal;

#[test]
fn sample_recording_has_every_entity() {
    let dir = tempfile::tempdir().unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let rrd = dir.path().join("sample.rrd");
    let out = camal()
        .args(["run", "pipelines/sample.toml", "--every", "4", "--tolerance", "1", "--no-mcap", "--output"])
        .arg(dir.path())
        .arg("--rerun-save")
        .arg(&rrd)
        .current_dir(repo)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let size = std::fs::metadata(&rrd).unwrap().len();
    assert!(size > 10_000, "recording is {size} bytes");
    let Ok(py) = std::env::var("CAMAL_PYTHON") else {
        eprintln!(
            "skipped the rerun-sdk check: CAMAL_PYTHON is not set (.ci/run sets it to a venv with rerun-sdk==0.36.3)"
        );
        return;
    };
    let check = std::process::Command::new(py)
        .arg(repo.join("tests/python/check_rerun.py"))
        .arg(&rrd)
        .args(["--queries", "50", "--layers", "b9.dw", "b10.dw", "--every", "4", "--log"])
        .arg(repo.join("sample_logs/query.mcap"))
        .output()
        .unwrap();
    if check.status.code() == Some(77) {
        eprintln!("skipped the rerun-sdk check: {}", String::from_utf8_lossy(&check.stdout).trim());
        return;
    }
    assert!(
        check.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&check.stdout),
        String::from_utf8_lossy(&check.stderr)
    );
}

#[test]
fn rerun_flags_explain_themselves() {
    let out = camal().args(["run", "--help"]).output().unwrap();
    let h = String::from_utf8_lossy(&out.stdout);
    for f in ["--rerun-save", "--rerun-connect", "--rerun-spawn"] {
        assert!(h.contains(f), "{h}");
    }
}
