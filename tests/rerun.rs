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
        .args(["--queries", "50", "--layers", "b9.dw", "b10.dw", "--every", "4", "--map", "geo", "--log"])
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

/// Runs camal on a small copy of the sample drive, streaming to `url`, with `signal`
/// sent after `after` when given; returns (exit code, stderr, out dir), killing it and
/// failing if it has not ended within two minutes.
fn connect_run(url: &str, signal: Option<(i32, std::time::Duration)>) -> (Option<i32>, String, tempfile::TempDir) {
    let (code, err, dir, _) = connect_run_timed(url, signal);
    (code, err, dir)
}

/// [`connect_run`], also returning how long the run took.
fn connect_run_timed(
    url: &str,
    signal: Option<(i32, std::time::Duration)>,
) -> (Option<i32>, String, tempfile::TempDir, std::time::Duration) {
    let dir = tempfile::tempdir().unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut child = camal()
        .args(["run", "pipelines/sample.toml", "--every", "4", "--tolerance", "1", "--rerun-connect", url, "--output"])
        .arg(dir.path())
        .current_dir(repo)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    let mut signalled = false;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            return (status.code(), err, dir, started.elapsed());
        }
        if let Some((sig, after)) = signal.filter(|_| !signalled) {
            if started.elapsed() >= after {
                // SAFETY: a signal to our own child.
                unsafe { libc::kill(child.id() as i32, sig) };
                signalled = true;
            }
        }
        if started.elapsed() > std::time::Duration::from_secs(120) {
            let _ = child.kill();
            panic!("camal still running after two minutes streaming to {url}");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// Issue 32, item 8: `--rerun-connect` to a port with nothing listening wrote every
/// output, then waited for ever; SIGTERM did not end it. Loopback ports only.
#[test]
fn a_viewer_that_is_not_there_is_a_warning_and_a_signal_always_ends_the_run() {
    // A port that was just free: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let (code, err, dir) = connect_run(&url, None);
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("no viewer listens") && err.contains(&port.to_string()), "{err}");
    for f in ["matches.csv", "summary.json", "results.mcap"] {
        assert!(dir.path().join(f).exists(), "{f}: {err}");
    }

    // Something that takes the connection and never answers: the run still ends, with
    // its outputs, and a SIGTERM part way ends it too.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    std::thread::spawn(move || {
        let mut held = Vec::new();
        for s in listener.incoming().flatten() {
            held.push(s);
        }
    });
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let (code, err, dir) = connect_run(&url, None);
    assert_eq!(code, Some(0), "{err}");
    assert!(dir.path().join("summary.json").exists(), "{err}");
    // A viewer that never answers holds the end of the run for 10 s: at 3 s the run is
    // still going, and the signal must end it at once, as interrupted.
    let (code, err, _dir, took) = connect_run_timed(&url, Some((libc::SIGTERM, std::time::Duration::from_secs(3))));
    assert_eq!(code, Some(143), "ended by the signal: {err}");
    assert!(took < std::time::Duration::from_secs(8), "the signal ended it {took:?} after the start: {err}");
}
