//! Bad input gets a clear error naming the file and the problem, exit code 1, and no
//! panic.

mod common;

use std::path::{Path, PathBuf};

use common::camal;

/// A temporary workspace with a few real sample images in `ref/` and `query/`.
fn workspace() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs");
    for (sub, from) in [("ref", "reference"), ("query", "query")] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
        for i in 0..4 {
            let name = format!("frame-{i:05}.jpg");
            std::fs::copy(samples.join(from).join(&name), root.join(sub).join(&name)).unwrap();
        }
    }
    (dir, root)
}

fn pipeline(root: &Path, extra: &str) -> PathBuf {
    let p = root.join("p.toml");
    let text = format!(
        "[input]\nreference = \"ref\"\nquery = \"query\"\n[[layers]]\nname = \"b9.dw\"\nscale = 10.0\n[regions]\nn = 20\n[vlad]\nwords = 4\niterations = 5\n{extra}\n[output]\ndir = \"out\"\n"
    );
    std::fs::write(&p, text).unwrap();
    p
}

/// Runs camal and returns (exit code, stderr), asserting it did not panic.
fn fails(args: &[&std::ffi::OsStr]) -> (i32, String) {
    let out = camal().args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!err.contains("panicked"), "camal panicked: {err}");
    assert!(!out.status.success(), "expected failure, stderr: {err}");
    (out.status.code().unwrap_or(-1), err)
}

fn os(s: &str) -> &std::ffi::OsStr {
    std::ffi::OsStr::new(s)
}

#[test]
fn empty_folder_is_named() {
    let (_d, root) = workspace();
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let p = pipeline(&root, "");
    let (code, err) = fails(&[os("run"), p.as_os_str(), os("--reference"), empty.as_os_str()]);
    assert_eq!(code, 1);
    assert!(err.contains("empty") && err.contains("no images"), "{err}");
}

#[test]
fn missing_folder_is_named() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let (_, err) = fails(&[os("run"), p.as_os_str(), os("--query"), os("/nonexistent/query")]);
    assert!(err.contains("/nonexistent/query") && err.contains("does not exist"), "{err}");
}

#[test]
fn corrupt_image_is_named() {
    let (_d, root) = workspace();
    std::fs::write(root.join("query/frame-00002.jpg"), b"\xff\xd8\xff\xe0 this is not a jpeg").unwrap();
    let p = pipeline(&root, "");
    let (code, err) = fails(&[os("run"), p.as_os_str()]);
    assert_eq!(code, 1);
    assert!(err.contains("frame-00002.jpg") && err.contains("cannot decode image"), "{err}");
}

#[test]
fn truncated_png_is_named() {
    let (_d, root) = workspace();
    let img = image::RgbImage::from_pixel(40, 30, image::Rgb([10, 200, 30]));
    let png = root.join("ref/frame-00009.png");
    img.save(&png).unwrap();
    let bytes = std::fs::read(&png).unwrap();
    std::fs::write(&png, &bytes[..bytes.len() / 2]).unwrap();
    let p = pipeline(&root, "");
    let (_, err) = fails(&[os("run"), p.as_os_str()]);
    assert!(err.contains("frame-00009.png") && err.contains("cannot decode"), "{err}");
}

#[test]
fn missing_model_file_says_where_models_come_from() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let (_, err) = fails(&[os("run"), p.as_os_str(), os("--model"), os("/nope/model.safetensors")]);
    assert!(err.contains("/nope/model.safetensors") && err.contains("not found") && err.contains("default"), "{err}");
}

#[test]
fn garbage_model_file_is_rejected() {
    let (_d, root) = workspace();
    let m = root.join("model.safetensors");
    std::fs::write(&m, b"not a model at all").unwrap();
    let p = pipeline(&root, "");
    let (_, err) = fails(&[os("run"), p.as_os_str(), os("--model"), m.as_os_str()]);
    assert!(err.contains("model.safetensors") && err.contains("not a valid model file"), "{err}");
}

#[test]
fn unknown_key_in_pipeline_is_named() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "[regions2]\nn = 3\n");
    let (_, err) = fails(&[os("run"), p.as_os_str()]);
    assert!(err.contains("p.toml") && err.contains("regions2"), "{err}");
}

#[test]
fn bad_values_in_pipeline_are_named() {
    let (_d, root) = workspace();
    for (extra, needle) in [
        ("[match]\ntop_k = 0\n", "top_k"),
        ("[model]\ninput_size = [4, 4]\n", "input_size"),
        ("[ground_truth]\ntolerance = -1\n", "tolerance"),
        ("[match]\nstorage = \"f8\"\n", "storage"),
    ] {
        let p = pipeline(&root, extra);
        let (_, err) = fails(&[os("run"), p.as_os_str()]);
        assert!(err.contains("p.toml") && err.contains(needle), "{extra}: {err}");
    }
    let p = root.join("p.toml");
    std::fs::write(&p, "[[layers]]\nname = \"conv99\"\n").unwrap();
    let (_, err) = fails(&[os("run"), p.as_os_str(), os("--reference"), root.join("ref").as_os_str()]);
    assert!(err.contains("conv99") && err.contains("b9.dw"), "{err}");
}

#[test]
fn missing_pipeline_file_is_named() {
    let (_, err) = fails(&[os("run"), os("/nope/pipeline.toml")]);
    assert!(err.contains("/nope/pipeline.toml"), "{err}");
}

#[test]
fn wrong_codebook_is_rejected() {
    let (_d, root) = workspace();
    let cb = root.join("cb.safetensors");
    std::fs::write(&cb, b"garbage").unwrap();
    let p = pipeline(&root, "");
    // A garbage file, then a valid codebook of the wrong dimension.
    let text =
        std::fs::read_to_string(&p).unwrap().replace("iterations = 5", "iterations = 5\ncodebook = \"cb.safetensors\"");
    std::fs::write(&p, text).unwrap();
    let (_, err) = fails(&[os("run"), p.as_os_str()]);
    assert!(err.contains("cb.safetensors") && err.contains("not a valid codebook"), "{err}");
    camal::vlad::Codebook::new(4, 8, vec![0.5; 32], String::new()).save(&cb).unwrap();
    let (_, err) = fails(&[os("run"), p.as_os_str()]);
    assert!(err.contains("cb.safetensors") && err.contains("8 dimensions") && err.contains("672"), "{err}");
}

#[test]
fn database_from_another_pipeline_is_refused() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let out = camal().args([os("index"), p.as_os_str()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let db = root.join("out/reference.camaldb");
    assert!(db.is_file());
    // Same codebook settings but another N: the database must not be used.
    let text = std::fs::read_to_string(&p).unwrap().replace("n = 20", "n = 25");
    let p2 = root.join("p2.toml");
    std::fs::write(&p2, text).unwrap();
    let (_, err) = fails(&[os("match"), p2.as_os_str(), os("--database"), db.as_os_str()]);
    assert!(err.contains("reference.camaldb") && err.contains("different pipeline"), "{err}");
    // Garbage database.
    std::fs::write(&db, b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ").unwrap();
    let (_, err) = fails(&[os("match"), p.as_os_str()]);
    assert!(err.contains("reference.camaldb") && err.contains("not a valid reference database"), "{err}");
}

#[test]
fn bad_ground_truth_is_named() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let gt = root.join("gt.csv");
    std::fs::write(&gt, "query,refs\n0,1\n").unwrap();
    let (_, err) = fails(&[os("run"), p.as_os_str(), os("--ground-truth"), gt.as_os_str()]);
    assert!(err.contains("gt.csv") && err.contains("header"), "{err}");
    std::fs::write(&gt, "query_index,reference_indices\n0,1;x\n").unwrap();
    let (_, err) = fails(&[os("run"), p.as_os_str(), os("--ground-truth"), gt.as_os_str()]);
    assert!(err.contains("gt.csv") && err.contains("line 2") && err.contains("\"x\""), "{err}");
    std::fs::write(&gt, "query_index,reference_indices\n0,99\n").unwrap();
    let (_, err) = fails(&[os("run"), p.as_os_str(), os("--ground-truth"), gt.as_os_str()]);
    assert!(err.contains("gt.csv") && err.contains("reference 99"), "{err}");
}

/// Issue 32, item 7: a row for an absurd query index panicked (an index out of bounds
/// after `q + 1` wrapped) or asked for terabytes (the rows were held densely up to the
/// largest index); a BOM broke the header; a header-only file was taken as "every query
/// off the map".
#[test]
fn ground_truth_rows_past_the_traverse_or_missing_are_reported_and_memory_follows_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.csv");
    let read = |text: &str| {
        std::fs::write(&gt, text).unwrap();
        camal::GroundTruth::from_csv(&gt)
    };
    // Held sparse: these read at once, in a few bytes each.
    for q in ["18446744073709551615", "1000000000000", "100000000"] {
        let truth = read(&format!("query_index,reference_indices\n0,0\n{q},1\n")).unwrap();
        assert!(truth.is_correct(0, 0) && !truth.is_correct(1, 1));
        let warnings = truth.check(Some(4), 4, &gt).unwrap();
        assert!(warnings.iter().any(|w| w.contains("gt.csv") && w.contains("line 3") && w.contains(q)), "{warnings:?}");
        assert!(warnings.iter().any(|w| w.contains("3 of the 4 queries have no row")), "{warnings:?}");
    }
    // A byte-order mark before the header (as spreadsheets save CSV).
    assert!(read("\u{feff}query_index,reference_indices\n0,0;1\n").unwrap().is_correct(0, 1));
    let e = read("query_index,reference_indices\n").unwrap_err().to_string();
    assert!(e.contains("gt.csv") && e.contains("no rows"), "{e}");
    let e = read("").unwrap_err().to_string();
    assert!(e.contains("gt.csv") && e.contains("empty"), "{e}");
    let e = read("query_index,reference_indices\n0,1\n0,2\n").unwrap_err().to_string();
    assert!(e.contains("line 3") && e.contains("listed twice") && e.contains("line 2"), "{e}");
    let e = read("query_index,reference_indices\n0,1\n1,7\n").unwrap().check(None, 4, &gt).unwrap_err().to_string();
    assert!(e.contains("gt.csv line 3") && e.contains("reference 7"), "{e}");

    // Through the CLI: the run ends with its results and says what it did not use.
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let gt = root.join("gt.csv");
    std::fs::write(&gt, "\u{feff}query_index,reference_indices\n0,0\n1,1\n18446744073709551615,1\n").unwrap();
    let out = camal()
        .args([os("run"), p.as_os_str(), os("--no-rerun"), os("--ground-truth"), gt.as_os_str()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && !err.contains("panicked"), "{err}");
    assert!(err.contains("warning") && err.contains("18446744073709551615") && err.contains("line 4"), "{err}");
    assert!(err.contains("2 of the 4 queries have no row"), "{err}");
}

/// Issue 32, item 12: a projection learned with another codebook was used silently
/// (R@1 0.97 -> 0.175 on the sample), and `dims = 1` with a 2-dimension projection file
/// built a 2-dimension database.
#[test]
fn a_projection_of_another_codebook_or_size_is_refused_with_the_reason() {
    let (_d, root) = workspace();
    // Two codebooks (different seeds) and a 2-dimension projection learned with each.
    for (seed, cb, pr) in [(1, "cb1.safetensors", "pr1.safetensors"), (2, "cb2.safetensors", "pr2.safetensors")] {
        let p = pipeline(&root, &format!("seed = {seed}\n[descriptor]\ndims = 2"));
        let out = camal()
            .args([os("vocab"), p.as_os_str(), os("--codebook"), os(cb), os("--projection"), os(pr)])
            .current_dir(&root)
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let run = |extra: &str| {
        let p = pipeline(&root, extra);
        fails(&[os("run"), p.as_os_str(), os("--no-rerun")])
    };
    let (code, err) = run("codebook = \"cb1.safetensors\"\n[descriptor]\ndims = 2\nprojection = \"pr2.safetensors\"");
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("pr2.safetensors") && err.contains("another codebook"), "{err}");
    let (code, err) = run("codebook = \"cb1.safetensors\"\n[descriptor]\ndims = 1\nprojection = \"pr1.safetensors\"");
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("pr1.safetensors") && err.contains("projects to 2 dimensions") && err.contains("dims is 1"),
        "{err}"
    );
    // The matching pair runs.
    let p = pipeline(&root, "codebook = \"cb1.safetensors\"\n[descriptor]\ndims = 2\nprojection = \"pr1.safetensors\"");
    let out = camal().args([os("run"), p.as_os_str(), os("--no-rerun")]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Issue 32, item 16 (part): messages that misled. `dims = -1` said "untagged enum
/// Dims"; `-o` naming a file said "File exists"; `info` on a renamed database said "not
/// a readable MCAP log"; databases were written mode 0600, every other output 0644.
#[test]
fn messages_say_what_is_wrong_and_databases_get_the_usual_mode() {
    let (_d, root) = workspace();
    for (dims, shown) in [("-1", "not -1"), ("1.5", "not 1.5"), ("\"all\"", "not \"all\"")] {
        let p = pipeline(&root, &format!("[descriptor]\ndims = {dims}"));
        let (code, err) = fails(&[os("run"), p.as_os_str()]);
        assert_eq!(code, 1, "{err}");
        assert!(err.contains("p.toml") && err.contains("dims must be a number") && err.contains(shown), "{err}");
        assert!(!err.contains("untagged"), "{err}");
    }
    let p = pipeline(&root, "");
    let file = root.join("not-a-dir");
    std::fs::write(&file, b"").unwrap();
    let (code, err) = fails(&[os("run"), p.as_os_str(), os("-o"), file.as_os_str()]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("not-a-dir") && err.contains("is a file, not a directory"), "{err}");
    let out = camal().args([os("index"), p.as_os_str()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let db = root.join("out/reference.camaldb");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&db), mode(&root.join("out/codebook.safetensors")), "the database's mode");
    }
    // A database of a newer format names both versions instead of asking for a rebuild.
    let newer = root.join("newer.camaldb");
    let mut bytes = std::fs::read(&db).unwrap();
    let at = bytes.windows(18).position(|w| w == b"\"camal.format\":\"3\"").expect("the format record");
    bytes[at + 16] = b'9';
    std::fs::write(&newer, bytes).unwrap();
    let (code, err) = fails(&[os("info"), newer.as_os_str()]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("newer.camaldb") && err.contains("format 9") && err.contains("newer than this camal"),
        "{err}"
    );
    assert!(err.contains(env!("CARGO_PKG_VERSION")) && err.contains("format 3"), "{err}");
    // A projection that cannot be learned says so, not "cannot train a codebook".
    let same = vec![half::f16::from_f32(0.5); 3 * 8];
    let e = camal::Projection::learn_with(&same, 8, 2, 0.5).err().unwrap().to_string();
    assert!(e.starts_with("cannot train a projection"), "{e}");
    let renamed = root.join("map.bin");
    std::fs::copy(&db, &renamed).unwrap();
    let out = camal().args([os("info"), renamed.as_os_str()]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains("4 references"), "{text}{}", String::from_utf8_lossy(&out.stderr));
}

/// Issue 32, item 16 (part): a FIFO named as the query said "does not exist"; `index`
/// on a truncated reference exited 3 saying results were kept, though nothing was written.
#[test]
fn a_fifo_traverse_and_a_damaged_reference_are_named_for_what_they_are() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    #[cfg(unix)]
    {
        let fifo = root.join("query.fifo");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        if made.is_ok_and(|s| s.success()) {
            let (code, err) = fails(&[os("run"), p.as_os_str(), os("--query"), fifo.as_os_str()]);
            assert_eq!(code, 1, "{err}");
            assert!(err.contains("query.fifo") && err.contains("FIFO") && !err.contains("does not exist"), "{err}");
        } else {
            eprintln!("skipped the FIFO case: mkfifo is not available");
        }
    }
    let log = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/reference.mcap");
    let bytes = std::fs::read(&log).unwrap();
    let cut = root.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let (code, err) = fails(&[os("index"), p.as_os_str(), os("--reference"), cut.as_os_str()]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("cut.mcap") && err.contains("nothing was written") && !err.contains("were kept"), "{err}");
    assert!(!root.join("out/reference.camaldb").exists(), "no database of part of a route");
}

/// Issue 32, item 13 (part): options that did nothing. `index` and `vocab` ignored
/// query-side options; `--lag` without `[sequence]` was ignored; `--shards 5` on 4
/// references wrote an empty shard; `camal run` reused a database grown by `--append`
/// as the cache of its first drive.
#[test]
fn options_that_would_do_nothing_are_refused_and_appended_maps_are_not_a_drive_cache() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let (code, err) = fails(&[os("run"), p.as_os_str(), os("--lag"), os("3")]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--lag") && err.contains("[sequence]"), "{err}");
    let rrd = root.join("x.rrd");
    let (code, err) =
        fails(&[os("index"), p.as_os_str(), os("--rerun-save"), rrd.as_os_str(), os("--query"), os("nowhere")]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("camal index") && err.contains("--rerun-save") && err.contains("--query"), "{err}");
    let (code, err) = fails(&[os("vocab"), p.as_os_str(), os("--codebook"), os("c.safetensors"), os("--copy-input")]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("camal vocab") && err.contains("--copy-input"), "{err}");
    assert!(!rrd.exists() && !root.join("c.safetensors").exists());

    let (code, err) = fails(&[os("index"), p.as_os_str(), os("--shards"), os("5")]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--shards 5") && err.contains("4 references"), "{err}");
    let run = |args: &[&std::ffi::OsStr]| {
        let out = camal().args(args).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    run(&[os("index"), p.as_os_str(), os("--shards"), os("3")]);
    for i in 0..3 {
        let shard = camal::Database::load(&root.join(format!("out/reference-{i:02}-of-03.camaldb"))).unwrap();
        assert!(!shard.is_empty(), "shard {i} is empty");
    }

    run(&[os("index"), p.as_os_str()]);
    let query = root.join("query");
    run(&[os("index"), p.as_os_str(), os("--append"), os("--reference"), query.as_os_str()]);
    assert_eq!(camal::Database::load(&root.join("out/reference.camaldb")).unwrap().len(), 8);
    // Neither taken as the first drive's database nor replaced by one.
    let (code, err) = fails(&[os("run"), p.as_os_str(), os("--no-rerun")]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("reference.camaldb") && err.contains("several drives") && err.contains("camal match"),
        "{err}"
    );
    assert_eq!(camal::Database::load(&root.join("out/reference.camaldb")).unwrap().len(), 8, "the map is intact");
    let out = root.join("elsewhere");
    let err = run(&[os("run"), p.as_os_str(), os("--no-rerun"), os("-o"), out.as_os_str()]);
    assert!(!err.contains("reusing"), "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["references"], 4, "{summary}");
}

/// Issue 32, item 9 (part): `camal bench --large-map` took an unprojected database as
/// `--map-from` and grew past 9 GB.
#[test]
fn the_large_map_bench_refuses_unprojected_seeds_before_reading_them() {
    let (_d, root) = workspace();
    let p = root.join("wide.toml");
    std::fs::write(
        &p,
        "[input]\nreference = \"ref\"\nquery = \"query\"\n[[layers]]\nname = \"b9.dw\"\nscale = 10.0\n[regions]\nn = 20\n\
         [vlad]\nwords = 16\niterations = 5\n[output]\ndir = \"out\"\n",
    )
    .unwrap();
    let out = camal().args([os("index"), p.as_os_str()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let db = root.join("out/reference.camaldb");
    let (code, err) = fails(&[os("bench"), os("--large-map"), os("--map-from"), db.as_os_str()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("reference.camaldb") && err.contains("unprojected 10752-dimensional"), "{err}");
}

/// Issue 32, item 10: a missing first or last shard, a single shard of several, and
/// shards of two different maps were all accepted and answered from.
#[test]
fn a_shard_set_is_one_whole_map_or_refused_naming_what_is_missing() {
    let (_d, root) = workspace();
    let run = |args: &[&std::ffi::OsStr]| {
        let out = camal().args(args).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    // One codebook for both maps, so that only the shard records tell them apart.
    let cb = root.join("cb.safetensors");
    run(&[os("vocab"), pipeline(&root, "").as_os_str(), os("--codebook"), cb.as_os_str()]);
    let p = pipeline(&root, "codebook = \"cb.safetensors\"");
    // Map A (the reference drive) and map B (the query drive as a map), 2 shards each.
    let (a, b) = (root.join("a.camaldb"), root.join("b.camaldb"));
    run(&[os("index"), p.as_os_str(), os("--database"), a.as_os_str(), os("--shards"), os("2")]);
    let query = root.join("query");
    let b_args = [os("index"), p.as_os_str(), os("--database"), b.as_os_str(), os("--shards"), os("2")];
    run(&[&b_args[..], &[os("--reference"), query.as_os_str()]].concat());
    let shard = |m: &str, i: usize| root.join(format!("{m}-{i:02}-of-02.camaldb"));
    let matching = |shards: &[PathBuf]| {
        let mut args = vec![os("match"), p.as_os_str(), os("--no-rerun")];
        for s in shards {
            args.extend([os("--database"), s.as_os_str()]);
        }
        let out = camal().args(&args).output().unwrap();
        (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (code, err) = matching(&[shard("a", 0), shard("a", 1)]);
    assert_eq!(code, 0, "the whole set: {err}");
    let (code, err) = matching(&[shard("a", 1)]);
    assert!(code == 1 && err.contains("a-01-of-02") && err.contains("first shard is missing"), "{err}");
    let (code, err) = matching(&[shard("a", 0)]);
    assert!(code == 1 && err.contains("a-00-of-02") && err.contains("hold 2 of the map's 4 rows"), "{err}");
    let (code, err) = matching(&[shard("a", 0), shard("b", 1)]);
    assert!(code == 1 && err.contains("b-01-of-02") && err.contains("another map"), "{err}");
}

#[test]
fn vocab_trains_a_codebook_that_a_pipeline_can_name() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let cb = root.join("words.safetensors");
    let out = camal().args([os("vocab"), p.as_os_str(), os("--codebook"), cb.as_os_str()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let book = camal::vlad::Codebook::load(&cb).unwrap();
    assert_eq!((book.words, book.dim), (4, 672));
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replace("iterations = 5", "iterations = 5\ncodebook = \"words.safetensors\"");
    std::fs::write(&p, text).unwrap();
    let out = camal().args([os("run"), p.as_os_str(), os("--no-rerun")]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // The run used the named codebook, not one trained and cached in the output folder.
    assert!(!root.join("out/codebook.safetensors").exists());
}

#[test]
fn eight_bit_storage_matches_as_half_precision() {
    // `[match] storage = "i8"` changes how the database is held while matching, not
    // what matches: the same references, scores within the quantisation error.
    let (_d, root) = workspace();
    let mut tops = Vec::new();
    for storage in ["f16", "i8"] {
        let p = pipeline(&root, &format!("[match]\nstorage = \"{storage}\"\n"));
        let out = root.join(format!("out-{storage}"));
        let run = camal()
            .args([os("run"), p.as_os_str(), os("--output"), out.as_os_str(), os("--no-mcap"), os("--no-rerun")])
            .output()
            .unwrap();
        assert!(run.status.success(), "{storage}: {}", String::from_utf8_lossy(&run.stderr));
        let csv = std::fs::read_to_string(out.join("matches.csv")).unwrap();
        let rows: Vec<(String, f32)> = csv
            .lines()
            .skip(1)
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                (f[2].to_string(), f[4].parse().unwrap())
            })
            .collect();
        tops.push(rows);
    }
    assert_eq!(tops[0].len(), 4);
    for ((r16, s16), (r8, s8)) in tops[0].iter().zip(&tops[1]) {
        assert_eq!(r16, r8);
        assert!((s16 - s8).abs() < 2e-3, "{s16} vs {s8}");
    }
}

#[test]
fn time_ranges_and_topics_are_refused_for_image_folders_and_every_applies() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    for extra in [["--start", "1"], ["--end", "2"], ["--topic", "/camera"]] {
        let (code, err) = fails(&[os("run"), p.as_os_str(), os(extra[0]), os(extra[1])]);
        assert_eq!(code, 2, "a usage error: {err}");
        assert!(err.contains("ref") && err.contains("folder"), "{err}");
    }
    let out =
        camal().arg("run").arg(&p).args(["--every", "2", "--tolerance", "1", "--json", "--no-mcap"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["queries"], 2, "every other one of 4 query images");
    assert_eq!(s["references"], 2);
}

/// Issue 16, defect 7: values past what the model and the machine allow are refused
/// before anything is allocated.
#[test]
fn values_past_what_the_model_and_machine_allow_are_refused_up_front() {
    let (_d, root) = workspace();
    let p = root.join("big.toml");
    for (body, needle) in [
        ("[regions]\nn = 100000000000\n", "[regions] n"),
        ("[model]\ninput_size = [64, 64]\n[regions]\nn = 99999\n", "can hold"),
        ("[vlad]\nwords = 1000000\n", "[vlad] words"),
        ("[runtime]\ncnn = 100000\n", "[runtime] cnn"),
        ("[runtime]\ncnn_mode = \"fast\"\n", "cnn_mode"),
    ] {
        let text = format!(
            "[input]\nreference = \"ref\"\nquery = \"query\"\n[[layers]]\nname = \"b9.dw\"\nscale = 10.0\n{body}[output]\ndir = \"out\"\n"
        );
        std::fs::write(&p, text).unwrap();
        let (code, err) = fails(&[os("run"), p.as_os_str()]);
        assert_eq!(code, 1, "{body}: {err}");
        assert!(err.contains(needle), "{body}: {err}");
    }
}

/// Issue 16, defect 9: times that are no times are refused at once, whichever way the
/// option is spelled; `info` on a folder says what it is.
#[test]
fn bad_times_and_non_logs_are_refused_at_once() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    for args in [vec!["--start=-5"], vec!["--start", "-5"], vec!["--end", "nan"], vec!["--start", "inf"]] {
        let mut all = vec![os("run"), p.as_os_str()];
        all.extend(args.iter().map(|a| os(a)));
        let (code, err) = fails(&all);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains("seconds"), "{args:?}: {err}");
    }
    let (code, err) = fails(&[os("info"), root.join("ref").as_os_str()]);
    assert_eq!(code, 1);
    assert!(err.contains("ref") && err.contains("folder"), "{err}");
}

/// An output directory that cannot be written is reported before the codebook is
/// trained, not after.
#[test]
fn an_unwritable_output_is_reported_before_the_long_work() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let blocker = root.join("a-file");
    std::fs::write(&blocker, b"x").unwrap();
    let (_, err) = fails(&[os("run"), p.as_os_str(), os("--output"), blocker.join("out").as_os_str()]);
    assert!(err.contains("a-file"), "{err}");
    assert!(!root.join("out/codebook.safetensors").exists());
    assert!(!err.contains("codebook:"), "failed before training: {err}");
}

/// Issue 16, defect 5: skipping bad reference frames must not renumber the others, or
/// a ground truth by position scores right matches as wrong.
#[test]
fn skipped_reference_frames_keep_every_other_frame_its_index() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs");
    for (sub, from) in [("ref", "reference"), ("query", "query")] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
        for e in std::fs::read_dir(samples.join(from)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), root.join(sub).join(e.file_name())).unwrap();
        }
    }
    for i in 20..28 {
        std::fs::write(root.join(format!("ref/frame-{i:05}.jpg")), b"not a jpeg").unwrap();
    }
    let p = root.join("p.toml");
    std::fs::write(
        &p,
        format!(
            "[input]\nreference = \"ref\"\nquery = \"query\"\n[[layers]]\nname = \"b9.dw\"\nscale = 30.0\n[[layers]]\nname = \"b10.dw\"\nscale = 30.0\n[ground_truth]\nfile = \"{}\"\n[output]\ndir = \"out\"\nmcap = false\n",
            samples.join("ground_truth.csv").display()
        ),
    )
    .unwrap();
    let out = camal().arg("run").arg(&p).args(["--bad-frames", "skip", "--json"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    // Once while training the codebook, once while encoding the database.
    assert_eq!(err.matches("skipped frame").count(), 16, "{err}");
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["references"], 192);
    let r1 = s["recall_at"]["1"].as_f64().unwrap();
    // Only the queries of the eight missing places (about ten) can be wrong.
    assert!(r1 >= 0.9, "R@1 {r1} with eight reference frames skipped");
    let csv = std::fs::read_to_string(root.join("out/matches.csv")).unwrap();
    let refs: Vec<usize> = csv.lines().skip(1).map(|l| l.split(',').nth(2).unwrap().parse().unwrap()).collect();
    assert!(refs.iter().all(|r| !(20..28).contains(r)), "a skipped frame is never an answer");
    assert!(refs.iter().any(|&r| r >= 28), "references after the gap keep their indices");
}

/// Issue 16, defect 8: a JPEG cut short is reported, not silently decoded into another
/// image; unreadable symlinks in a folder are bad frames, not silently dropped.
#[test]
fn cut_jpegs_warn_and_dangling_symlinks_are_bad_frames() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let q = root.join("query/frame-00002.jpg");
    let bytes = std::fs::read(&q).unwrap();
    std::fs::write(&q, &bytes[..bytes.len() / 2]).unwrap();
    let out = camal().arg("run").arg(&p).args(["--tolerance", "1", "--no-mcap"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("frame-00002.jpg") && err.contains("cut short"), "{err}");

    std::os::unix::fs::symlink(root.join("nowhere.jpg"), root.join("query/frame-00009.jpg")).unwrap();
    let (code, err) = fails(&[os("run"), p.as_os_str()]);
    assert_eq!(code, 1);
    assert!(err.contains("frame-00009.jpg") && err.contains("cannot read"), "{err}");
    let out = camal().arg("run").arg(&p).args(["--bad-frames", "skip", "--tolerance", "1", "--json"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("skipped frame") && err.contains("frame-00009.jpg"), "{err}");
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["skipped_frames"], 1);
}

/// A JPEG whose EXIF orientation says "rotate 90" is decoded upright, as viewers show it.
#[test]
fn exif_orientation_is_applied() {
    let img = image::RgbImage::from_fn(40, 20, |x, _| image::Rgb([(x * 6) as u8, 0, 0]));
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95).encode_image(&img).unwrap();
    // APP1 Exif: little-endian TIFF, one IFD entry: Orientation (0x0112) = 6.
    let mut exif = b"Exif\0\0II*\0\x08\0\0\0\x01\0\x12\x01\x03\0\x01\0\0\0\x06\0\0\0\0\0\0\0".to_vec();
    let len = (exif.len() + 2) as u16;
    let mut app1 = vec![0xFF, 0xE1];
    app1.extend_from_slice(&len.to_be_bytes());
    app1.append(&mut exif);
    let mut rotated = jpeg[..2].to_vec();
    rotated.extend_from_slice(&app1);
    rotated.extend_from_slice(&jpeg[2..]);
    let mut frame = camal::source::Frame::default();
    camal::source::images::decode_into(&rotated, Path::new("r.jpg"), &mut frame).unwrap();
    assert_eq!((frame.width, frame.height), (20, 40), "rotated upright");
    camal::source::images::decode_into(&jpeg, Path::new("p.jpg"), &mut frame).unwrap();
    assert_eq!((frame.width, frame.height), (40, 20));
}

fn succeeds(args: &[&std::ffi::OsStr]) -> String {
    let out = camal().args(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{args:?}: {err}");
    err
}

/// Issue 32, items 13, 15 and 16 (the map's part): an append onto one shard made it
/// overlap the next; an append with `storage = "i8"` converted the old rows; a missing
/// database or one of another pipeline was refused only after the encoding; `pq_bytes`
/// not dividing the dimensions only after the training; an empty shard's error named
/// no file; `camal.first_row` could be edited without the checksum noticing.
#[test]
fn appends_and_shards_are_refused_before_the_work_when_they_cannot_do_what_they_say() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    let query = root.join("query");
    let append = |db: &Path, pipeline: &Path| {
        fails(&[
            os("index"),
            pipeline.as_os_str(),
            os("--database"),
            db.as_os_str(),
            os("--append"),
            os("--reference"),
            query.as_os_str(),
        ])
    };
    // No map yet: refused before a codebook is trained or a frame encoded.
    let (code, err) = append(&root.join("out/none.camaldb"), &p);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("none.camaldb") && err.contains("no map to append to"), "{err}");
    assert!(!err.contains("codebook:") && !root.join("out/codebook.safetensors").exists(), "{err}");

    succeeds(&[os("index"), p.as_os_str(), os("--shards"), os("2")]);
    let shard = root.join("out/reference-01-of-02.camaldb");
    let before = std::fs::read(&shard).unwrap();
    let (code, err) = append(&shard, &p);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("reference-01-of-02") && err.contains("one shard") && err.contains("overlap"), "{err}");
    assert_eq!(std::fs::read(&shard).unwrap(), before, "the shard is untouched");

    // The placement of a shard is inside its checksum.
    let mut bytes = before.clone();
    let at = bytes.windows(19).position(|w| w == b"\"camal.first_row\":\"").expect("the first_row record");
    bytes[at + 19] = if bytes[at + 19] == b'2' { b'3' } else { b'2' };
    let moved = root.join("moved.camaldb");
    std::fs::write(&moved, bytes).unwrap();
    let (_, err) = fails(&[os("info"), moved.as_os_str()]);
    assert!(err.contains("moved.camaldb") && err.contains("checksum"), "{err}");

    succeeds(&[os("index"), p.as_os_str()]);
    let map = root.join("out/reference.camaldb");
    let before = std::fs::read(&map).unwrap();
    let i8 = pipeline(&root, "[match]\nstorage = \"i8\"");
    let (code, err) = append(&map, &i8);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("reference.camaldb") && err.contains("F16") && err.contains("convert"), "{err}");
    let other = pipeline(&root, "").with_file_name("other.toml");
    std::fs::write(&other, std::fs::read_to_string(&p).unwrap().replace("n = 20", "n = 10")).unwrap();
    let (code, err) = append(&map, &other);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("different pipeline"), "{err}");
    assert!(!err.contains("reference ["), "refused before encoding: {err}");
    assert_eq!(std::fs::read(&map).unwrap(), before, "the map is untouched");

    // `pq_bytes` that does not divide the descriptor, before anything is trained.
    std::fs::remove_dir_all(root.join("out")).unwrap();
    let (code, err) = fails(&[os("index"), pipeline(&root, "[index]\npq_bytes = 5").as_os_str()]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("pq_bytes = 5") && err.contains("does not divide"), "{err}");
    assert!(!root.join("out/codebook.safetensors").exists(), "refused before training: {err}");

    // An empty shard (written by another tool) is named.
    let p = pipeline(&root, "");
    succeeds(&[os("index"), p.as_os_str()]);
    let full = camal::Database::load(&root.join("out/reference.camaldb")).unwrap();
    let empty = root.join("empty.camaldb");
    full.slice(0..0).save(&empty).unwrap();
    let (code, err) = fails(&[os("match"), p.as_os_str(), os("--no-rerun"), os("--database"), empty.as_os_str()]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("empty.camaldb") && err.contains("no references"), "{err}");
}

/// Issue 32, item 14b: a match against a map built from other drives than the
/// pipeline's `[input] reference` trained a new codebook (and projection) on that
/// reference, then refused the map as "built by a different pipeline".
#[test]
fn a_match_uses_the_codebook_and_projection_its_map_was_built_with() {
    let (_d, root) = workspace();
    let other = root.join("other");
    std::fs::create_dir_all(&other).unwrap();
    for i in 0..4 {
        let name = format!("frame-{i:05}.jpg");
        std::fs::copy(root.join("query").join(&name), other.join(format!("o-{name}"))).unwrap();
    }
    let p = pipeline(&root, "[descriptor]\ndims = 2").to_path_buf();
    let text = std::fs::read_to_string(&p).unwrap().replace("reference = \"ref\"", "reference = \"other\"");
    std::fs::write(&p, text).unwrap();
    let (r, q) = (root.join("ref"), root.join("query"));
    succeeds(&[os("index"), p.as_os_str(), os("--reference"), r.as_os_str()]);
    let err = succeeds(&[os("index"), p.as_os_str(), os("--reference"), q.as_os_str(), os("--append")]);
    assert!(!err.contains("codebook:") && !err.contains("projection:"), "the append trains nothing: {err}");
    let out = camal().args([os("match"), p.as_os_str(), os("--no-rerun"), os("--json")]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(!err.contains("codebook:") && !err.contains("projection:"), "the match trains nothing: {err}");
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["references"], 8, "{summary}");
}

/// Issue 32, item 13 (the inputs' part): a FIFO named `.jpg` in a folder was dropped
/// and the frames after it renumbered; `-o` as a symlink to an input folder wrote the
/// outputs into it; `--start` past the end of a log exited 0 with no queries.
#[test]
fn inputs_that_would_be_misread_or_written_into_are_refused() {
    let (_d, root) = workspace();
    let p = pipeline(&root, "");
    #[cfg(unix)]
    {
        let fifo = root.join("query/frame-00002b.jpg");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status().is_ok_and(|s| s.success());
        if made {
            let (code, err) = fails(&[os("run"), p.as_os_str(), os("--no-rerun")]);
            assert_eq!(code, 1, "{err}");
            assert!(err.contains("frame-00002b.jpg") && err.contains("FIFO"), "{err}");
            std::fs::remove_file(&fifo).unwrap();
        }
        let link = root.join("into-ref");
        std::os::unix::fs::symlink(root.join("ref"), &link).unwrap();
        let (code, err) = fails(&[os("run"), p.as_os_str(), os("--no-rerun"), os("-o"), link.as_os_str()]);
        assert_eq!(code, 1, "{err}");
        assert!(err.contains("into-ref") && err.contains("input folder"), "{err}");
        let names: Vec<_> = std::fs::read_dir(root.join("ref")).unwrap().flatten().map(|e| e.file_name()).collect();
        assert!(names.iter().all(|n| n.to_string_lossy().ends_with(".jpg")), "nothing written into ref/: {names:?}");
    }
    let logs = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs");
    let (r, q) = (logs.join("reference.mcap"), logs.join("query.mcap"));
    let args = [os("run"), p.as_os_str(), os("--no-rerun"), os("--reference"), r.as_os_str(), os("--query")];
    let (code, err) = fails(&[&args[..], &[q.as_os_str(), os("--start"), os("500")]].concat());
    assert_eq!(code, 1, "{err}");
    assert!(err.contains(".mcap") && err.contains("--start 500") && err.contains("past the end"), "{err}");
}
