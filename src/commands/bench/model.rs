//! One network configuration measured stage by stage, a row of Table II: the encode
//! stages on sample frames, matching against random databases of growing size, and the
//! battery figure derived from the measured CPU utilisation.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use super::machine::{core_round_trip_ns, cpu_seconds};
use super::{random_database, time_ms, Stat};
use crate::cnn::preprocess::rgb_to_tensor;
use crate::database::Storage;
use crate::encoder::{Encoder, EncoderNetwork};
use crate::error::{Error, Result};
use crate::matcher;
use crate::source::{self, Frame};
use crate::timing::{ms_since, FrameTimes};
use crate::vlad::Codebook;

/// The figures of one network configuration.
#[derive(Debug, Serialize)]
pub(crate) struct ModelBench {
    pub name: String,
    pub input: String,
    pub layers: Vec<String>,
    pub n: usize,
    pub words: usize,
    pub cnn_gflop: f64,
    pub m_f: Stat,
    /// The network's forward pass alone, on inputs prepared beforehand: what M_f holds
    /// besides the resize, normalisation and copying out of the region layers, and what
    /// a peer's CNN figure covers.
    pub forward: Stat,
    /// [`super::machine::core_round_trip_ns`] before and after the CNN was timed: which
    /// placement of the cores the CNN figures come from (None: one CPU).
    pub core_round_trip_ns: Option<[f64; 2]>,
    pub m_e: Stat,
    pub m_v: Stat,
    pub t_e: Stat,
    pub cnn_gflops: f64,
    pub cnn_share_of_peak: f64,
    pub regions_per_layer: f64,
    pub descriptor_floats: usize,
    /// In f32 (the paper's column is float64).
    pub descriptor_bytes: usize,
    /// What one reference costs in the database (half precision).
    pub database_bytes_per_reference: usize,
    /// Single query against R = 1622 references, per reference pair.
    pub m_m_single: Stat,
    /// Database bytes streamed per second by the single-query match, as a share of
    /// the machine's read bandwidth (the bound: one query reads each reference once).
    pub single_share_of_bandwidth: f64,
    /// The same with the database held as 8-bit integers (`[match] storage = "i8"`).
    pub m_m_single_i8: Stat,
    pub single_i8_share_of_bandwidth: f64,
    /// Batched queries (a block of 256) against R = 1622, per pair.
    pub m_m_batched: Stat,
    pub batched_gflops: f64,
    pub batched_share_of_peak: f64,
    /// (R, M_q = t_e + M_m(R) * R) in ms.
    pub m_q: Vec<(usize, f64)>,
    pub cpu_utilisation_encode: f64,
    pub cpu_utilisation_match: f64,
    /// `(U_e * t_e + U_m * t_m) * Q / (2.5 * 3600)` with t in ms, Q = 1622.
    pub battery_mah: f64,
}

/// Up to `count` decoded frames of the drive at `path` (every third), reduced for `fit`.
pub(super) fn sample_frames(path: &Path, count: usize, fit: source::Fit) -> Result<Vec<Frame>> {
    let drive = source::open(path, &source::Selection { every: 1, ..Default::default() })?;
    let mut frames = Vec::new();
    drive.stream(&|i| i % 3 == 0, &mut |raw| {
        let mut f = Frame::default();
        if source::decode_for(&raw, &mut f, Some(fit)).is_ok() {
            frames.push(f);
        }
        frames.len() < count
    })?;
    if frames.is_empty() {
        return Err(Error::Input { path: path.to_path_buf(), reason: "no frames to benchmark on".into() });
    }
    Ok(frames)
}

/// What every model's measurement shares: the frames, the codebook size, and the
/// machine figures its shares are taken of.
pub(super) struct Setup<'a> {
    pub(super) frames: &'a [Frame],
    pub(super) words: usize,
    /// SGEMM peak, GFLOP/s.
    pub(super) peak: f64,
    /// Read bandwidth, GB/s.
    pub(super) bandwidth: f64,
    pub(super) quick: bool,
}

pub(super) fn bench_model(name: &str, spec: Arc<EncoderNetwork>, setup: &Setup) -> Result<ModelBench> {
    let Setup { frames, words, peak, bandwidth, quick } = *setup;
    let mut enc = Encoder::new(spec.clone());
    let cores = crate::pipeline::cores();
    enc.set_threads(cores);
    // Codebook: words drawn from real regional features of other frames (k-means
    // quality does not change the cost of encoding).
    let mut t = FrameTimes::default();
    let mut pool = Vec::new();
    for f in frames.iter().rev().take(8) {
        enc.regions(&f.rgb, f.width, f.height, &mut t);
        pool.extend(enc.rows().chunks(spec.dim).filter(|r| r.iter().any(|&v| v != 0.0)).flat_map(|r| r.to_vec()));
    }
    let rows = pool.len() / spec.dim;
    if rows < words {
        return Err(Error::training_codebook(format!("{name}: only {rows} regional features for {words} words")));
    }
    let step = rows / words;
    let centers: Vec<f32> =
        (0..words).flat_map(|i| pool[i * step * spec.dim..(i * step + 1) * spec.dim].to_vec()).collect();
    let cb = Codebook::new(words, spec.dim, centers, String::new());

    let mut out = vec![0.0f32; cb.descriptor_len()];
    let (mut f_ms, mut e_ms, mut v_ms, mut regions) = (Vec::new(), Vec::new(), Vec::new(), 0usize);
    for f in frames.iter().take(3) {
        enc.encode(&f.rgb, f.width, f.height, &cb, &mut out, &mut t);
    }
    let trip_before = core_round_trip_ns();
    let (cpu0, wall0) = (cpu_seconds(), Instant::now());
    for f in frames {
        enc.encode(&f.rgb, f.width, f.height, &cb, &mut out, &mut t);
        f_ms.push(t.cnn);
        e_ms.push(t.regions);
        v_ms.push(t.vlad);
    }
    // Outside the timed loop: the full count labels every region.
    for f in frames {
        enc.regions(&f.rgb, f.width, f.height, &mut t);
        regions += enc.all_regions();
    }
    let u_e = (cpu_seconds() - cpu0) / (wall0.elapsed().as_secs_f64() * cores as f64);
    let mut ws = spec.network.workspace();
    let mut forward_ms = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().take(3).chain(frames).enumerate() {
        rgb_to_tensor(&f.rgb, f.width, f.height, &spec.input, ws.input_mut());
        let t = Instant::now();
        spec.network.forward(&mut ws, cores);
        if i >= 3.min(frames.len()) {
            forward_ms.push(ms_since(t));
        }
    }
    let core_round_trip_ns = trip_before.zip(core_round_trip_ns()).map(|(a, b)| [a, b]);
    let te: Vec<f64> = f_ms.iter().zip(&e_ms).zip(&v_ms).map(|((a, b), c)| a + b + c).collect();
    let m_f = Stat::of(&f_ms);
    let gflop = spec.network.flops() as f64 / 1e9;
    let cnn_gflops = gflop / (m_f.median / 1e3);

    // Matching: random unit descriptors of the real size.
    let dim = cb.descriptor_len();
    let sizes: &[usize] = if quick { &[250, 1622] } else { &[250, 500, 1000, 1622, 2500, 5000] };
    let mut scores = Vec::new();
    let mut m_q = Vec::new();
    let mut single = Stat::default();
    let mut single_i8 = Stat::default();
    let mut batched = Stat::default();
    let mut batched_gflops = 0.0;
    let mut u_m = 0.0;
    for &r in sizes {
        let mut db = random_database(r, dim, 7 + r as u64);
        let q: Vec<f32> = db.descriptor_f32(0);
        let (cpu0, wall0) = (cpu_seconds(), Instant::now());
        let s = time_ms(|| matcher::score_one(&db, &q, &mut scores), 2, if quick { 5 } else { 15 });
        let per = Stat { median: s.median / r as f64, min: s.min / r as f64, max: s.max / r as f64 };
        m_q.push((r, Stat::of(&te).median + per.median * r as f64));
        if r == 1622 {
            u_m = (cpu_seconds() - cpu0) / (wall0.elapsed().as_secs_f64() * cores as f64);
            single = per;
            let block = 256;
            let queries: Vec<f32> = (0..block).flat_map(|i| db.descriptor_f32(i % r)).collect();
            let s = time_ms(|| matcher::score_many(&db, &queries, &mut scores), 1, if quick { 2 } else { 5 });
            let pairs = (block * r) as f64;
            batched = Stat { median: s.median / pairs, min: s.min / pairs, max: s.max / pairs };
            batched_gflops = 2.0 * pairs * dim as f64 / (s.median * 1e6);
            // The same database held as 8-bit integers (`[match] storage = "i8"`).
            db.set_storage(Storage::I8);
            let s = time_ms(|| matcher::score_one(&db, &q, &mut scores), 2, if quick { 5 } else { 15 });
            single_i8 = Stat { median: s.median / r as f64, min: s.min / r as f64, max: s.max / r as f64 };
        }
    }
    let t_e = Stat::of(&te);
    let q = 1622.0;
    let t_m = single.median * 1622.0;
    let battery = (u_e * t_e.median + u_m * t_m) * q / (2.5 * 3600.0);
    Ok(ModelBench {
        name: name.into(),
        input: format!("{}x{}", spec.input.height, spec.input.width),
        layers: spec.layers.iter().map(|l| l.name.clone()).collect(),
        n: spec.n,
        words,
        cnn_gflop: gflop,
        m_f,
        forward: Stat::of(&forward_ms),
        core_round_trip_ns,
        m_e: Stat::of(&e_ms),
        m_v: Stat::of(&v_ms),
        t_e,
        cnn_gflops,
        cnn_share_of_peak: cnn_gflops / peak,
        regions_per_layer: regions as f64 / (frames.len() * spec.layers.len()) as f64,
        descriptor_floats: dim,
        descriptor_bytes: dim * 4,
        database_bytes_per_reference: dim * 2,
        m_m_single: single,
        single_share_of_bandwidth: (dim * 2) as f64 / (single.median * 1e6) / bandwidth,
        m_m_single_i8: single_i8,
        single_i8_share_of_bandwidth: (dim + 4) as f64 / (single_i8.median * 1e6) / bandwidth,
        m_m_batched: batched,
        batched_gflops,
        batched_share_of_peak: batched_gflops / peak,
        m_q,
        cpu_utilisation_encode: u_e,
        cpu_utilisation_match: u_m,
        battery_mah: battery,
    })
}
