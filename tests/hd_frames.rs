//! Camera-size frames through the whole job (issue 31): a run on 1280x960 JPEGs reduces
//! them while decoding, and what it writes over the log's own images (the region boxes
//! of `/camal/annotations`) is in the images' own pixels, not the reduced frame's.

mod common;

use std::path::Path;

use common::camal;

/// The sample drive's first frames, enlarged to 1280x960 and written as JPEG q90.
fn hd_folders(root: &Path) {
    let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs");
    for (sub, from) in [("ref", "reference"), ("query", "query")] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
        for i in 0..6 {
            let name = format!("frame-{i:05}.jpg");
            let img = image::open(samples.join(from).join(&name)).unwrap().to_rgb8();
            let big = image::imageops::resize(&img, 1280, 960, image::imageops::FilterType::CatmullRom);
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90).encode_image(&big).unwrap();
            std::fs::write(root.join(sub).join(&name), jpeg).unwrap();
        }
    }
}

#[test]
fn a_run_on_hd_jpegs_reduces_them_and_annotates_in_the_images_own_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    hd_folders(root);
    let p = root.join("p.toml");
    std::fs::write(
        &p,
        "[input]\nreference = \"ref\"\nquery = \"query\"\n[[layers]]\nname = \"b9.dw\"\nscale = 10.0\n[regions]\nn = 20\n[vlad]\nwords = 4\niterations = 5\n[output]\ndir = \"out\"\n",
    )
    .unwrap();
    let out = camal().arg("run").arg(&p).args(["--tolerance", "1", "--json", "--no-rerun"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["queries"], 6, "{summary}");

    // The region boxes over the 1280x960 camera images: inside them, and spread over
    // them (the reduced frame is 299x224; boxes scaled to it would end there).
    let log = std::fs::read(root.join("out/results.mcap")).unwrap();
    let (mut boxes, mut max_x, mut max_y) = (0, 0.0f64, 0.0f64);
    for m in mcap::MessageStream::new(&log).unwrap() {
        let m = m.unwrap();
        if m.channel.topic != "/camal/annotations" {
            continue;
        }
        let obj: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        for p in obj["points"].as_array().unwrap() {
            for q in p["points"].as_array().unwrap() {
                let (x, y) = (q["x"].as_f64().unwrap(), q["y"].as_f64().unwrap());
                assert!((0.0..=1280.0).contains(&x) && (0.0..=960.0).contains(&y), "{q}");
                (max_x, max_y) = (max_x.max(x), max_y.max(y));
            }
            boxes += 1;
        }
    }
    assert!(boxes > 6, "{boxes} boxes");
    assert!(max_x > 400.0 && max_y > 300.0, "boxes end at ({max_x}, {max_y}): scaled to the reduced frame?");
    common::check_results_mcap(&root.join("out/results.mcap"), 6);
}
