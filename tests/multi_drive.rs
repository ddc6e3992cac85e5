//! Multi-drive maps end to end: nordland-dev's summer traverse split into two overlapping
//! drives (frames 0-649 and 350-998) appended into one map and queried with the winter
//! traverse. The sequence stage must follow the query across the seam between the drives
//! as well as on the single-drive map, answer with rows of both drives, and never step
//! from the end of drive A into the start of drive B.

mod common;

use std::path::{Path, PathBuf};

use common::{camal, shared};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A folder of links to `frames` of a traverse (the frames stay in ../shared).
fn drive(from: &Path, frames: std::ops::Range<usize>, to: &Path) -> PathBuf {
    std::fs::create_dir_all(to).unwrap();
    let mut files: Vec<PathBuf> = std::fs::read_dir(from).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    for f in &files[frames] {
        std::os::unix::fs::symlink(f, to.join(f.file_name().unwrap())).unwrap();
    }
    to.to_path_buf()
}

fn ok(out: std::process::Output) -> std::process::Output {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    out
}

#[test]
fn a_query_is_followed_across_two_appended_drives() {
    let Some(shared) = shared() else { return };
    let data = shared.join("data/nordland-dev");
    let work = tempfile::tempdir().unwrap();
    let a = drive(&data.join("summer"), 0..650, &work.path().join("a"));
    let b = drive(&data.join("summer"), 350..999, &work.path().join("b"));
    let out = work.path().join("out");
    let map = work.path().join("map.camaldb");
    let index = |reference: &Path, append: bool| {
        let mut c = camal();
        c.args(["index", "pipelines/camal.toml", "--output"]).arg(&out).arg("--reference").arg(reference);
        c.arg("--database").arg(&map);
        if append {
            c.arg("--append");
        }
        ok(c.current_dir(repo()).output().unwrap())
    };
    index(&a, false);
    index(&b, true);
    // The map lists its drives.
    let info = ok(camal().args(["info", "--json"]).arg(&map).output().unwrap());
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    let drives = info["drives"].as_array().expect("camal info lists the drives");
    assert_eq!(drives.len(), 2, "{info}");
    assert_eq!((drives[0]["rows"].as_u64(), drives[1]["rows"].as_u64()), (Some(650), Some(649)), "{info}");
    assert!(drives[1]["source"].as_str().unwrap().ends_with("b"), "{info}");
    // Ground truth names rows of both drives: drive B's frame k is position 650 + k and
    // shows summer frame 350 + k.
    let gt = work.path().join("gt.csv");
    let mut text = String::from("query_index,reference_indices\n");
    for q in 0..999usize {
        let mut refs: Vec<usize> = (q.saturating_sub(2)..=(q + 2).min(649)).filter(|&r| r + 2 >= q).collect();
        if q + 2 >= 350 {
            refs.extend((q.saturating_sub(2).max(350)..=(q + 2).min(998)).map(|f| 650 + f - 350));
        }
        let list: Vec<String> = refs.iter().map(usize::to_string).collect();
        text.push_str(&format!("{q},{}\n", list.join(";")));
    }
    std::fs::write(&gt, text).unwrap();
    let run = ok(camal()
        .args(["match", "pipelines/camal.toml", "--json", "--no-rerun", "--no-mcap", "--output"])
        .arg(&out)
        .arg("--database")
        .arg(&map)
        .arg("--ground-truth")
        .arg(&gt)
        .current_dir(repo())
        .output()
        .unwrap());
    let s: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let multi = s["recall_at"]["1"].as_f64().unwrap();
    let answers: Vec<usize> = std::fs::read_to_string(out.join("matches.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert_eq!(answers.len(), 999);
    let in_b = answers.iter().filter(|&&r| r >= 650).count();
    assert!(in_b > 100 && answers.len() - in_b > 100, "answers in drive A {}, in B {in_b}", answers.len() - in_b);
    // No step across the seam: from A's last places straight to B's first ones.
    for (t, w) in answers.windows(2).enumerate() {
        assert!(!(w[0] >= 640 && w[0] < 650 && w[1] >= 650 && w[1] < 660), "frame {t}: {} -> {}", w[0], w[1]);
    }
    // Where drive A ends the answers carry on along drive B, at the place A's end shows
    // (B's frame 300 is summer frame 650).
    let first_b = (600..700).find(|&t| answers[t] >= 650).expect("the answers never move to drive B");
    assert!(
        answers[first_b].abs_diff(650 + first_b - 350) <= 3,
        "frame {first_b}: drive B row {}",
        answers[first_b] - 650
    );
    let on_b = (first_b..first_b + 40).filter(|&t| answers[t] >= 650).count();
    assert!(on_b >= 38, "{on_b} of the 40 frames after the seam answered in drive B");
    // The single-drive map of the whole traverse, the same query.
    let single_out = work.path().join("single");
    let run = ok(camal()
        .args(["run", "pipelines/camal.toml", "--json", "--no-rerun", "--no-mcap", "--output"])
        .arg(&single_out)
        .current_dir(repo())
        .output()
        .unwrap());
    let s1: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    let single = s1["recall_at"]["1"].as_f64().unwrap();
    eprintln!("multi-drive map: sequence R@1 {multi:.3} (answers in drive B: {in_b}); single-drive map: {single:.3}");
    assert!(multi >= single - 0.01, "multi-drive R@1 {multi}, single-drive {single}");
}
