//! The whole pipeline streaming the sample log, against what perfect overlap of its
//! stages would give: how much of the stage parallelism a real run gets.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use super::random_database;
use crate::encoder::EncoderSpec;
use crate::error::Result;
use crate::matcher;
use crate::pipeline::{self, Options, Product};
use crate::source::{self, Selection};
use crate::vlad::Codebook;

/// The streaming pipeline's throughput.
#[derive(Debug, Serialize)]
pub struct StreamBench {
    pub log: String,
    pub frames: usize,
    pub frames_per_second: f64,
    /// Median per-stage times (ms) inside the pipeline.
    pub stage_ms: std::collections::BTreeMap<String, f64>,
    pub workers: std::collections::BTreeMap<String, usize>,
    /// 1 / max(stage time / workers): what perfect overlap would give.
    pub bound_frames_per_second: f64,
    pub share_of_bound: f64,
    /// 1 / sum of stage times: no overlap at all.
    pub serial_frames_per_second: f64,
}

pub(super) fn bench_stream(spec: Arc<EncoderSpec>, opts: Options, words: usize) -> Result<StreamBench> {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let log_path = repo.join("sample_logs/query.mcap");
    let log = source::McapLog::open(&log_path, &Selection { every: 1, ..Default::default() })?;
    // A codebook from the first frames' features, then the whole log through the
    // pipeline, matched in blocks against a database of the reference log's size.
    let mut rows = Vec::new();
    let pb = indicatif::ProgressBar::hidden();
    pipeline::run(
        &log,
        &|i| i < 8,
        spec.clone(),
        Product::Rows,
        opts,
        &pb,
        |it| {
            rows.extend(it.rows.chunks(spec.dim).filter(|r| r.iter().any(|&v| v != 0.0)).flatten().copied());
            Ok(())
        },
        &mut |_| {},
    )?;
    let n = rows.len() / spec.dim;
    let step = (n / words).max(1);
    let centers: Vec<f32> =
        (0..words).flat_map(|i| rows[(i * step % n) * spec.dim..((i * step % n) + 1) * spec.dim].to_vec()).collect();
    let cb = Arc::new(Codebook::new(words, spec.dim, centers, String::new()));
    let db = random_database(200, cb.descriptor_len(), 3);
    let mut times: Vec<pipeline::FrameTimes> = Vec::new();
    let mut block = Vec::new();
    let mut scores = Vec::new();
    let mut match_ms = Vec::new();
    let stats = pipeline::run(
        &log,
        &|_| true,
        spec.clone(),
        Product::Descriptor(cb),
        opts,
        &pb,
        |it| {
            times.push(it.times);
            block.extend_from_slice(&it.descriptor);
            if block.len() == 32 * db.dim {
                let t = Instant::now();
                matcher::score_many(&db, &block, &mut scores);
                match_ms.push(t.elapsed().as_secs_f64() * 1e3 / 32.0);
                block.clear();
            }
            Ok(())
        },
        &mut |_| {},
    )?;
    let med = |f: &dyn Fn(&pipeline::FrameTimes) -> f64| crate::sink::median(&times.iter().map(f).collect::<Vec<_>>());
    let mut stage_ms = std::collections::BTreeMap::new();
    stage_ms.insert("decode".to_string(), med(&|t| t.decode));
    stage_ms.insert("cnn".to_string(), med(&|t| t.cnn));
    stage_ms.insert("regions".to_string(), med(&|t| t.regions));
    stage_ms.insert("vlad".to_string(), med(&|t| t.vlad));
    stage_ms.insert("match".to_string(), crate::sink::median(&match_ms));
    let mut workers = std::collections::BTreeMap::new();
    workers.insert("decode".to_string(), opts.decoders);
    workers.insert("cnn".to_string(), opts.cnn);
    workers.insert("regions".to_string(), opts.regions);
    workers.insert("vlad".to_string(), opts.vlad);
    workers.insert("match".to_string(), 1);
    let slowest = stage_ms.iter().map(|(k, v)| v / workers[k] as f64).fold(0.0, f64::max);
    let fps = stats.frames as f64 / stats.wall_s;
    let bound = 1e3 / slowest;
    Ok(StreamBench {
        log: log_path.display().to_string(),
        frames: stats.frames,
        frames_per_second: fps,
        serial_frames_per_second: 1e3 / stage_ms.values().sum::<f64>(),
        stage_ms,
        workers,
        bound_frames_per_second: bound,
        share_of_bound: fps / bound,
    })
}
