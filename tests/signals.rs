//! Signals sent to a real camal process: SIGTERM, SIGHUP and SIGINT stop the run, the
//! frames in flight are finished, every output is finalised and the exit code is
//! 128 + the signal; a second signal cuts the draining short but still closes the
//! MCAP file properly (issue 16, defect 2).
#![cfg(unix)]

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::camal;

/// A reference folder (the sample's) and a long query folder (its frames five times
/// over), with a pipeline and an index built, so a match runs for several seconds.
fn long_run() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs");
    std::fs::create_dir_all(root.join("query")).unwrap();
    let frames: Vec<PathBuf> = {
        let mut v: Vec<PathBuf> =
            std::fs::read_dir(samples.join("query")).unwrap().map(|e| e.unwrap().path()).collect();
        v.sort();
        v
    };
    for k in 0..1500 {
        std::fs::copy(&frames[k % frames.len()], root.join(format!("query/q-{k:05}.jpg"))).unwrap();
    }
    let p = root.join("p.toml");
    std::fs::write(
        &p,
        format!(
            "[input]\nreference = \"{}\"\nquery = \"query\"\n[[layers]]\nname = \"b9.dw\"\nscale = 30.0\n[regions]\nn = 50\n[vlad]\nwords = 8\niterations = 5\ntrain_frames = 20\n[ground_truth]\ntolerance = 1\n[output]\ndir = \"out\"\n",
            samples.join("reference").display()
        ),
    )
    .unwrap();
    let idx = camal().arg("index").arg(&p).output().unwrap();
    assert!(idx.status.success(), "{}", String::from_utf8_lossy(&idx.stderr));
    (dir, p)
}

/// Starts `camal match`, waits until it has written some results, sends `signals`.
fn interrupted(p: &Path, signals: &[i32]) -> (std::process::Output, usize) {
    interrupted_after(p, signals, Duration::ZERO)
}

/// [`interrupted`], `delay` after the first results.
fn interrupted_after(p: &Path, signals: &[i32], delay: Duration) -> (std::process::Output, usize) {
    let child = camal()
        .arg("match")
        .arg(p)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let out_dir = p.parent().unwrap().join("out");
    let start = Instant::now();
    // The CSV is written beside its destination while the run goes on.
    let started = || {
        std::fs::read_dir(&out_dir).ok().is_some_and(|d| {
            d.flatten().any(|e| {
                let n = e.file_name().to_string_lossy().into_owned();
                n.starts_with(".matches.csv") && e.metadata().is_ok_and(|m| m.len() > 0)
            })
        })
    };
    while !started() {
        assert!(start.elapsed() < Duration::from_secs(120), "no results after two minutes");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(delay);
    for &s in signals {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(child.id() as i32, s) };
        std::thread::sleep(Duration::from_millis(5));
    }
    let out = child.wait_with_output().unwrap();
    let rows = std::fs::read_to_string(out_dir.join("matches.csv")).map(|s| s.lines().count() - 1).unwrap_or(0);
    (out, rows)
}

fn assert_finalised(p: &Path, rows: usize) {
    let out = p.parent().unwrap().join("out");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["queries"].as_u64().unwrap() as usize, rows, "the summary counts the written results");
    let log = camal::source::McapLog::open_all(&out.join("results.mcap")).unwrap();
    assert!(log.summary_problem.is_none(), "{:?}", log.summary_problem);
    let matches = log.channels.iter().find(|c| c.topic == "/camal/match").map_or(0, |c| c.messages);
    assert_eq!(matches as usize, rows);
    common::check_results_mcap(&out.join("results.mcap"), rows);
}

#[test]
fn sigterm_sighup_and_sigint_finalise_every_output() {
    let (_d, p) = long_run();
    for (sig, code) in [(libc::SIGTERM, 143), (libc::SIGHUP, 129), (libc::SIGINT, 130)] {
        let (out, rows) = interrupted(&p, &[sig]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "signal {sig}: {err}");
        assert!(rows > 0 && rows < 1500, "stopped part-way with results: {rows}");
        assert!(err.contains("interrupted"), "{err}");
        assert_finalised(&p, rows);
    }
}

#[test]
fn a_second_signal_stops_at_once_and_still_closes_the_log() {
    let (_d, p) = long_run();
    let (out, rows) = interrupted(&p, &[libc::SIGTERM, libc::SIGTERM]);
    assert_eq!(out.status.code(), Some(143), "{}", String::from_utf8_lossy(&out.stderr));
    assert_finalised(&p, rows);
}

#[test]
fn after_sigkill_no_output_is_half_written_and_recover_gets_the_results_back() {
    let (_d, p) = long_run();
    let out_dir = p.parent().unwrap().join("out");
    // Long enough after the first results for the MCAP writer to have closed a chunk.
    let (out, _) = interrupted_after(&p, &[libc::SIGKILL], Duration::from_secs(2));
    assert_eq!(out.status.code(), None, "killed");
    assert!(!out_dir.join("results.mcap").exists(), "results.mcap is complete or absent");
    assert!(!out_dir.join("matches.csv").exists(), "matches.csv is complete or absent");
    let tmp = std::fs::read_dir(&out_dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with(".results.mcap.camal-"))
        .expect("the run's MCAP, cut short, beside where results.mcap would be");
    let recovered = out_dir.join("recovered.mcap");
    let rec = camal().arg("recover").arg(&tmp).arg(&recovered).output().unwrap();
    assert!(rec.status.success(), "{}", String::from_utf8_lossy(&rec.stderr));
    let log = camal::source::McapLog::open_all(&recovered).unwrap();
    assert!(log.summary_problem.is_none(), "{:?}", log.summary_problem);
    let matches = log.channels.iter().find(|c| c.topic == "/camal/match").map_or(0, |c| c.messages);
    assert!(matches > 0, "the results written before the kill are back");
    if let Ok(py) = std::env::var("CAMAL_PYTHON") {
        let script = "import sys\nfrom mcap.reader import make_reader\nr = make_reader(open(sys.argv[1], 'rb'))\nn = sum(1 for _ in r.iter_messages(topics=['/camal/match']))\nassert n == int(sys.argv[2]), n\n";
        let check = std::process::Command::new(py)
            .args(["-c", script])
            .arg(&recovered)
            .arg(matches.to_string())
            .output()
            .unwrap();
        assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    }
}

/// Issue 32, item 9: `camal bench --large-map` ignored a SIGTERM for minutes (its map
/// generation and index training never looked at the signal). It now ends within
/// seconds and removes its temporary maps.
#[test]
fn the_large_map_bench_ends_at_a_signal_and_removes_its_maps() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let p = root.join("p.toml");
    std::fs::write(
        &p,
        format!(
            "[input]\nreference = {:?}\n[[layers]]\nname = \"b9.dw\"\nscale = 30.0\n[regions]\nn = 30\n[vlad]\nwords = 8\n\
             iterations = 5\n[descriptor]\ndims = 64\n[output]\ndir = \"out\"\n",
            repo.join("sample_logs/reference.mcap")
        ),
    )
    .unwrap();
    let db = root.join("out/reference.camaldb");
    let out = camal().arg("index").arg(&p).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut child = camal()
        .args(["bench", "--quick", "--no-stream", "--large-map", "--map-from"])
        .arg(&db)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut lines = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = Vec::new();
    for l in lines.by_ref() {
        let l = l.unwrap();
        seen.push(l.clone());
        if l.contains("large map, 100000 references") {
            break;
        }
    }
    assert!(seen.last().is_some_and(|l| l.contains("100000")), "the bench reached its large maps: {seen:?}");
    std::thread::sleep(Duration::from_millis(500));
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(pid as i32, libc::SIGTERM) };
    let signalled = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if signalled.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("the bench still runs a minute after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let rest: Vec<String> = lines.map_while(|l| l.ok()).collect();
    assert_eq!(status.code(), Some(143), "{rest:?}");
    assert!(signalled.elapsed() < Duration::from_secs(15), "ended {:?} after the signal", signalled.elapsed());
    let left = std::env::temp_dir().join(format!("camal-bench-{pid}"));
    assert!(!left.exists(), "{} is left behind", left.display());
}
