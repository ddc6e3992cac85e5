//! `cargo bench`: each stage on its own, so a regression in one is visible. The
//! standard harness is not stable Rust, so this is a plain timing loop (medians of
//! repeated runs); `camal bench` is the full Table II.

use std::sync::Arc;
use std::time::Instant;

use camal::cnn::Model;
use camal::database::Database;
use camal::encoder::EncoderNetwork;
use camal::encoder::LayerSetting;
use camal::regions::LayerRegions;
use camal::source::{FrameSource, ImageFolder};
use camal::vlad::{Codebook, VladEncoder};

/// Median and minimum (the least disturbed run, on a shared machine) in ms.
fn median_ms(mut f: impl FnMut(), n: usize) -> Timing {
    f();
    let mut v: Vec<f64> = (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    Timing { median: v[n / 2], min: v[0] }
}

struct Timing {
    median: f64,
    min: f64,
}

impl std::fmt::Display for Timing {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        let p = f.precision().unwrap_or(3);
        write!(f, "{:8.p$} (min {:.p$})", self.median, self.min)
    }
}

fn main() {
    // `cargo bench --bench stages -- regions` runs one stage, repeated `--repeat` times
    // longer, for a profiler.
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let only = args.iter().find(|a| !a.starts_with('-')).cloned();
    let repeat: usize = args.iter().find_map(|a| a.strip_prefix("--repeat=")?.parse().ok()).unwrap_or(1);
    let wanted = |stage: &str| only.as_deref().is_none_or(|o| o == stage);
    let model = Model::embedded().expect("embedded model");
    let layers: Vec<LayerSetting> =
        ["b9.dw", "b10.dw"].iter().map(|n| LayerSetting { name: n.to_string(), scale: 30.0 }).collect();
    let spec = Arc::new(EncoderNetwork::new(&model, &layers, 300, None).expect("encoder"));
    let folder =
        ImageFolder::open(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query")).unwrap();
    let load = |index: usize| {
        let mut frame = camal::source::Frame::default();
        folder
            .stream(&|i| i == index, &mut |raw| {
                camal::source::decode(&raw, &mut frame).unwrap();
                false
            })
            .unwrap();
        frame
    };
    let (frame, other) = (load(50), load(150));

    let mut ws = spec.network.workspace();
    let mut features = Vec::new();
    spec.cnn(&mut ws, &frame.rgb, frame.width, frame.height, 1, &mut features);
    if wanted("cnn") {
        let t = median_ms(|| spec.cnn(&mut ws, &frame.rgb, frame.width, frame.height, 1, &mut features), 30 * repeat);
        println!("cnn (EfficientNet-Lite0 to b10.dw, 1 thread)   {t:.3} ms");
    }

    let mut ex = Vec::new();
    let (mut lr, mut rows) = (Vec::<LayerRegions>::new(), Vec::new());
    if wanted("regions") {
        let t = median_ms(|| spec.regions(&mut ex, &features, &mut lr, &mut rows), 50 * repeat);
        println!("regions (2 layers, N 300)                      {t:.3} ms");
    }

    // Words drawn from another frame's regional features, as a trained codebook's
    // words are not the query's own rows.
    let dim = spec.dim;
    let (mut of, mut orows) = (Vec::new(), Vec::new());
    spec.cnn(&mut ws, &other.rgb, other.width, other.height, 1, &mut of);
    spec.regions(&mut ex, &of, &mut lr, &mut orows);
    spec.cnn(&mut ws, &frame.rgb, frame.width, frame.height, 1, &mut features);
    spec.regions(&mut ex, &features, &mut lr, &mut rows);
    let centers: Vec<f32> =
        orows.chunks(dim).filter(|r| r.iter().any(|&v| v != 0.0)).step_by(2).take(128).flatten().copied().collect();
    let cb = Codebook::new(centers.len() / dim, dim, centers, String::new());
    let mut enc = VladEncoder::new();
    let mut desc = vec![0f32; cb.descriptor_len()];
    enc.encode(&cb, &rows, &mut desc);
    if wanted("vlad") {
        let t = median_ms(|| enc.encode(&cb, &rows, &mut desc), 50 * repeat);
        println!("vlad (600 rows, {} words)                      {t:.3} ms", cb.words);
    }
    if !wanted("match") {
        return;
    }

    let mut db = Database::new(desc.len(), String::new(), String::new());
    for i in 0..1622 {
        db.push(&desc, i, i, "");
    }
    let mut scores = Vec::new();
    let t = median_ms(|| camal::matcher::score_one(&db, &desc, &mut scores), 10 * repeat);
    println!(
        "match one query, R = 1622                      {:8.5} ms/pair (min {:.5})",
        t.median / 1622.0,
        t.min / 1622.0
    );
    let block: Vec<f32> = (0..256).flat_map(|_| desc.iter().copied()).collect();
    let t = median_ms(|| camal::matcher::score_many(&db, &block, &mut scores), 5 * repeat);
    println!(
        "match 256 queries, R = 1622                    {:8.5} ms/pair (min {:.5})",
        t.median / (256.0 * 1622.0),
        t.min / (256.0 * 1622.0)
    );
}
