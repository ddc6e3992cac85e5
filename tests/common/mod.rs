//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// `../shared` beside the repository, or None (with a message) when it is absent.
pub fn shared() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared");
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!("skipped: ../shared is not beside the repository (it holds the golden vectors and data)");
        None
    }
}

/// Reads a JSON file.
pub fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

pub fn f32s(v: &serde_json::Value) -> Vec<f32> {
    flat(v).into_iter().map(|x| x as f32).collect()
}

pub fn flat(v: &serde_json::Value) -> Vec<f64> {
    match v {
        serde_json::Value::Array(a) => a.iter().flat_map(flat).collect(),
        serde_json::Value::Number(n) => vec![n.as_f64().unwrap()],
        _ => panic!("not numeric: {v}"),
    }
}

/// Asserts |a - b| <= tol * max(1, |b|) elementwise.
pub fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * y.abs().max(1.0), "{what}[{i}]: {x} vs {y}");
    }
}

/// The camal binary built for these tests.
pub fn camal() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_camal"))
}

/// Runs `tests/python/SCRIPT` with `args` in the venv CAMAL_PYTHON names (the official
/// readers, numpy), asserting it succeeds; skipped with a message when it is not set.
pub fn python_check(script: &str, args: &[&std::ffi::OsStr]) {
    let Ok(py) = std::env::var("CAMAL_PYTHON") else {
        eprintln!("skipped the Python check {script}: CAMAL_PYTHON is not set (.ci/run sets it)");
        return;
    };
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python").join(script);
    let check = std::process::Command::new(py).arg(path).args(args).output().unwrap();
    assert!(
        check.status.success(),
        "{script}:\n{}\n{}",
        String::from_utf8_lossy(&check.stdout),
        String::from_utf8_lossy(&check.stderr)
    );
}

/// Checks an output log with the official Python `mcap` reader
/// (`tests/python/check_results_mcap.py`) when CAMAL_PYTHON names a venv with it.
pub fn check_results_mcap(path: &std::path::Path, queries: usize) {
    let queries = queries.to_string();
    python_check("check_results_mcap.py", &[path.as_os_str(), "--queries".as_ref(), queries.as_ref()]);
}
