//! MCAP input: the MCAP project's conformance suite, rosbag2 bags, ROS 2 images, and
//! damaged or unreadable logs. MCAP output: valid, finalised even after errors.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use camal::source::{decode, FrameSource, McapLog, Selection};
use common::{camal, json, shared};

fn files(dir: &Path, ext: &str, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files(&p, ext, out);
        } else if p.extension().is_some_and(|x| x == ext) {
            out.push(p);
        }
    }
}

#[test]
fn reads_every_conformance_file() {
    let Some(shared) = shared() else { return };
    let mut all = Vec::new();
    files(&shared.join("data/mcap/conformance"), "mcap", &mut all);
    assert!(all.len() > 100, "conformance suite not found");
    for p in &all {
        let expect = json(&p.with_extension("json"));
        let msgs: Vec<&serde_json::Value> =
            expect["records"].as_array().unwrap().iter().filter(|r| r["type"] == "Message").collect();
        let log = McapLog::open_all(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert_eq!(log.messages as usize, msgs.len(), "{}: message count", p.display());
        let mut seen = Vec::new();
        log.for_each_message(None, &mut |m| {
            seen.push((m.log_time, m.data.to_vec()));
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert_eq!(seen.len(), msgs.len(), "{}: streamed messages", p.display());
        for (m, (t, data)) in msgs.iter().zip(&seen) {
            let f: BTreeMap<String, serde_json::Value> = m["fields"]
                .as_array()
                .unwrap()
                .iter()
                .map(|kv| (kv[0].as_str().unwrap().to_string(), kv[1].clone()))
                .collect();
            assert_eq!(f["log_time"].as_str().unwrap().parse::<u64>().unwrap(), *t, "{}", p.display());
            let d: Vec<u8> =
                f["data"].as_array().unwrap().iter().map(|b| b.as_str().unwrap().parse().unwrap()).collect();
            assert_eq!(&d, data, "{}", p.display());
        }
    }
}

#[test]
fn reads_rosbag2_bags() {
    let Some(shared) = shared() else { return };
    let mut all = Vec::new();
    files(&shared.join("data/mcap/rosbag2"), "mcap", &mut all);
    assert!(!all.is_empty());
    for p in &all {
        let log = McapLog::open_all(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let mut n = 0u64;
        log.for_each_message(None, &mut |_| {
            n += 1;
            Ok(())
        })
        .unwrap();
        assert_eq!(n, log.messages, "{}", p.display());
        let per_channel: u64 = log.channels.iter().map(|c| c.messages).sum();
        assert_eq!(per_channel, n, "{}", p.display());
        assert!(log.channels.iter().all(|c| c.schema_encoding == "ros2msg" || c.schema.is_empty()), "{}", p.display());
    }
}

fn decode_all(log: &McapLog) -> Vec<camal::source::Frame> {
    let mut frames = Vec::new();
    log.stream(&|_| true, &mut |raw| {
        let mut f = camal::source::Frame::default();
        decode(&raw, &mut f).unwrap();
        frames.push(f);
        true
    })
    .unwrap();
    frames
}

#[test]
fn decodes_ros2_image_and_compressed_image() {
    let Some(shared) = shared() else { return };
    let p = shared.join("data/mcap/ros2-images/sensors_ros2.mcap");
    // Two image topics: naming none is an error that lists them.
    let e = McapLog::open(&p, &Selection::default()).err().unwrap().to_string();
    assert!(e.contains("/image") && e.contains("/compressed_image") && e.contains("--topic"), "{e}");
    for topic in ["/image", "/compressed_image"] {
        let sel = Selection { topics: vec![topic.into()], every: 1, ..Default::default() };
        let log = McapLog::open(&p, &sel).unwrap();
        let frames = decode_all(&log);
        assert_eq!(frames.len(), 1, "{topic}");
        assert_eq!((frames[0].width, frames[0].height), (640, 480), "{topic}");
        assert_eq!(frames[0].rgb.len(), 640 * 480 * 3);
        assert_eq!(&*frames[0].name, topic);
    }
    // A topic that is not an image is refused by name.
    let sel = Selection { topics: vec!["/imu".into()], every: 1, ..Default::default() };
    let e = McapLog::open(&p, &sel).err().unwrap().to_string();
    assert!(e.contains("/imu") && e.contains("sensor_msgs/msg/Imu"), "{e}");
}

#[test]
fn selection_by_time_and_stride() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query.mcap");
    let all = McapLog::open(&p, &Selection { every: 1, ..Default::default() }).unwrap();
    assert_eq!(decode_all(&all).len(), 200);
    // 10 Hz: seconds 5..10 from the log's first message (a GNSS fix, 163 ms before the
    // first frame) hold frames 49..98; every 5th of those.
    let sel = Selection { start_s: Some(5.0), end_s: Some(10.0), every: 5, ..Default::default() };
    let log = McapLog::open(&p, &sel).unwrap();
    let frames = decode_all(&log);
    assert_eq!(frames.len(), 10);
    let t0 = all.start_time as i64;
    let first = decode_all(&all).into_iter().find(|f| f.stamp_ns >= t0 + 5_000_000_000).unwrap();
    assert_eq!(frames[0].stamp_ns, first.stamp_ns);
    assert_eq!(frames[1].stamp_ns - frames[0].stamp_ns, 500_000_000);
    assert_eq!(frames.iter().map(|f| f.index).collect::<Vec<_>>(), (0..10).collect::<Vec<_>>());
}

#[test]
fn logs_without_images_are_explained() {
    let Some(shared) = shared() else { return };
    let p = shared.join("data/mcap/foxglove-protobuf/simple-protobuf.mcap");
    let e = McapLog::open(&p, &Selection::default()).err().unwrap().to_string();
    assert!(e.contains("simple-protobuf.mcap") && e.contains("no image topic"), "{e}");
    let out = camal().args(["info", "--json"]).arg(&p).output().unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let chans = v["channels"].as_array().unwrap();
    assert!(!chans.is_empty());
    let total: u64 = chans.iter().map(|c| c["messages"].as_u64().unwrap()).sum();
    assert_eq!(v["messages"].as_u64().unwrap(), total);
    for c in chans {
        for k in ["topic", "schema", "schema_encoding", "message_encoding"] {
            assert!(c[k].is_string(), "{k}");
        }
    }
}

#[test]
fn info_reports_image_sizes() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/reference.mcap");
    let out = camal().args(["info", "--json"]).arg(&p).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let channels = v["channels"].as_array().unwrap();
    let topic = |t: &str| channels.iter().find(|c| c["topic"] == t).unwrap();
    let c = topic("/camera/image/compressed");
    assert_eq!(c["messages"], 200);
    assert_eq!(c["schema"], "sensor_msgs/msg/CompressedImage");
    assert_eq!(c["image"], true);
    assert_eq!((c["width"].as_u64(), c["height"].as_u64()), (Some(192), Some(144)));
    // The GNSS beside it, as a position topic with its rate and coverage.
    let g = &topic("/gnss")["positions"];
    assert_eq!(
        (g["kind"].as_str(), g["geodetic"].as_bool(), g["fixes"].as_u64()),
        (Some("sensor_msgs/NavSatFix"), Some(true), Some(103))
    );
    assert!((g["rate_hz"].as_f64().unwrap() - 5.0).abs() < 0.01 && g["coverage"].as_f64().unwrap() > 0.99, "{g}");
    assert_eq!(v["messages"], channels.iter().map(|c| c["messages"].as_u64().unwrap()).sum::<u64>());
}

/// A pipeline in `dir` that matches `query` against the sample reference log.
fn pipeline(dir: &Path, query: &Path, extra: &str) -> PathBuf {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let p = dir.join("p.toml");
    let text = format!(
        "[input]\nreference = \"{}\"\nquery = \"{}\"\n[[layers]]\nname = \"b9.dw\"\nscale = 30.0\n[regions]\nn = 50\n[vlad]\nwords = 16\niterations = 10\ntrain_frames = 40\n[ground_truth]\ntolerance = 1\n{extra}\n[output]\ndir = \"out\"\n",
        repo.join("sample_logs/reference.mcap").display(),
        query.display()
    );
    std::fs::write(&p, text).unwrap();
    p
}

/// The output log must be complete: summary, statistics, and every message readable.
fn assert_valid_output(path: &Path) -> (u64, BTreeMap<String, u64>) {
    let log = McapLog::open_all(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(log.summary_problem.is_none(), "{}: {:?}", path.display(), log.summary_problem);
    let mut n = 0;
    log.for_each_message(None, &mut |_| {
        n += 1;
        Ok(())
    })
    .unwrap();
    assert_eq!(n, log.messages);
    (n, log.channels.iter().map(|c| (c.topic.clone(), c.messages)).collect())
}

#[test]
fn results_log_has_every_channel_and_copies_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let q = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query.mcap");
    let p = pipeline(dir.path(), &q, "");
    let out = camal().arg("run").arg(&p).args(["--every", "4", "--copy-input"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (_, per) = assert_valid_output(&dir.path().join("out/results.mcap"));
    assert_eq!(per["/camal/match"], 50);
    assert_eq!(per["/camal/timing"], 50);
    assert_eq!(per["/camal/attention"], 50);
    assert_eq!(per["/camera/image/compressed"], 200, "the copied input");
}

#[test]
fn truncated_log_keeps_results_before_the_damage() {
    let dir = tempfile::tempdir().unwrap();
    let q = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query.mcap");
    let bytes = std::fs::read(&q).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let p = pipeline(dir.path(), &cut, "");
    let out = camal().arg("run").arg(&p).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(err.contains("cut.mcap") && err.contains("damaged"), "{err}");
    let (_, per) = assert_valid_output(&dir.path().join("out/results.mcap"));
    let n = per["/camal/match"];
    assert!(n > 80 && n < 200, "{n} matches before the damage");
    let csv = std::fs::read_to_string(dir.path().join("out/matches.csv")).unwrap();
    assert_eq!(csv.lines().count() as u64, n + 1);
    let s = json(&dir.path().join("out/summary.json"));
    assert!(s["input_damage"].as_str().unwrap().contains("damaged"));
}

#[test]
fn corrupt_chunk_is_reported_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let q = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query.mcap");
    let mut bytes = std::fs::read(&q).unwrap();
    // Flip bytes in the middle of the data section (inside a compressed chunk).
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let bad = dir.path().join("bad.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let p = pipeline(dir.path(), &bad, "");
    let out = camal().arg("run").arg(&p).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(!out.status.success());
    assert!(err.contains("bad.mcap"), "{err}");
    assert_valid_output(&dir.path().join("out/results.mcap"));
}

#[test]
fn not_an_mcap_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("notes.mcap");
    std::fs::write(&bad, b"hello, this is text").unwrap();
    let p = pipeline(dir.path(), &bad, "");
    let out = camal().arg("run").arg(&p).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1));
    assert!(err.contains("notes.mcap") && err.contains("magic"), "{err}");
}

/// Writes a log of ROS 2 CompressedImage messages, frame 3 of which is not a JPEG.
fn log_with_bad_frame(path: &Path) {
    let src = McapLog::open(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query.mcap"),
        &Selection { every: 1, ..Default::default() },
    )
    .unwrap();
    let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(path).unwrap())).unwrap();
    let mut chan = None;
    let mut i = 0u32;
    // The camera's messages (the log also carries GNSS and odometry).
    src.for_each_message(Some(&["/camera/image/compressed".to_string()]), &mut |m| {
        let id = *chan.get_or_insert_with(|| {
            let s = m.channel.schema.as_ref().unwrap();
            let sid = w.add_schema(&s.name, &s.encoding, &s.data).unwrap();
            w.add_channel(sid, &m.channel.topic, &m.channel.message_encoding, &BTreeMap::new()).unwrap()
        });
        if i < 12 {
            let mut data = m.data.to_vec();
            if i == 3 {
                // Keep the CDR header and sizes, destroy the JPEG inside.
                let n = data.len();
                for b in &mut data[n - 2000..n - 10] {
                    *b = 0;
                }
                let at = data.windows(2).position(|w| w == [0xff, 0xd8]).unwrap();
                data[at] = 0;
            }
            let h = mcap::records::MessageHeader {
                channel_id: id,
                sequence: i,
                log_time: m.log_time,
                publish_time: m.log_time,
            };
            w.write_to_known_channel(&h, &data).unwrap();
        }
        i += 1;
        Ok(())
    })
    .unwrap();
    w.finish().unwrap();
}

#[test]
fn bad_frame_fails_or_is_skipped_as_asked() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("q.mcap");
    log_with_bad_frame(&log);
    let p = pipeline(dir.path(), &log, "");
    let out = camal().arg("run").arg(&p).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("q.mcap") && err.contains("/camera/image/compressed") && err.contains("log time"), "{err}");
    let (_, per) = assert_valid_output(&dir.path().join("out/results.mcap"));
    assert_eq!(per["/camal/match"], 3, "the frames before the bad one");

    let out = camal().arg("run").arg(&p).args(["--bad-frames", "skip"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("warning: skipped frame"), "{err}");
    let s = json(&dir.path().join("out/summary.json"));
    assert_eq!(s["skipped_frames"], 1);
    assert_eq!(s["queries"], 11);
    let csv = std::fs::read_to_string(dir.path().join("out/matches.csv")).unwrap();
    let idx: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert!(!idx.contains(&"3") && idx.contains(&"4"), "{idx:?}");
}

#[test]
fn python_mcap_reader_reads_results() {
    // CI installs the official `mcap` and `mcap-ros2-support` packages into a virtual
    // environment and names its python in CAMAL_PYTHON.
    if std::env::var("CAMAL_PYTHON").is_err() {
        eprintln!("skipped: CAMAL_PYTHON is not set (.ci/run sets it to a venv with the mcap packages)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = camal()
        .args(["run", "pipelines/sample.toml", "--copy-input", "--no-rerun", "--output"])
        .arg(dir.path())
        .current_dir(repo)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    common::check_results_mcap(&dir.path().join("results.mcap"), 200);
}
