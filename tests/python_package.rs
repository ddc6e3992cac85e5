//! The Python package (`python/`, installed with `pip install ./python` into the venv
//! CAMAL_PYTHON names, as .ci/run does) against this build's CLI: its pytest suite.
//! After changing the crate, install the package again for this test to see it.

use std::path::Path;
use std::process::Command;

#[test]
fn python_package_passes_its_tests() {
    let Ok(py) = std::env::var("CAMAL_PYTHON") else {
        eprintln!("skipped the Python package tests: CAMAL_PYTHON is not set (.ci/run sets it to a venv with `pip install ./python pytest`)");
        return;
    };
    let has = |module: &str| {
        Command::new(&py).args(["-c", &format!("import {module}")]).output().is_ok_and(|o| o.status.success())
    };
    if !has("camal") || !has("pytest") {
        eprintln!("skipped the Python package tests: {py} has no `camal` or `pytest` (pip install ./python pytest)");
        return;
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(&py)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", "python/tests"])
        .env("CAMAL_BIN", env!("CARGO_BIN_EXE_camal"))
        .current_dir(repo)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
}

/// What `pip install "./python[ray]"` gives a fresh venv, as the README says to install
/// it for Ray: everything `camal.ray` imports, mcap included (without it Ray's MCAP
/// datasource fails at once). pip's resolver answers for a new, empty venv (`--dry-run
/// --report`), so this needs the package index, not an install of Ray.
#[test]
fn the_ray_extra_in_a_fresh_venv_brings_what_camal_ray_needs() {
    let Ok(py) = std::env::var("CAMAL_PYTHON") else {
        eprintln!("skipped: CAMAL_PYTHON is not set (.ci/run sets it)");
        return;
    };
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let venv = dir.path().join("venv");
    let ok = Command::new(&py).arg("-m").arg("venv").arg(&venv).status().unwrap();
    assert!(ok.success(), "cannot make a venv with {py}");
    let report = dir.path().join("report.json");
    let out = Command::new(venv.join("bin/pip"))
        .args(["install", "--quiet", "--disable-pip-version-check", "--dry-run", "--ignore-installed", "--report"])
        .arg(&report)
        .arg("./python[ray]")
        .current_dir(repo)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    if !out.status.success()
        && ["NewConnectionError", "Failed to establish", "name resolution"].iter().any(|s| err.contains(s))
    {
        eprintln!("skipped: the package index is not reachable: {err}");
        return;
    }
    assert!(out.status.success(), "{err}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let names: Vec<String> = report["install"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["metadata"]["name"].as_str().unwrap().to_ascii_lowercase())
        .collect();
    // camal.ray: ray.data (pyarrow, pandas), its MCAP datasource (mcap), Ray's dashboard
    // client (aiohttp) and the extension itself.
    for needed in ["camal", "ray", "mcap", "pyarrow", "pandas", "aiohttp", "numpy"] {
        assert!(names.iter().any(|n| n == needed), "a fresh venv would lack {needed}: {names:?}");
    }
}
