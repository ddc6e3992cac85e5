//! The CNN stage on successive sample frames, as `camal bench` times it, beside the
//! bare forward pass on one input (a profiling aid):
//! `cargo run --release --example cnn_frames [THREADS]`.
use std::sync::Arc;
use std::time::Instant;

use camal::encoder::EncoderNetwork;
use camal::encoder::LayerSetting;
use camal::source::{FrameSource, ImageFolder};

fn main() {
    let threads: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let model = camal::cnn::Model::embedded().unwrap();
    let layers: Vec<LayerSetting> =
        ["b9.dw", "b10.dw"].iter().map(|n| LayerSetting { name: n.to_string(), scale: 30.0 }).collect();
    let spec = Arc::new(EncoderNetwork::new(&model, &layers, 300, None).unwrap());
    let folder =
        ImageFolder::open(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query")).unwrap();
    let mut frames = Vec::new();
    folder
        .stream(&|i| i % 5 == 0, &mut |raw| {
            let mut f = camal::source::Frame::default();
            camal::source::decode(&raw, &mut f).unwrap();
            frames.push(f);
            true
        })
        .unwrap();
    let mut ws = spec.network.workspace();
    let mut features = Vec::new();
    let min_of = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        (v[0], v[v.len() / 2])
    };
    for _ in 0..2 {
        let mut pre = Vec::new();
        let mut fwd = Vec::new();
        let mut stage = Vec::new();
        for f in &frames {
            let t = Instant::now();
            camal::cnn::preprocess::rgb_to_tensor(&f.rgb, f.width, f.height, &spec.input, ws.input_mut());
            pre.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            spec.network.forward(&mut ws, threads);
            fwd.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            spec.cnn(&mut ws, &f.rgb, f.width, f.height, threads, &mut features);
            stage.push(t.elapsed().as_secs_f64() * 1e3);
        }
        println!(
            "{} frames, {threads} threads: preprocess {:.3?}, forward {:.3?}, whole stage {:.3?} (min, median ms)",
            frames.len(),
            min_of(&mut pre),
            min_of(&mut fwd),
            min_of(&mut stage)
        );
    }
}
