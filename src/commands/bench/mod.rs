//! `camal bench`: the paper's Table II on this machine. Per-stage medians (with min and
//! max) after warm-up, the machine's SGEMM peak and the CNN's share of it, matching
//! per reference pair (single and batched), retrieval time for growing databases, the
//! battery figure, end-to-end streaming throughput, and peak memory.
//!
//! `machine` probes the machine, `model` measures one network configuration, `stream`
//! the whole pipeline, and `report` lays the figures out; what they share (the sample
//! statistics, the timer, the random databases) is here.

mod frames;
mod input;
mod large;
mod machine;
mod model;
mod report;
mod sequence;
mod stream;

use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use crate::cli::BenchArgs;
use crate::cnn::{zoo, Model, Network};
use crate::database::Database;
use crate::encoder::EncoderNetwork;
use crate::encoder::LayerSetting;
use crate::error::Result;
use crate::pipeline::{CnnMode, Options};
use machine::{cpu_model, read_bandwidth, sgemm_gflops};
use model::{bench_model, sample_frames, Setup};
use stream::bench_stream;

pub(crate) use frames::FrameBench;
pub(crate) use large::LargeMapBench;
pub(crate) use machine::peak_rss_mib;
pub(crate) use model::ModelBench;
pub(crate) use report::table;
pub(crate) use sequence::SequenceBench;
pub(crate) use stream::{StreamBench, VersusSample};

/// Median, min and max of a sample, in milliseconds.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub(crate) struct Stat {
    pub median: f64,
    pub min: f64,
    pub max: f64,
}

impl Stat {
    fn of(v: &[f64]) -> Stat {
        if v.is_empty() {
            return Stat::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        Stat { median: crate::timing::median(&s), min: s[0], max: s[s.len() - 1] }
    }
}

fn time_ms(mut f: impl FnMut(), warm: usize, n: usize) -> Stat {
    for _ in 0..warm {
        f();
    }
    let v: Vec<f64> = (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    Stat::of(&v)
}

/// A cheap deterministic generator for large random test data.
struct SplitMix(u64);

impl SplitMix {
    fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    }
}

fn random_database(r: usize, dim: usize, seed: u64) -> Database {
    let mut g = SplitMix(seed);
    let mut db = Database::new(dim, String::new(), String::new());
    let mut d = vec![0.0f32; dim];
    for i in 0..r {
        d.iter_mut().for_each(|v| *v = g.next_f32());
        let n = crate::simd::dot(&d, &d).sqrt();
        d.iter_mut().for_each(|v| *v /= n);
        db.push(&d, i as i64, i as i64, "");
    }
    db
}

/// Everything `camal bench` measures.
#[derive(Debug, Serialize)]
pub(crate) struct Bench {
    pub cpu: String,
    pub cores: usize,
    /// Which of camal's own kernels ran ([`crate::cpu::kernels`]).
    pub kernels: String,
    pub sgemm_gflops: f64,
    pub sgemm_gflops_one_thread: f64,
    /// Read bandwidth of one pass over a buffer larger than the caches, all cores.
    pub memory_read_gb_s: f64,
    pub models: Vec<ModelBench>,
    /// Decoding and resizing the log's frames.
    pub frame_costs: FrameBench,
    /// The streaming pipeline in each CNN mode, throughput first.
    pub stream: Vec<StreamBench>,
    /// `--log` streamed in turns with the sample drive (when it is another log).
    pub versus_sample: Option<VersusSample>,
    /// The sequence stage (M_s) at R = 1622 and R = 100,000.
    pub sequence: Vec<SequenceBench>,
    /// Synthetic large maps (`--large-map`), one entry per size.
    pub large_map: Vec<LargeMapBench>,
    /// The query stream against each large map: index, sequence stage, answers.
    pub end_to_end: Vec<large::EndToEnd>,
    pub peak_rss_mib: f64,
}

fn same_file(a: &std::path::Path, b: &std::path::Path) -> bool {
    matches!((std::fs::canonicalize(a), std::fs::canonicalize(b)), (Ok(x), Ok(y)) if x == y)
}

/// Runs the command.
pub fn run(args: &BenchArgs) -> Result<()> {
    if args.core_round_trip {
        let trip = machine::core_round_trip_ns();
        match (args.json, trip) {
            (true, _) => println!("{}", serde_json::json!({ "core_round_trip_ns": trip })),
            (false, Some(t)) => println!("a cache line's round trip between two cores: {t:.0} ns"),
            (false, None) => println!("one CPU: no round trip between cores"),
        }
        return Ok(());
    }
    let cores = crate::pipeline::cores();
    let quick = args.quick;
    let input = input::BenchInput::find(args.log.as_deref())?;
    // Loaded first so that a bad --map-from fails before minutes of other sections.
    let seeds = if args.large_map { Some(large::Seeds::load(&args.map_from)?) } else { None };
    eprintln!("measuring SGEMM peak ...");
    let peak = sgemm_gflops(2048, cores);
    let peak1 = sgemm_gflops(1024, 1);
    // The size of the largest benchmark database: far beyond the caches.
    let bandwidth = read_bandwidth(256 << 20);

    let mut models = Vec::new();
    let layers = |names: &[&str], scale: f32| -> Vec<LayerSetting> {
        names.iter().map(|n| LayerSetting { name: n.to_string(), scale }).collect()
    };
    eprintln!("default model ...");
    let model = Model::embedded()?;
    let spec = Arc::new(EncoderNetwork::new(&model, &layers(&["b9.dw", "b10.dw"], 30.0), 300, None)?);
    // Decoded as the pipeline decodes them: camera-size frames reduced for the input.
    let fit = crate::source::Fit { width: spec.input.width, height: spec.input.height };
    let frames = sample_frames(&input.path, args.frames.max(4), fit)?;
    let setup = Setup { frames: &frames, words: 128, peak, bandwidth, quick };
    eprintln!("decoding the log's frames ...");
    let frame_costs = frames::bench_frames(&input.path, &spec.input, quick)?;
    models.push(bench_model("camal default (EfficientNet-Lite0 b9.dw + b10.dw)", spec.clone(), &setup)?);

    eprintln!("HybridNet architecture ...");
    let hn = zoo::hybridnet();
    let net =
        Network::build(&hn, &mut zoo::RandomWeights::new(&hn, zoo::BENCH_SEED), 227, 227, &["conv4".to_string()])?;
    let hspec = Arc::new(EncoderNetwork::from_network(
        net,
        hn.input.clone(),
        &layers(&["conv3", "conv4"], 1.0),
        300,
        "random".into(),
    )?);
    models.push(bench_model("camal HybridNet architecture (random weights) conv3 + conv4", hspec, &setup)?);

    let mut stream = Vec::new();
    if !args.no_stream {
        // Both CNN modes on the same log, one after the other: frames per second with
        // one frame per core (the default) and with every core on each frame.
        for mode in [CnnMode::Throughput, CnnMode::Latency] {
            eprintln!("streaming pipeline ({mode:?}) ...");
            stream.push(bench_stream(&input.path, spec.clone(), mode, Options::new(mode, [0; 5], false), 128)?);
        }
    }
    // A log of the user's own against the sample drive, in turns: its frames/s as a
    // share of the sample's, which these noisy shared machines keep where they do not
    // keep the frames/s themselves.
    let mut versus_sample = None;
    if let (Some(log), false) = (&args.log, args.no_stream) {
        let sample = input::BenchInput::find(None)?;
        if !sample.is_generated() && !same_file(log, &sample.path) {
            eprintln!("the log against the sample drive, in turns ...");
            versus_sample = Some(stream::versus_sample(log, &sample.path, spec.clone(), if quick { 3 } else { 5 })?);
        }
    }
    eprintln!("sequence stage ...");
    let (m_m, t_e) = (models[0].m_m_single.median, models[0].t_e.median);
    let sequence = [1622, 100_000].iter().map(|&r| sequence::bench_sequence(r, m_m, t_e, quick)).collect();
    let large_map = match &seeds {
        Some(s) => large::bench_large_maps(s, args.large)?,
        None => Vec::new(),
    };
    let bench = Bench {
        cpu: cpu_model(),
        cores,
        kernels: crate::cpu::kernels().to_string(),
        sgemm_gflops: peak,
        sgemm_gflops_one_thread: peak1,
        memory_read_gb_s: bandwidth,
        models,
        frame_costs,
        stream,
        versus_sample,
        sequence,
        end_to_end: large_map.iter().flat_map(|m| m.end_to_end.iter().cloned()).collect(),
        large_map,
        peak_rss_mib: peak_rss_mib(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&bench).unwrap_or_default());
    } else {
        print!("{}{}", table(&bench), large::table(&bench.large_map));
    }
    Ok(())
}
