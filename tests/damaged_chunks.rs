//! A chunk whose CRC fails is skipped whole and reported; nothing from it reaches any
//! output, not even a copy of the input (issue 16, defect 3).

mod common;

use std::path::Path;

use common::camal;

/// Byte offsets and lengths of the chunk records of an MCAP file.
fn chunks(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 9 <= bytes.len() {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if op == 0x06 {
            out.push((at, 9 + len));
        }
        if op == 0x0f {
            break; // footer
        }
        at += 9 + len;
    }
    out
}

fn matches(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("matches.csv")).unwrap().lines().skip(1).map(str::to_string).collect()
}

#[test]
fn a_chunk_failing_its_crc_is_skipped_whole_and_reported() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let original = std::fs::read(repo.join("sample_logs/query.mcap")).unwrap();
    let found = chunks(&original);
    assert!(found.len() >= 2, "the sample log has several chunks: {found:?}");
    let (start, len) = found[1];
    let mut bytes = original.clone();
    // A flipped byte in the middle of the chunk's records.
    bytes[start + len / 2] ^= 0x40;
    let q = dir.path().join("q.mcap");
    std::fs::write(&q, &bytes).unwrap();

    let run = |query: &Path, out: &str| {
        camal()
            .args(["run", "pipelines/sample.toml", "--no-rerun", "--no-sequence", "--copy-input", "--query"])
            .arg(query)
            .arg("--output")
            .arg(dir.path().join(out))
            .current_dir(repo)
            .output()
            .unwrap()
    };
    let clean = run(&repo.join("sample_logs/query.mcap"), "clean");
    assert!(clean.status.success(), "{}", String::from_utf8_lossy(&clean.stderr));
    let damaged = run(&q, "damaged");
    let err = String::from_utf8_lossy(&damaged.stderr);
    assert_eq!(damaged.status.code(), Some(3), "{err}");
    assert!(err.contains("skipped") && err.contains(&format!("chunk at byte {start}")), "{err}");

    let (c, d) = (matches(&dir.path().join("clean")), matches(&dir.path().join("damaged")));
    assert!(!d.is_empty() && d.len() < c.len(), "{} of {} frames", d.len(), c.len());
    // Every answer written is one the clean log gives: nothing decoded from the damaged
    // chunk was used.
    // Issue 32, item 11: every frame keeps its place in the log (its query index), so
    // the frames after the damage are not renumbered onto other ground-truth rows.
    let clean_by_stamp: std::collections::HashMap<&str, &String> =
        c.iter().map(|l| (l.split(',').nth(1).unwrap(), l)).collect();
    for l in &d {
        let stamp = l.split(',').nth(1).unwrap();
        let expected = clean_by_stamp[stamp];
        assert_eq!(l, expected, "the answer and the query index of the frame at {stamp}");
    }
    assert!(err.contains("whose frames are left out") && err.contains("other frames were written"), "{err}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("damaged/summary.json")).unwrap()).unwrap();
    assert!(s["input_damage"].as_str().unwrap().contains("chunk"), "{s}");
    // The augmented log holds the undamaged chunks' camera messages only, under valid
    // CRCs, and opens with the official reader.
    let out = dir.path().join("damaged/results.mcap");
    let log = camal::source::McapLog::open_all(&out).unwrap();
    assert!(log.summary_problem.is_none(), "{:?}", log.summary_problem);
    let camera = log.channels.iter().find(|ch| ch.topic == "/camera/image/compressed").map_or(0, |ch| ch.messages);
    assert_eq!(camera as usize, d.len(), "the copy leaves the damaged chunk out");
    common::check_results_mcap(&out, d.len());
    assert_eq!(std::fs::read(repo.join("sample_logs/query.mcap")).unwrap(), original, "the input is untouched");
}

/// Where the summary section starts (from the footer), and its records' offsets and
/// opcodes.
fn summary_records(bytes: &[u8]) -> Vec<(usize, u8)> {
    let f = bytes.len() - 8 - 29;
    assert_eq!(bytes[f], 0x02, "the footer");
    let start = u64::from_le_bytes(bytes[f + 9..f + 17].try_into().unwrap()) as usize;
    let mut out = Vec::new();
    let mut at = start;
    while at < f {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        out.push((at, bytes[at]));
        at += 9 + len;
    }
    out
}

/// Issue 32, item 14: the summary was trusted without its CRC. One flipped bit in a
/// chunk index's offset dropped 171 intact frames; one in a schema's name refused the
/// whole log. A summary failing its CRC is ignored and the data section read in order.
#[test]
fn a_summary_failing_its_crc_is_ignored_and_the_data_section_read() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let original = std::fs::read(repo.join("sample_logs/query.mcap")).unwrap();
    let records = summary_records(&original);
    let chunk_index = records.iter().find(|r| r.1 == 0x08).expect("a chunk index").0;
    let schema = records.iter().find(|r| r.1 == 0x03).expect("a schema").0;
    let run = |query: &Path, out: &str| {
        camal()
            .args(["run", "pipelines/sample.toml", "--no-rerun", "--no-sequence", "--query"])
            .arg(query)
            .arg("--output")
            .arg(dir.path().join(out))
            .current_dir(repo)
            .output()
            .unwrap()
    };
    let clean = run(&repo.join("sample_logs/query.mcap"), "clean");
    assert!(clean.status.success(), "{}", String::from_utf8_lossy(&clean.stderr));
    let c = matches(&dir.path().join("clean"));
    // The chunk index's chunk_start_offset (after the two times), and the schema
    // name's first byte (after id and length).
    for (name, at) in [("offset", chunk_index + 9 + 16 + 1), ("schema", schema + 9 + 2 + 4)] {
        let mut bytes = original.clone();
        bytes[at] ^= 0x04;
        let q = dir.path().join(format!("{name}.mcap"));
        std::fs::write(&q, &bytes).unwrap();
        let out = run(&q, name);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{name}: {err}");
        assert_eq!(matches(&dir.path().join(name)), c, "{name}: every frame, as from the intact log");
        let info = camal().arg("info").arg(&q).output().unwrap();
        let text = String::from_utf8_lossy(&info.stdout).into_owned() + &String::from_utf8_lossy(&info.stderr);
        assert!(text.contains("CRC"), "{name}: info says why the summary is not used: {text}");
    }
}
