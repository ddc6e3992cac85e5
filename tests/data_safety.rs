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

/// A small tmpfs at `dir/name` for as long as the guard lives (`ro`: mounted
/// read-only), or None where mounting needs a root this test does not have.
fn small_fs(dir: &Path, name: &str, options: &str) -> Option<Unmount> {
    let mnt = dir.join(name);
    std::fs::create_dir_all(&mnt).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", options, "tmpfs"])
        .arg(&mnt)
        .output()
        .is_ok_and(|o| o.status.success());
    mounted.then_some(Unmount(mnt))
}

struct Unmount(PathBuf);

impl Drop for Unmount {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}

fn ok(args: &[&std::ffi::OsStr]) -> String {
    let out = camal().args(args).output().unwrap();
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn refused(args: &[&std::ffi::OsStr]) -> String {
    let out = camal().args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
    err
}

fn os(s: &str) -> &std::ffi::OsStr {
    std::ffi::OsStr::new(s)
}

/// Issue 32, item 1: `index --database` onto the pipeline's projection file and
/// `--rerun-save` onto the projection, the map or the codebook cache exited 0 and the
/// file was gone; `--rerun-save` onto an input was refused only after the map was
/// written.
#[test]
fn the_maps_own_files_are_inputs_and_refused_before_any_work() {
    let (_d, root, p, _) = workspace();
    let text = std::fs::read_to_string(&p).unwrap();
    let train = root.join("train.toml");
    std::fs::write(&train, text.replace("[output]", "[descriptor]\ndims = 8\n[output]")).unwrap();
    let (cb, proj) = (root.join("cb.safetensors"), root.join("proj.safetensors"));
    ok(&[os("vocab"), train.as_os_str(), os("--codebook"), cb.as_os_str(), os("--projection"), proj.as_os_str()]);
    let named = root.join("named.toml");
    std::fs::write(
        &named,
        text.replace("[output]", "[descriptor]\ndims = 8\nprojection = \"proj.safetensors\"\n[output]")
            .replace("[vlad]\n", "[vlad]\ncodebook = \"cb.safetensors\"\n"),
    )
    .unwrap();
    let before = digest(&proj);
    let err = refused(&[os("index"), named.as_os_str(), os("--database"), proj.as_os_str()]);
    assert!(err.contains("proj.safetensors") && err.contains("refusing to write over"), "{err}");
    let err = refused(&[os("run"), named.as_os_str(), os("--rerun-save"), proj.as_os_str()]);
    assert!(err.contains("refusing to write over"), "{err}");
    assert!(!root.join("out/reference.camaldb").exists(), "refused before the map was written: {err}");
    assert_eq!(digest(&proj), before, "the projection is intact");

    // The cached codebook and the map of a plain pipeline, for `match` and for a
    // first `run` (the cache does not exist yet: refused by its place).
    let err =
        refused(&[os("run"), p.as_os_str(), os("--rerun-save"), root.join("out/codebook.safetensors").as_os_str()]);
    assert!(err.contains("codebook.safetensors") && err.contains("refusing to write over"), "{err}");
    assert!(!root.join("out/codebook.safetensors").exists(), "refused before training: {err}");
    ok(&[os("index"), p.as_os_str()]);
    let (cache, map) = (root.join("out/codebook.safetensors"), root.join("out/reference.camaldb"));
    let (cache_before, map_before) = (digest(&cache), digest(&map));
    for target in [&cache, &map] {
        let err = refused(&[os("match"), p.as_os_str(), os("--rerun-save"), target.as_os_str()]);
        assert!(err.contains("refusing to write over"), "{err}");
        assert!(!root.join("out/matches.csv").exists(), "refused before matching: {err}");
    }
    let err = refused(&[os("index"), p.as_os_str(), os("--database"), cache.as_os_str()]);
    assert!(err.contains("refusing to write over"), "{err}");
    assert_eq!((digest(&cache), digest(&map)), (cache_before, map_before), "the map's files are intact");
}

/// Issue 32, item 2: a file named with a newline made a database that no longer read
/// ("... descriptors but ... names"), and `--append` then destroyed a working map.
#[test]
fn any_file_name_round_trips_through_a_map_and_its_appends() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs");
    for (sub, from) in [("ref", "reference"), ("query", "query")] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
        for i in 0..4 {
            let name = format!("frame-{i:05}.jpg");
            std::fs::copy(samples.join(from).join(&name), root.join(sub).join(&name)).unwrap();
        }
    }
    let odd = "frame-00003\nx \\n \"quoted\".jpg";
    std::fs::copy(samples.join("query/frame-00005.jpg"), root.join("query").join(odd)).unwrap();
    let p = root.join("p.toml");
    std::fs::write(
        &p,
        "[input]\nreference = \"ref\"\nquery = \"query\"\n[[layers]]\nname = \"b9.dw\"\nscale = 10.0\n[regions]\nn = 20\n\
         [vlad]\nwords = 4\niterations = 5\n[output]\ndir = \"out\"\n",
    )
    .unwrap();
    ok(&[os("index"), p.as_os_str()]);
    let query = root.join("query");
    ok(&[os("index"), p.as_os_str(), os("--append"), os("--reference"), query.as_os_str()]);
    let db = camal::Database::load(&root.join("out/reference.camaldb")).unwrap();
    assert_eq!(db.len(), 9);
    assert_eq!(db.names.iter().filter(|n| n.as_str() == odd).count(), 1, "{:?}", db.names);
    ok(&[os("info"), root.join("out/reference.camaldb").as_os_str()]);
    ok(&[os("match"), p.as_os_str(), os("--no-rerun")]);
    // A plain run on that folder as its reference.
    ok(&[
        os("run"),
        p.as_os_str(),
        os("--no-rerun"),
        os("--reference"),
        query.as_os_str(),
        os("-o"),
        root.join("o2").as_os_str(),
    ]);
    assert_eq!(camal::Database::load(&root.join("o2/reference.camaldb")).unwrap().len(), 5);
}

/// Issue 32, item 3: on a full filesystem an append replaced the index before the
/// database failed to write, leaving a stale pair and a zero-length temporary file.
/// Needs root (a 16 MiB tmpfs); skips elsewhere.
#[test]
fn a_failed_append_leaves_the_old_map_and_index_and_no_temporary_file() {
    let (_d, root, p, q) = workspace();
    let Some(fs) = small_fs(&root, "small", "size=16m") else {
        eprintln!("skipped: cannot mount a small tmpfs here (needs root)");
        return;
    };
    let text = std::fs::read_to_string(&p).unwrap().replace("every = 10\n", "");
    std::fs::write(&p, &text).unwrap();
    let pi = root.join("pi.toml");
    std::fs::write(&pi, text.replace("[output]", "[index]\nlists = 4\npq_bytes = 8\n[output]")).unwrap();
    let map = fs.0.join("map.camaldb");
    ok(&[os("index"), p.as_os_str(), os("--database"), map.as_os_str()]);
    ok(&[
        os("index"),
        pi.as_os_str(),
        os("--database"),
        map.as_os_str(),
        os("--append"),
        os("--reference"),
        q.as_os_str(),
    ]);
    let (db_before, ix_before) = (digest(&map), digest(&map.with_extension("camalidx")));
    // Fill the filesystem.
    let mut filler = std::fs::File::create(fs.0.join("filler")).unwrap();
    let block = vec![0u8; 1 << 16];
    while std::io::Write::write_all(&mut filler, &block).is_ok() {}
    drop(filler);
    let args = [
        os("index"),
        pi.as_os_str(),
        os("--database"),
        map.as_os_str(),
        os("--append"),
        os("--reference"),
        q.as_os_str(),
    ];
    let err = refused(&args);
    assert!(err.contains("No space left on device") && err.contains("map.camal"), "{err}");
    assert_eq!(digest(&map), db_before, "the database is untouched");
    assert_eq!(digest(&map.with_extension("camalidx")), ix_before, "the index is untouched");
    let left: Vec<String> = std::fs::read_dir(&fs.0)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
    ok(&[os("match"), pi.as_os_str(), os("--no-rerun"), os("--database"), map.as_os_str()]);
}

/// Issue 32, item 4: two appends to one database from different output directories
/// both exited 0 and the map lost one drive.
#[test]
fn a_database_being_written_is_locked_against_a_second_writer() {
    let (_d, root, p, q) = workspace();
    // Beside the codebook it was built with, which every append finds there.
    let map = root.join("out/shared.camaldb");
    ok(&[os("index"), p.as_os_str(), os("--database"), map.as_os_str()]);
    let before = digest(&map);
    let held = camal::files::DatabaseLock::take(&map).unwrap();
    let err = refused(&[
        os("index"),
        p.as_os_str(),
        os("--database"),
        map.as_os_str(),
        os("--append"),
        os("--reference"),
        q.as_os_str(),
        os("-o"),
        root.join("other").as_os_str(),
    ]);
    assert!(err.contains("shared.camaldb") && err.contains(&std::process::id().to_string()), "{err}");
    assert_eq!(digest(&map), before);
    drop(held);
    // Two at once: every drive that was reported appended is in the map.
    let spawn = |o: &str| {
        camal()
            .args([
                os("index"),
                p.as_os_str(),
                os("--database"),
                map.as_os_str(),
                os("--append"),
                os("--reference"),
                q.as_os_str(),
                os("-o"),
                root.join(o).as_os_str(),
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn("oa"), spawn("ob"));
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    let appended = [&a, &b].iter().filter(|o| o.status.success()).count();
    for o in [&a, &b] {
        if !o.status.success() {
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(err.contains("another camal command"), "{err}");
        }
    }
    let refs = camal::Database::load(&map).unwrap().len();
    assert_eq!(refs, 20 * (1 + appended), "{appended} appends reported");
}

/// Issue 32, item 15 (part): on a read-only filesystem `vocab --codebook` failed only
/// after its k-means and `index --database` only after encoding. Needs root; skips
/// elsewhere.
#[test]
fn an_unwritable_codebook_or_database_is_refused_before_the_work() {
    let (_d, root, p, _) = workspace();
    let Some(fs) = small_fs(&root, "ro", "ro,size=64k") else {
        eprintln!("skipped: cannot mount a read-only tmpfs here (needs root)");
        return;
    };
    let err = refused(&[os("vocab"), p.as_os_str(), os("--codebook"), fs.0.join("cb.safetensors").as_os_str()]);
    assert!(err.contains("not writable") && !err.contains("k-means"), "{err}");
    assert!(!err.contains("codebook: 8 words"), "refused before training: {err}");
    let err = refused(&[os("index"), p.as_os_str(), os("--database"), fs.0.join("map.camaldb").as_os_str()]);
    assert!(err.contains("not writable"), "{err}");
    assert!(!root.join("out/codebook.safetensors").exists(), "refused before training: {err}");
}

/// (attachments as (name, media type, data), metadata as (name, map)) of an MCAP file,
/// read with the mcap crate's linear reader.
type Extras = (Vec<(String, String, Vec<u8>)>, Vec<(String, std::collections::BTreeMap<String, String>)>);

fn extras(path: &Path) -> Extras {
    let bytes = std::fs::read(path).unwrap();
    let (mut a, mut m) = (Vec::new(), Vec::new());
    for r in mcap::read::LinearReader::new(&bytes).unwrap() {
        match r.unwrap() {
            mcap::records::Record::Attachment { header, data, .. } => {
                a.push((header.name, header.media_type, data.into_owned()))
            }
            mcap::records::Record::Metadata(md) => m.push((md.name, md.metadata)),
            _ => {}
        }
    }
    (a, m)
}

/// Issue 32, item 6: `camal recover` dropped the `camal` and `camal.summary` metadata
/// of a results file and the conformance logs' attachments and metadata records.
#[test]
fn recover_keeps_attachments_and_metadata() {
    let (_d, root, p, _) = workspace();
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/mcap/conformance");
    let mut logs = Vec::new();
    if shared.is_dir() {
        for name in ["OneAttachment/OneAttachment.mcap", "OneMetadata/OneMetadata-mdx-st-sum.mcap"] {
            logs.push(shared.join(name));
        }
        logs.extend(
            std::fs::read_dir(shared.join("TenMessagesOneAttachment"))
                .unwrap()
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
                .take(4),
        );
    } else {
        eprintln!("../shared is missing: the conformance logs are not tried");
    }
    ok(&[os("run"), p.as_os_str(), os("--no-rerun")]);
    logs.push(root.join("out/results.mcap"));
    for (i, log) in logs.iter().enumerate() {
        let out = root.join(format!("recovered-{i}.mcap"));
        ok(&[os("recover"), log.as_os_str(), out.as_os_str()]);
        let (want, got) = (extras(log), extras(&out));
        assert!(!want.0.is_empty() || !want.1.is_empty(), "{} has attachments or metadata", log.display());
        assert_eq!(got, want, "{}", log.display());
    }
    let names: Vec<String> = extras(logs.last().unwrap()).1.into_iter().map(|(n, _)| n).collect();
    assert!(names.contains(&"camal".to_string()) && names.contains(&"camal.summary".to_string()), "{names:?}");
    // Given a directory to write to: refused, and nothing is left beside it.
    let err = refused(&[os("recover"), logs.last().unwrap().as_os_str(), root.join("out").as_os_str()]);
    assert!(err.contains("is a directory"), "{err}");
    let left: Vec<_> = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// Issue 32, item 5: disk full during `camal match` into a directory holding an
/// earlier good run left the old `matches.csv` and `results.mcap` beside a new
/// `summary.json` describing the failed run, with no error field. Needs root (a small
/// tmpfs); skips elsewhere.
#[test]
fn a_run_that_cannot_write_its_outputs_leaves_one_runs_set_and_says_why() {
    let (_d, root, p, _) = workspace();
    let Some(fs) = small_fs(&root, "small", "size=4m") else {
        eprintln!("skipped: cannot mount a small tmpfs here (needs root)");
        return;
    };
    let out = fs.0.join("out");
    ok(&[os("run"), p.as_os_str(), os("--no-rerun"), os("-o"), out.as_os_str()]);
    let old_csv = std::fs::read(out.join("matches.csv")).unwrap();
    // Fill the filesystem but for a few KiB: room for a summary, not for a results log.
    let spare = fs.0.join("spare");
    std::fs::write(&spare, vec![0u8; 12 << 10]).unwrap();
    let mut filler = std::fs::File::create(fs.0.join("filler")).unwrap();
    let block = vec![0u8; 4096];
    while std::io::Write::write_all(&mut filler, &block).is_ok() {}
    drop(filler);
    std::fs::remove_file(&spare).unwrap();
    let o = camal().args([os("match"), p.as_os_str(), os("--no-rerun"), os("-o"), out.as_os_str()]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("No space left on device"), "{err}");
    let names: Vec<String> =
        std::fs::read_dir(&out).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    assert!(!names.iter().any(|n| n.ends_with(".tmp")), "temporary files left: {names:?}");
    match std::fs::read_to_string(out.join("summary.json")) {
        Ok(text) => {
            let s: serde_json::Value = serde_json::from_str(&text).unwrap();
            assert!(s["error"].as_str().is_some_and(|e| e.contains("No space left")), "{s}");
            let listed: Vec<&str> = s["outputs"].as_array().unwrap().iter().filter_map(|v| v.as_str()).collect();
            for f in ["matches.csv", "results.mcap"] {
                assert_eq!(out.join(f).exists(), listed.contains(&f), "{f}: {names:?} against {listed:?}");
            }
        }
        // No room even for the summary: then nothing of either run's results is left.
        Err(_) => {
            for f in ["matches.csv", "results.mcap"] {
                assert!(!out.join(f).exists(), "{f} without a summary: {names:?}");
            }
        }
    }
    if out.join("matches.csv").exists() {
        assert_eq!(std::fs::read(out.join("matches.csv")).unwrap(), old_csv, "this run's answers are the same");
    }
}
