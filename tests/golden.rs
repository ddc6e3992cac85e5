//! The golden vectors of ../shared/golden (scikit-image / scikit-learn reference code):
//! regions to the box, energies and descriptors to 1e-5, VLAD to 1e-6, PR curve.

mod common;

use camal::cnn::Shape;
use camal::eval::{auc, precision_recall_curve};
use camal::regions::{LayerRegions, RegionExtractor};
use camal::vlad::{Codebook, VladEncoder};
use common::*;

fn check_regions(name: &str) {
    let Some(shared) = shared() else { return };
    let g = json(&shared.join("golden").join(format!("{name}.json")));
    let feat = f32s(&g["feat_chw"]);
    let fa = g["feat_chw"].as_array().unwrap();
    let shape = Shape { c: fa.len(), h: fa[0].as_array().unwrap().len(), w: fa[0][0].as_array().unwrap().len() };
    let n = g["N"].as_u64().unwrap() as usize;
    let mut ex = RegionExtractor::new();
    let mut all = LayerRegions::default();
    let mut rois_all = vec![f32::NAN; n * shape.c];
    ex.extract_all(&feat, shape, 1.0, n, &mut all, &mut rois_all);
    assert_eq!(all.total, g["num_regions_total"].as_u64().unwrap() as usize, "{name}: region count");
    // The fast path labels only what can reach the top N; it must select the same.
    let mut out = LayerRegions::default();
    let mut descriptors = vec![f32::NAN; n * shape.c];
    ex.extract(&feat, shape, 1.0, n, &mut out, &mut descriptors);
    assert_eq!(out.regions, all.regions, "{name}: fast path selects differently");
    assert_eq!(descriptors, rois_all, "{name}: fast path descriptors differ");
    let boxes = g["boxes"].as_array().unwrap();
    assert_eq!(out.regions.len(), boxes.len(), "{name}: selected count");
    for (i, (r, b)) in out.regions.iter().zip(boxes).enumerate() {
        let b: Vec<u16> = b.as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u16).collect();
        assert_eq!(r.bbox.to_vec(), b, "{name}: box {i}");
        assert_eq!(r.channel as u64, g["channels"][i].as_u64().unwrap(), "{name}: channel {i}");
        let e = g["energies"][i].as_f64().unwrap() as f32;
        assert!((r.energy - e).abs() <= 1e-5 * e.abs().max(1.0), "{name}: energy {i}: {} vs {e}", r.energy);
    }
    let rois = f32s(&g["rois"]);
    assert_close(&descriptors, &rois, 1e-5, &format!("{name}: rois"));
}

#[test]
fn regions_small_matches_golden() {
    check_regions("regions_small");
}

#[test]
fn regions_edge_cases_match_golden() {
    // 8-connectivity, background below 1, ties, fewer regions than N (zero rows).
    check_regions("regions_edge");
}

#[test]
fn regions_layer_matches_golden() {
    check_regions("regions_layer");
}

#[test]
fn regions_are_reused_without_stale_state() {
    // The same extractor on two different maps must give each map's own answer.
    let Some(shared) = shared() else { return };
    let a = json(&shared.join("golden/regions_layer.json"));
    let b = json(&shared.join("golden/regions_edge.json"));
    let mut ex = RegionExtractor::new();
    let mut out = LayerRegions::default();
    let mut d = vec![0.0; 100 * 64];
    ex.extract_all(&f32s(&a["feat_chw"]), Shape { c: 64, h: 13, w: 13 }, 1.0, 100, &mut out, &mut d);
    // The same buffer again: the zero rows past the regions must be rewritten.
    d.truncate(30 * 6);
    ex.extract_all(&f32s(&b["feat_chw"]), Shape { c: 6, h: 7, w: 9 }, 1.0, 30, &mut out, &mut d);
    assert_eq!(out.total, 14);
    assert_close(&d, &f32s(&b["rois"]), 1e-5, "rois after reuse");
}

#[test]
fn vlad_matches_golden() {
    let Some(shared) = shared() else { return };
    let g = json(&shared.join("golden/vlad.json"));
    let x = f32s(&g["X"]);
    let centers = f32s(&g["centers"]);
    let v = g["centers"].as_array().unwrap().len();
    let k = centers.len() / v;
    let cb = Codebook::new(v, k, centers, String::new());
    let mut enc = VladEncoder::new();
    let mut out = vec![0.0; v * k];
    enc.encode(&cb, &x, &mut out);
    let expect_assign: Vec<u32> =
        g["assignment"].as_array().unwrap().iter().map(|a| a.as_u64().unwrap() as u32).collect();
    assert_eq!(enc.assignment(), &expect_assign[..]);
    let expect = f32s(&g["vlad"]);
    for (i, (a, b)) in out.iter().zip(&expect).enumerate() {
        assert!((a - b).abs() <= 1e-6, "vlad[{i}]: {a} vs {b}");
    }
}

#[test]
fn pr_curve_and_auc_match_scikit_learn() {
    let Some(shared) = shared() else { return };
    let g = json(&shared.join("golden/pr_auc.json"));
    let matches: Vec<bool> = g["matches"].as_array().unwrap().iter().map(|m| m.as_u64().unwrap() == 1).collect();
    let scores = flat(&g["scores"]);
    let c = precision_recall_curve(&matches, &scores);
    let cmp = |a: &[f64], b: Vec<f64>, what: &str| {
        assert_eq!(a.len(), b.len(), "{what} length");
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!((x - y).abs() < 1e-12, "{what}[{i}]: {x} vs {y}");
        }
    };
    cmp(&c.precision, flat(&g["precision"]), "precision");
    cmp(&c.recall, flat(&g["recall"]), "recall");
    cmp(&c.thresholds, flat(&g["thresholds"]), "thresholds");
    let a = auc(&c.recall, &c.precision);
    assert!((a - g["auc_pr"].as_f64().unwrap()).abs() < 1e-12, "auc {a}");
}
