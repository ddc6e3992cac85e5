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
