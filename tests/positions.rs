//! Positions from the logs' own GNSS and poses: ground truth by distance on the sample
//! drive against its index ground truth, the positions of every answer against an
//! independent implementation (pyproj and numpy, on logs the official writers make),
//! the answers as positions in results.mcap, and each bad position input.

mod common;

use std::path::{Path, PathBuf};

use common::{camal, json};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn run(args: &[&str], cwd: &Path) -> (bool, String, String) {
    let out = camal().args(args).current_dir(cwd).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn the_sample_drive_evaluated_from_positions_agrees_with_its_index_ground_truth() {
    let out = tempfile::tempdir().unwrap();
    let (pos, idx) = (out.path().join("positions"), out.path().join("index"));
    let (ok, stdout, err) = run(&["run", "pipelines/sample.toml", "--no-rerun", "-o", s(&pos)], repo());
    assert!(ok, "{err}");
    assert!(stdout.contains("error median") && stdout.contains("R@1 within"), "{stdout}");
    let args = ["run", "pipelines/sample.toml", "--no-rerun", "--no-mcap", "--ground-truth"];
    let (ok, _, err) = run(&[&args[..], &["sample_logs/ground_truth.csv", "-o", s(&idx)]].concat(), repo());
    assert!(ok, "{err}");
    let (a, b) = (json(&pos.join("summary.json")), json(&idx.join("summary.json")));
    for k in ["1", "5", "10"] {
        let (x, y) = (a["recall_at"][k].as_f64().unwrap(), b["recall_at"][k].as_f64().unwrap());
        assert!((x - y).abs() <= 0.02, "sequence R@{k}: {x} from positions, {y} from the index ground truth");
        let (x, y) =
            (a["single_image"]["recall_at"][k].as_f64().unwrap(), b["single_image"]["recall_at"][k].as_f64().unwrap());
        assert!((x - y).abs() <= 0.03, "single-image R@{k}: {x} from positions, {y} from the index");
    }
    let (x, y) = (a["auc_pr"].as_f64().unwrap(), b["auc_pr"].as_f64().unwrap());
    assert!((x - y).abs() <= 0.02, "AUC-PR {x} against {y}");
    let p = &a["positions"];
    assert_eq!(p["query"]["with_position"], 200, "{p}");
    assert_eq!(p["reference"]["with_position"], 200, "{p}");
    assert_eq!(p["frame"], "geodetic");
    assert_eq!(p["radius_m"], 5.8);
    let e = &a["error_m"];
    assert!(e["median"].as_f64().unwrap() < 3.0 && e["answers"] == 200, "{e}");
    assert!(e["p90"].as_f64().unwrap() <= e["p99"].as_f64().unwrap());
    for k in ["2", "5", "10", "25", "5.8"] {
        assert!(a["recall_at_m"][k].is_number(), "recall_at_m lacks {k}: {}", a["recall_at_m"]);
    }
    assert!(a["single_image"]["error_m"]["median"].is_number());
    // The index run still has positions: errors in metres beside the index metrics.
    assert!(b["error_m"]["median"].is_number() && b["positions"]["radius_m"].is_null());
    let csv = std::fs::read_to_string(pos.join("matches.csv")).unwrap();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let err: f64 = f[9].parse().unwrap();
        let (qx, qy, rx, ry): (f64, f64, f64, f64) =
            (f[10].parse().unwrap(), f[11].parse().unwrap(), f[12].parse().unwrap(), f[13].parse().unwrap());
        assert!((err - (qx - rx).hypot(qy - ry)).abs() < 2e-3, "{line}");
    }
    common::check_results_mcap(&pos.join("results.mcap"), 200);
}

#[test]
fn image_folders_take_their_positions_from_csvs() {
    let out = tempfile::tempdir().unwrap();
    let p = out.path().join("folders.toml");
    let text = std::fs::read_to_string(repo().join("pipelines/sample.toml")).unwrap();
    let text = text
        .replace("../sample_logs/reference.mcap", &format!("{}/sample_logs/reference", s(repo())))
        .replace("../sample_logs/query.mcap", &format!("{}/sample_logs/query", s(repo())))
        .replace(
            "topic = \"/gnss\"",
            &format!(
                "reference_file = \"{0}/sample_logs/reference_positions.csv\"\nquery_file = \"{0}/sample_logs/query_positions.csv\"",
                s(repo())
            ),
        )
        .replace("[rerun]", "[unused]")
        .replace("save = \"../camal-out/sample/sample.rrd\"", "");
    std::fs::write(&p, text.replace("[unused]\n", "")).unwrap();
    let o = out.path().join("o");
    let (ok, _, err) = run(&["run", s(&p), "--no-mcap", "-o", s(&o)], out.path());
    assert!(ok, "{err}");
    let sm = json(&o.join("summary.json"));
    assert_eq!(sm["positions"]["query"]["with_position"], 200);
    assert!(sm["recall_at"]["1"].as_f64().unwrap() >= 0.9, "{}", sm["recall_at"]);
}

/// Logs with positions from the official writers (tests/python/make_position_logs.py),
/// or None when CAMAL_PYTHON is not set.
fn position_logs(dir: &Path) -> Option<PathBuf> {
    let Ok(py) = std::env::var("CAMAL_PYTHON") else {
        eprintln!("skipped: CAMAL_PYTHON is not set (.ci/run sets it to a venv with mcap-ros2-support, foxglove-sdk and pyproj)");
        return None;
    };
    let script = repo().join("tests/python/make_position_logs.py");
    let made = std::process::Command::new(py).arg(script).arg(dir).output().unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    Some(dir.to_path_buf())
}

fn pipeline_at(dir: &Path, poses: &str) -> PathBuf {
    let p = dir.join("p.toml");
    let text = std::fs::read_to_string(repo().join("pipelines/sample.toml")).unwrap();
    let start = text.find("[poses]").unwrap();
    let end = text.find("[ground_truth]").unwrap();
    let text = format!("{}[poses]\n{poses}\n\n{}", &text[..start], &text[end..]);
    let text = text.replace("../sample_logs/", &format!("{}/sample_logs/", s(repo())));
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn positions_from_the_official_writers_match_an_independent_implementation() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(logs) = position_logs(tmp.path()) else { return };
    let truth = logs.join("truth.json");
    let go = |poses: &str, reference: &str, query: &str, out: &str| {
        let p = pipeline_at(&logs, poses);
        let args = ["run", s(&p), "--no-rerun", "--no-sequence", "--reference", reference, "--query", query, "-o", out];
        let (ok, _, err) = run(&args, &logs);
        assert!(ok, "{err}");
        logs.join(out)
    };
    let t = truth.as_os_str();
    // NavSatFix (CDR) on both logs.
    let out = go("topic = \"/gnss\"", "ref_gnss.mcap", "qry_gnss.mcap", "gnss");
    common::python_check("check_positions.py", &[out.as_os_str(), t, "ref_gnss".as_ref(), "qry_gnss".as_ref()]);
    // The query's fixes as foxglove.LocationFix (protobuf), the reference's as NavSatFix.
    let poses = "reference_topic = \"/gnss\"\nquery_topic = \"/fix\"";
    let out = go(poses, "ref_gnss.mcap", "qry_locationfix.mcap", "locationfix");
    common::python_check("check_positions.py", &[out.as_os_str(), t, "ref_gnss".as_ref(), "qry_gnss".as_ref()]);
    // Local poses: PoseStamped against Odometry, both in "map": /camal/pose.
    let out = go("topic = \"/pose\"", "ref_pose.mcap", "qry_odom.mcap", "local");
    let sm = json(&out.join("summary.json"));
    assert_eq!(sm["positions"]["frame"], "map");
    // The query drives 1.1 m ahead of the reference's frames: no answer is nearer.
    assert!(sm["error_m"]["median"].as_f64().unwrap() >= 1.0, "{}", sm["error_m"]);
    let log = std::fs::read(out.join("results.mcap")).unwrap();
    let summary = mcap::Summary::read(&log).unwrap().unwrap();
    let topics: Vec<&str> = summary.channels.values().map(|c| c.topic.as_str()).collect();
    assert!(topics.contains(&"/camal/pose") && !topics.contains(&"/camal/location"), "{topics:?}");
}

#[test]
fn bad_positions_are_refused_or_counted_naming_the_file_and_topic() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(logs) = position_logs(tmp.path()) else { return };
    let p = pipeline_at(&logs, "topic = \"/gnss\"");
    let go = |query: &str, extra: &[&str]| {
        let out = logs.join(format!("out-{query}"));
        let args = ["run", s(&p), "--no-rerun", "--no-sequence", "--reference", "ref_gnss.mcap", "--query", query];
        run(&[&args[..], extra, &["-o", s(&out)]].concat(), &logs)
    };
    // Refused before any work, naming the log and topic.
    let (ok, _, err) = go("qry_gnss.mcap", &["--poses", "/nope"]);
    assert!(!ok && err.contains("ref_gnss.mcap") && err.contains("\"/nope\"") && err.contains("/gnss"), "{err}");
    let (ok, _, err) = go("qry_gnss.mcap", &["--poses", "/camera"]);
    assert!(!ok && err.contains("\"/camera\"") && err.contains("sensor_msgs/msg/NavSatFix"), "{err}");
    let (ok, _, err) = go("qry_nofix.mcap", &[]);
    assert!(!ok && err.contains("qry_nofix.mcap") && err.contains("NO_FIX"), "{err}");
    // Counted and reported, the run goes on.
    let (ok, _, err) = go("qry_nan.mcap", &[]);
    assert!(
        ok && err.contains("NaN") && err.contains("out of range") && err.contains("qry_nan.mcap topic /gnss"),
        "{err}"
    );
    let (ok, _, err) = go("qry_backwards.mcap", &[]);
    assert!(ok && err.contains("backwards in time"), "{err}");
    let (ok, _, err) = go("qry_partial.mcap", &[]);
    assert!(ok && err.contains("have no position") && err.contains("left out of the metrics"), "{err}");
    let sm = json(&logs.join("out-qry_partial.mcap/summary.json"));
    let located = sm["positions"]["query"]["with_position"].as_u64().unwrap();
    assert!((10..24).contains(&located), "{}", sm["positions"]);
    let csv = std::fs::read_to_string(logs.join("out-qry_partial.mcap/matches.csv")).unwrap();
    let unknown = csv.lines().skip(1).filter(|l| l.split(',').nth(9) == Some("")).count();
    assert_eq!(unknown as u64, 24 - located, "frames without a position have no error");
    // Local poses in two frames.
    let p2 = pipeline_at(&logs, "topic = \"/pose\"");
    let args = ["run", s(&p2), "--no-rerun", "--reference", "ref_pose.mcap", "--query", "qry_odom_other_frame.mcap"];
    let (ok, _, err) = run(&[&args[..], &["-o", "o2"]].concat(), &logs);
    assert!(!ok && err.contains("\"odom\"") && err.contains("\"map\"") && err.contains("frame = \"any\""), "{err}");
    assert!(!err.contains("codebook:"), "refused before the work: {err}");
    let any = pipeline_at(&logs, "topic = \"/pose\"\nframe = \"any\"");
    let args = ["run", s(&any), "--no-rerun", "--no-mcap", "--reference", "ref_pose.mcap"];
    let (ok, _, err) = run(&[&args[..], &["--query", "qry_odom_other_frame.mcap", "-o", "o3"]].concat(), &logs);
    assert!(ok, "{err}");
    // A CSV lacking a column; a topic for an image folder.
    let folders = ["--reference", &format!("{}/sample_logs/reference", s(repo()))];
    let (ok, _, err) = run(
        &[&["run", s(&p), "--no-rerun", "--poses", "missing_column.csv"][..], &folders[..], &["-o", "o4"]].concat(),
        &logs,
    );
    assert!(!ok && err.contains("missing_column.csv") && err.contains("longitude"), "{err}");
    let (ok, _, err) = run(&[&["run", s(&p), "--no-rerun"][..], &folders[..], &["-o", "o5"]].concat(), &logs);
    assert!(!ok && err.contains("image folder") && err.contains("CSV"), "{err}");
}

#[test]
fn the_sample_drive_follows_its_odometry_and_gnss_is_not_odometry() {
    let out = tempfile::tempdir().unwrap();
    let o = out.path().join("odo");
    let (ok, _, err) =
        run(&["run", "pipelines/sample.toml", "--no-rerun", "--no-mcap", "--odometry", "/odom", "-o", s(&o)], repo());
    assert!(ok, "{err}");
    let sm = json(&o.join("summary.json"));
    let used = &sm["sequence"]["odometry_frames"];
    // The first frame has no increment; every other one is covered by the 20 Hz topic.
    assert_eq!(used["of"], 200, "{used}");
    assert!(used["used"].as_u64().unwrap() >= 198, "{used}");
    assert!(sm["recall_at"]["1"].as_f64().unwrap() >= 0.99, "{}", sm["recall_at"]);
    // GNSS increments would carry the positions the ground truth is made of.
    let (ok, _, err) = run(&["run", "pipelines/sample.toml", "--no-rerun", "--odometry", "/gnss", "-o", s(&o)], repo());
    assert!(!ok && err.contains("geodetic") && err.contains("/gnss") && !err.contains("codebook:"), "{err}");
    // Odometry needs the reference's spacing, from its positions.
    let (ok, _, err) = run(
        &[
            "run",
            "pipelines/sample.toml",
            "--no-rerun",
            "--no-poses",
            "--tolerance",
            "1",
            "--odometry",
            "/odom",
            "-o",
            s(&o),
        ],
        repo(),
    );
    assert!(!ok && err.contains("[poses]"), "{err}");
}

/// A drive variant of nordland-dev (varying speed with stops) written as a pair of MCAP
/// logs by `tools/variant_logs.py` (the official ROS 2 writer: images, 5 Hz GNSS, 20 Hz
/// odometry): camal evaluates it from the logs' own GNSS, and its odometry moves the
/// sequence stage, which follows the drive better with it than without.
#[test]
fn a_drive_variant_as_mcap_logs_is_evaluated_from_its_gnss_and_followed_with_its_odometry() {
    let Some(shared) = common::shared() else { return };
    let Ok(py) = std::env::var("CAMAL_PYTHON") else {
        eprintln!("skipped: CAMAL_PYTHON is not set (.ci/run sets it to a venv with mcap-ros2-support and pyproj)");
        return;
    };
    let (summer, winter) = (shared.join("data/nordland-dev/summer"), shared.join("data/nordland-dev/winter"));
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("variants/speed");
    let v = camal::variants::Variant::make(camal::variants::Kind::Speed, 400, 2, 3);
    v.write(&summer, &winter, &dir).unwrap();
    let status = std::process::Command::new(py)
        .arg(repo().join("tools/variant_logs.py"))
        .args([s(&out.path().join("variants")), "--reference", s(&summer)])
        .status()
        .unwrap();
    assert!(status.success(), "tools/variant_logs.py failed");
    let (reference, query) = (dir.join("reference.mcap"), dir.join("query.mcap"));
    let (ok, info, err) = run(&["info", s(&query)], repo());
    assert!(ok && info.contains("/gnss") && info.contains("/odom"), "{info}{err}");
    let mut r1 = Vec::new();
    for odometry in [false, true] {
        let o = out.path().join(format!("o{odometry}"));
        let mut args = vec!["run", "pipelines/camal.toml", "--reference", s(&reference), "--query", s(&query)];
        args.extend(["--poses", "/gnss", "--radius", "25", "--no-rerun", "--no-mcap", "-o", s(&o)]);
        if odometry {
            args.extend(["--odometry", "/odom"]);
        }
        let (ok, _, err) = run(&args, repo());
        assert!(ok, "{err}");
        let sm = json(&o.join("summary.json"));
        assert_eq!(sm["positions"]["query"]["with_position"], v.query.len(), "{}", sm["positions"]);
        assert_eq!(sm["positions"]["reference"]["with_position"], 400, "{}", sm["positions"]);
        if odometry {
            let used = &sm["sequence"]["odometry_frames"];
            assert!(used["used"].as_u64().unwrap() + 1 >= v.query.len() as u64, "{used}");
        }
        r1.push(sm["recall_at"]["1"].as_f64().unwrap());
    }
    eprintln!("sequence R@1 without / with odometry: {r1:?}");
    assert!(r1[0] >= 0.8 && r1[1] >= r1[0], "sequence R@1 without / with odometry: {r1:?}");
}
