//! What decoding for the CNN's input does to the descriptors of camera-size frames
//! (issue 31, item 4). Each frame of a log is encoded three ways with the default
//! model: the reference (a full decode, then an exact area resize to the CNN's input:
//! what an ideal antialiased pipeline gives), as camal decodes it now (DCT-scaled JPEG
//! decode or raw filter, then the CNN's bilinear resize), and as it did before (a full
//! decode, then the CNN's bilinear resize of the whole frame, which aliases). Prints the
//! cosine of each to the reference: of the CNN's region-layer features and of the VLAD
//! descriptors (codebook from the reference encodings of the log's frames).
//!
//! `cargo run --release --example hd_descriptors -- LOG [FRAMES]`
use std::path::PathBuf;
use std::sync::Arc;

use camal::encoder::{Encoder, EncoderNetwork, LayerSetting};
use camal::source::{self, fit::area_exact, Fit, Frame, Selection};
use camal::timing::FrameTimes;
use camal::vlad::Codebook;

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(&x, &y)| f64::from(x) * f64::from(y)).sum();
    let norm = |v: &[f32]| v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt();
    dot / (norm(a) * norm(b)).max(1e-30)
}

fn main() {
    let mut args = std::env::args().skip(1);
    let log = PathBuf::from(args.next().expect("usage: hd_descriptors LOG [FRAMES]"));
    let count: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(30);
    let model = camal::cnn::Model::embedded().unwrap();
    let layers: Vec<LayerSetting> =
        ["b9.dw", "b10.dw"].iter().map(|n| LayerSetting { name: n.to_string(), scale: 30.0 }).collect();
    let spec = Arc::new(EncoderNetwork::new(&model, &layers, 300, None).unwrap());
    let (iw, ih) = (spec.input.width, spec.input.height);
    let fit = Fit { width: iw, height: ih };
    let drive = source::open(&log, &Selection { every: 1, ..Default::default() }).unwrap();
    // [reference, now, before] per frame: (rgb, width, height).
    let mut ways: Vec<[(Vec<u8>, usize, usize); 3]> = Vec::new();
    let mut size = (0, 0);
    drive
        .stream(&|i| i % 3 == 0, &mut |raw| {
            let (mut full, mut fitted) = (Frame::default(), Frame::default());
            source::decode(&raw, &mut full).unwrap();
            source::decode_for(&raw, &mut fitted, Some(fit)).unwrap();
            size = (full.width, full.height);
            let exact: Vec<u8> =
                area_exact(&full.rgb, (full.width, full.height), (iw, ih)).iter().map(|v| v.round() as u8).collect();
            ways.push([
                (exact, iw, ih),
                (fitted.rgb, fitted.width, fitted.height),
                (full.rgb, full.width, full.height),
            ]);
            ways.len() < count
        })
        .unwrap();
    let mut enc = Encoder::new(spec.clone());
    let mut t = FrameTimes::default();
    // Codebook words drawn from the reference encodings' regional descriptors.
    let mut pool = Vec::new();
    for w in &ways {
        enc.regions(&w[0].0, w[0].1, w[0].2, &mut t);
        pool.extend_from_slice(enc.rows());
    }
    let rows = pool.len() / spec.dim;
    let words = 64.min(rows);
    let step = rows / words;
    let centers: Vec<f32> =
        (0..words).flat_map(|i| pool[i * step * spec.dim..(i * step + 1) * spec.dim].to_vec()).collect();
    let cb = Codebook::new(words, spec.dim, centers, String::new());
    let mut desc =
        [vec![0.0f32; cb.descriptor_len()], vec![0.0f32; cb.descriptor_len()], vec![0.0f32; cb.descriptor_len()]];
    let mut features: [Vec<f32>; 3] = Default::default();
    let (mut feat_cos, mut desc_cos) = ([Vec::new(), Vec::new()], [Vec::new(), Vec::new()]);
    let mut ws = spec.network.workspace();
    for w in &ways {
        for k in 0..3 {
            let (rgb, fw, fh) = (&w[k].0, w[k].1, w[k].2);
            enc.encode(rgb, fw, fh, &cb, &mut desc[k], &mut t);
            spec.cnn(&mut ws, rgb, fw, fh, 2, &mut features[k]);
        }
        for k in 1..3 {
            feat_cos[k - 1].push(cosine(&features[k], &features[0]));
            desc_cos[k - 1].push(cosine(&desc[k], &desc[0]));
        }
    }
    let stats = |v: &[f64]| {
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        (mean, v.iter().cloned().fold(f64::INFINITY, f64::min))
    };
    println!(
        "{}: {} frames of {}x{}, decoded for the CNN as {}x{}",
        log.display(),
        ways.len(),
        size.0,
        size.1,
        ways[0][1].1,
        ways[0][1].2
    );
    for (k, name) in [(0, "now (DCT scale / filter, then bilinear)"), (1, "before (full decode, bilinear)")] {
        let (fm, fmin) = stats(&feat_cos[k]);
        let (dm, dmin) = stats(&desc_cos[k]);
        println!("  {name}: cosine to the reference: features mean {fm:.4} (min {fmin:.4}), VLAD descriptors mean {dm:.4} (min {dmin:.4})");
    }
}
