//! camal never writes into its inputs, by whatever path an output names them, and two
//! runs never write one output directory at once (issue 16). Every attempt leaves the
//! inputs byte-identical.

mod common;

use std::path::{Path, PathBuf};

use common::camal;

/// A workspace with copies of the sample logs (so nothing in the repository is at
/// risk) and a pipeline on them.
fn workspace() -> (tempfile::TempDir, PathBuf, PathBuf, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs");
    let (r, q) = (root.join("r.mcap"), root.join("q.mcap"));
    std::fs::copy(samples.join("reference.mcap"), &r).unwrap();
    std::fs::copy(samples.join("query.mcap"), &q).unwrap();
    let p = root.join("p.toml");
    std::fs::write(
        &p,
        "[input]\nreference = \"r.mcap\"\nquery = \"q.mcap\"\nevery = 10\n[[layers]]\nname = \"b9.dw\"\nscale = 30.0\n[regions]\nn = 30\n[vlad]\nwords = 8\niterations = 5\n[ground_truth]\ntolerance = 1\n[output]\ndir = \"out\"\n",
    )
    .unwrap();
    (dir, root, p, q)
}

fn digest(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

fn run(p: &Path, extra: &[&str]) -> std::process::Output {
    camal().arg("run").arg(p).args(extra).output().unwrap()
}

#[test]
fn outputs_naming_an_input_are_refused_and_the_input_is_untouched() {
    let (_d, root, p, q) = workspace();
    let r = root.join("r.mcap");
    let (before_q, before_r) = (digest(&q), digest(&r));
    // The recording pointed at the query log, at the reference log, at a symlink to it.
    std::os::unix::fs::symlink(&q, root.join("link.rrd")).unwrap();
    for target in [q.clone(), r.clone(), root.join("link.rrd")] {
        let out = run(&p, &["--rerun-save", target.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{}: {err}", target.display());
        assert!(err.contains("refusing to write over an input"), "{err}");
    }
    // results.mcap in the output directory is a hard link to the query log.
    std::fs::create_dir_all(root.join("out")).unwrap();
    std::fs::hard_link(&q, root.join("out/results.mcap")).unwrap();
    let out = run(&p, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("results.mcap") && err.contains("q.mcap"), "{err}");
    assert_eq!(digest(&q), before_q, "the query log is byte-identical");
    assert_eq!(digest(&r), before_r, "the reference log is byte-identical");
}

#[test]
fn outputs_appear_whole_and_no_temporary_file_is_left() {
    let (_d, root, p, _) = workspace();
    let out = run(&p, &["--rerun-save", root.join("out/run.rrd").to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let names: Vec<String> = std::fs::read_dir(root.join("out"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    for f in ["results.mcap", "matches.csv", "summary.json", "run.rrd", "reference.camaldb", "codebook.safetensors"] {
        assert!(names.iter().any(|n| n == f), "{f} in {names:?}");
    }
    assert!(!names.iter().any(|n| n.ends_with(".tmp")), "no temporary files left: {names:?}");
}

#[test]
fn a_second_run_on_a_locked_output_directory_is_refused_naming_the_first() {
    let (_d, root, p, _) = workspace();
    std::fs::create_dir_all(root.join("out")).unwrap();
    let held = camal::files::DirLock::take(&root.join("out")).unwrap();
    let out = run(&p, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("another camal run") && err.contains(&std::process::id().to_string()), "{err}");
    assert!(!root.join("out/matches.csv").exists(), "nothing was written");
    drop(held);
    let out = run(&p, &[]);
    assert!(out.status.success(), "runs once the lock is free: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn two_concurrent_runs_never_corrupt_the_output() {
    let (_d, root, p, _) = workspace();
    let a = camal()
        .arg("run")
        .arg(&p)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let b = camal()
        .arg("run")
        .arg(&p)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    let ok = [a.status.success(), b.status.success()];
    assert!(ok.iter().any(|&s| s), "one of them runs");
    for o in [&a, &b] {
        if !o.status.success() {
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(err.contains("another camal run"), "the other is refused: {err}");
        }
    }
    let log = camal::source::McapLog::open_all(&root.join("out/results.mcap")).unwrap();
    assert!(log.summary_problem.is_none(), "{:?}", log.summary_problem);
}

/// Issue 32, items 5 and 16 (part): `camal recover` onto a full filesystem said
/// "attempted another write after a write method failed" and left its temporary file.
/// Needs root (a 64 KiB tmpfs is mounted for it); skips elsewhere.
#[test]
fn recover_onto_a_full_disk_names_the_reason_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("small");
    std::fs::create_dir(&mnt).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"])
        .arg(&mnt)
        .output()
        .is_ok_and(|o| o.status.success());
    if !mounted {
        eprintln!("skipped: cannot mount a small tmpfs here (needs root)");
        return;
    }
    struct Unmount(std::path::PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount").arg(&self.0).status();
        }
    }
    let _guard = Unmount(mnt.clone());
    let log = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query.mcap");
    let out = common::camal().arg("recover").arg(&log).arg(mnt.join("out.mcap")).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("out.mcap") && err.contains("No space left on device"), "{err}");
    assert!(!err.contains("another write"), "{err}");
    let left: Vec<_> = std::fs::read_dir(&mnt).unwrap().flatten().map(|e| e.file_name()).collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}
