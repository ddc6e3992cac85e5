//! The whole pipeline streaming the sample log, against what perfect overlap of its
//! stages would give: how much of the stage parallelism a real run gets.

use std::path::Path;
use std::sync::Arc;

use serde::Serialize;

use super::random_database;
use crate::encoder::EncoderNetwork;
use crate::error::{Error, Result};
use crate::matcher::{self, BlockMatcher, Matched};
use crate::pipeline::{self, CnnMode, EncodePass, Options, Product};
use crate::source::{self, Selection};
use crate::timing::{FrameTimes, Times};
use crate::vlad::Codebook;

/// The streaming pipeline's throughput.
#[derive(Debug, Serialize)]
pub(crate) struct StreamBench {
    pub mode: CnnMode,
    pub log: String,
    pub frames: usize,
    pub frames_per_second: f64,
    /// Median per-stage times (ms) inside the pipeline.
    pub stage_ms: std::collections::BTreeMap<String, f64>,
    pub workers: std::collections::BTreeMap<String, usize>,
    /// Threads inside each CNN worker.
    pub cnn_threads: usize,
    /// 1 / max(stage time / workers): what perfect overlap would give.
    pub bound_frames_per_second: f64,
    pub share_of_bound: f64,
    /// CPU time of the whole process over wall time, in cores (of `cores()`).
    pub cores_busy: f64,
    /// 1 / sum of stage times: no overlap at all.
    pub serial_frames_per_second: f64,
}

pub(super) fn bench_stream(
    path: &Path,
    spec: Arc<EncoderNetwork>,
    mode: CnnMode,
    opts: Options,
    words: usize,
) -> Result<StreamBench> {
    let log = source::open(path, &Selection { every: 1, ..Default::default() })?;
    // A codebook from the first frames' features, then the whole log through the
    // pipeline, matched in blocks against a database of the reference log's size.
    let mut rows = Vec::new();
    let pass = EncodePass { source: &*log, keep: &|i| i < 8, spec: spec.clone(), product: Product::Rows };
    pipeline::run(
        pass,
        &opts,
        |it| {
            rows.extend(it.rows.chunks(spec.dim).filter(|r| r.iter().any(|&v| v != 0.0)).flatten().copied());
            Ok(())
        },
        &mut |_| {},
    )?;
    let n = rows.len() / spec.dim;
    if n == 0 {
        return Err(Error::Input {
            path: path.to_path_buf(),
            reason: "its first frames have no regional features to build a codebook from".into(),
        });
    }
    let step = (n / words).max(1);
    let centers: Vec<f32> =
        (0..words).flat_map(|i| rows[(i * step % n) * spec.dim..((i * step % n) + 1) * spec.dim].to_vec()).collect();
    let cb = Arc::new(Codebook::new(words, spec.dim, centers, String::new()));
    let db = random_database(200, cb.descriptor_len(), 3);
    let mut times = Times::default();
    let mut matcher = BlockMatcher::new(10, matcher::BLOCK);
    let mut matched = |m: Matched<'_, FrameTimes>| -> Result<()> {
        let mut t = m.tag;
        t.matching = m.ms;
        times.push(&t);
        Ok(())
    };
    let pass = EncodePass { source: &*log, keep: &|_| true, spec: spec.clone(), product: Product::Descriptor(cb) };
    let cpu0 = super::machine::cpu_seconds();
    let stats =
        pipeline::run(pass, &opts, |it| matcher.push(&db, &it.descriptor, it.times, &mut matched), &mut |_| {})?;
    let cpu_s = super::machine::cpu_seconds() - cpu0;
    matcher.flush(&db, &mut matched)?;
    let mut stage_ms = std::collections::BTreeMap::new();
    let mut workers = std::collections::BTreeMap::new();
    for (stage, count) in
        [("decode", opts.decoders), ("cnn", opts.cnn), ("regions", opts.regions), ("vlad", opts.vlad), ("match", 1)]
    {
        let median = times.median(|t| t.stages().iter().find(|(k, _)| *k == stage).map_or(0.0, |(_, v)| *v));
        stage_ms.insert(stage.to_string(), median);
        workers.insert(stage.to_string(), count);
    }
    let slowest = stage_ms.iter().map(|(k, v)| v / workers[k] as f64).fold(0.0, f64::max);
    let fps = if stats.wall_s > 0.0 { stats.frames as f64 / stats.wall_s } else { 0.0 };
    let bound = if slowest > 0.0 { 1e3 / slowest } else { 0.0 };
    Ok(StreamBench {
        mode,
        log: path.display().to_string(),
        frames: stats.frames,
        frames_per_second: fps,
        serial_frames_per_second: 1e3 / stage_ms.values().sum::<f64>().max(1e-9),
        stage_ms,
        workers,
        cnn_threads: opts.cnn_threads,
        bound_frames_per_second: bound,
        share_of_bound: if bound > 0.0 { fps / bound } else { 0.0 },
        cores_busy: if stats.wall_s > 0.0 { cpu_s / stats.wall_s } else { 0.0 },
    })
}

/// The log against the sample drive, streamed in turns in the same run (throughput
/// mode): on a shared machine the other tenants' load moves both alike, and the ratio
/// is what stays.
#[derive(Debug, Serialize)]
pub(crate) struct VersusSample {
    pub sample: String,
    /// Frames per second of the sample drive and of the log, turn by turn.
    pub sample_frames_per_second: Vec<f64>,
    pub log_frames_per_second: Vec<f64>,
    /// The median over turns of log / sample.
    pub ratio: f64,
    /// CPU milliseconds (all threads) per frame, turn by turn: what the stream costs,
    /// whatever share of the cores the machine's other tenants leave it.
    pub sample_cpu_ms_per_frame: Vec<f64>,
    pub log_cpu_ms_per_frame: Vec<f64>,
    /// The median over turns of sample / log CPU per frame: the log's frames/s as a
    /// share of the sample's where the pipeline keeps every core busy.
    pub cpu_ratio: f64,
}

pub(super) fn versus_sample(
    path: &Path,
    sample: &Path,
    spec: Arc<EncoderNetwork>,
    turns: usize,
) -> Result<VersusSample> {
    let opts = Options::new(CnnMode::Throughput, [0; 5], false);
    let (mut s, mut l, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
    let (mut sc, mut lc, mut cpu_ratios) = (Vec::new(), Vec::new(), Vec::new());
    let cpu_ms =
        |b: &StreamBench| if b.frames_per_second > 0.0 { 1e3 * b.cores_busy / b.frames_per_second } else { 0.0 };
    for _ in 0..turns {
        let a = bench_stream(sample, spec.clone(), CnnMode::Throughput, opts, 128)?;
        let b = bench_stream(path, spec.clone(), CnnMode::Throughput, opts, 128)?;
        s.push(a.frames_per_second);
        l.push(b.frames_per_second);
        ratios.push(if a.frames_per_second > 0.0 { b.frames_per_second / a.frames_per_second } else { 0.0 });
        let (ca, cb) = (cpu_ms(&a), cpu_ms(&b));
        sc.push(ca);
        lc.push(cb);
        cpu_ratios.push(if cb > 0.0 { ca / cb } else { 0.0 });
    }
    ratios.sort_by(f64::total_cmp);
    cpu_ratios.sort_by(f64::total_cmp);
    Ok(VersusSample {
        sample: sample.display().to_string(),
        sample_frames_per_second: s,
        log_frames_per_second: l,
        ratio: crate::timing::median(&ratios),
        sample_cpu_ms_per_frame: sc,
        log_cpu_ms_per_frame: lc,
        cpu_ratio: crate::timing::median(&cpu_ratios),
    })
}
