//! `camal bench`: the paper's Table II on this machine. Per-stage medians (with min and
//! max) after warm-up, the machine's SGEMM peak and the CNN's share of it, matching
//! per reference pair (single and batched), retrieval time for growing databases, the
//! battery figure, end-to-end streaming throughput, and peak memory.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use crate::cli::BenchArgs;
use crate::cnn::{zoo, Model, Network};
use crate::config::LayerSetting;
use crate::database::{Database, Storage};
use crate::encoder::{EncodeTimes, Encoder, EncoderSpec};
use crate::error::{Error, Result};
use crate::matcher;
use crate::pipeline::{self, Options, Product};
use crate::source::{self, Frame, FrameSource, Selection};
use crate::vlad::Codebook;

/// Median, min and max of a sample, in milliseconds.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct Stat {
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
        Stat { median: crate::sink::median(&s), min: s[0], max: s[s.len() - 1] }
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

/// Process CPU time (user + system) in seconds, from /proc (0 where unavailable).
fn cpu_seconds() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else { return 0.0 };
    // Fields after the command name (which may hold spaces) start after ')'.
    let rest = s.rsplit_once(')').map(|r| r.1).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = 100.0; // USER_HZ on Linux
    let get = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (get(11) + get(12)) / ticks
}

/// Peak resident memory of this process in MiB (VmHWM).
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(0.0)
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// SGEMM throughput in GFLOP/s on n x n matrices with the crate's kernel: the best
/// of several runs (a peak is what the machine can do, and on a shared machine the
/// least disturbed run shows it).
fn sgemm_gflops(n: usize, threads: usize) -> f64 {
    let a: Vec<f32> = (0..n * n).map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.01).collect();
    let b = a.clone();
    let mut c = vec![0.0f32; n * n];
    let s = time_ms(|| crate::cnn::ops::sgemm(n, n, n, &a, &b, &mut c, threads), 1, 9);
    2.0 * (n * n * n) as f64 / (s.min * 1e6)
}

/// Read bandwidth (GB/s) of a pass over `bytes`, split over all threads: the best of
/// several passes.
fn read_bandwidth(bytes: usize) -> f64 {
    let v = vec![1u64; bytes / 8];
    let s = time_ms(
        || {
            use rayon::prelude::*;
            let sum: u64 = v.par_chunks(1 << 16).map(|c| c.iter().fold(0u64, |a, &b| a.wrapping_add(b))).sum();
            std::hint::black_box(sum);
        },
        1,
        7,
    );
    bytes as f64 / (s.min * 1e6)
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

/// The figures of one network configuration.
#[derive(Debug, Serialize)]
pub struct ModelBench {
    pub name: String,
    pub input: String,
    pub layers: Vec<String>,
    pub n: usize,
    pub words: usize,
    pub cnn_gflop: f64,
    pub m_f: Stat,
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

/// Everything `camal bench` measures.
#[derive(Debug, Serialize)]
pub struct Bench {
    pub cpu: String,
    pub cores: usize,
    pub sgemm_gflops: f64,
    pub sgemm_gflops_one_thread: f64,
    /// Read bandwidth of one pass over a buffer larger than the caches, all cores.
    pub memory_read_gb_s: f64,
    pub models: Vec<ModelBench>,
    pub stream: Option<StreamBench>,
    pub peak_rss_mib: f64,
}

fn sample_frames(count: usize) -> Result<Vec<Frame>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query");
    let folder = source::ImageFolder::open(&dir)?;
    let mut frames = Vec::new();
    folder.stream(&|i| i % 3 == 0, &mut |raw| {
        let mut f = Frame::default();
        if source::decode(&raw, &mut f).is_ok() {
            frames.push(f);
        }
        frames.len() < count
    })?;
    if frames.is_empty() {
        return Err(Error::Invalid(format!("{}: no frames to benchmark on", dir.display())));
    }
    Ok(frames)
}

/// What every model's measurement shares: the frames, the codebook size, and the
/// machine figures its shares are taken of.
struct Setup<'a> {
    frames: &'a [Frame],
    words: usize,
    /// SGEMM peak, GFLOP/s.
    peak: f64,
    /// Read bandwidth, GB/s.
    bandwidth: f64,
    quick: bool,
}

fn bench_model(name: &str, spec: Arc<EncoderSpec>, setup: &Setup) -> Result<ModelBench> {
    let Setup { frames, words, peak, bandwidth, quick } = *setup;
    let mut enc = Encoder::new(spec.clone());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    enc.set_threads(cores);
    // Codebook: words drawn from real regional features of other frames (k-means
    // quality does not change the cost of encoding).
    let mut t = EncodeTimes::default();
    let mut pool = Vec::new();
    for f in frames.iter().rev().take(8) {
        enc.regions(&f.rgb, f.width, f.height, &mut t);
        pool.extend(enc.rows().chunks(spec.dim).filter(|r| r.iter().any(|&v| v != 0.0)).flat_map(|r| r.to_vec()));
    }
    let rows = pool.len() / spec.dim;
    if rows < words {
        return Err(Error::Invalid(format!("{name}: only {rows} regional features for {words} words")));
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

fn bench_stream(spec: Arc<EncoderSpec>, opts: Options, words: usize) -> Result<StreamBench> {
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

/// Runs the command.
pub fn run(args: &BenchArgs) -> Result<()> {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let quick = args.quick;
    eprintln!("measuring SGEMM peak ...");
    let peak = sgemm_gflops(2048, cores);
    let peak1 = sgemm_gflops(1024, 1);
    // The size of the largest benchmark database: far beyond the caches.
    let bandwidth = read_bandwidth(256 << 20);
    let frames = sample_frames(args.frames.max(4))?;

    let mut models = Vec::new();
    let layers = |names: &[&str], scale: f32| -> Vec<LayerSetting> {
        names.iter().map(|n| LayerSetting { name: n.to_string(), scale }).collect()
    };
    eprintln!("default model ...");
    let model = Model::embedded()?;
    let spec = Arc::new(EncoderSpec::new(&model, &layers(&["b9.dw", "b10.dw"], 30.0), 300, None)?);
    let setup = Setup { frames: &frames, words: 128, peak, bandwidth, quick };
    models.push(bench_model("camal default (EfficientNet-Lite0 b9.dw + b10.dw)", spec.clone(), &setup)?);

    eprintln!("HybridNet architecture ...");
    let hn = zoo::hybridnet();
    let net =
        Network::build(&hn, &mut zoo::RandomWeights::new(&hn, zoo::BENCH_SEED), 227, 227, &["conv4".to_string()])?;
    let hspec = Arc::new(EncoderSpec::from_network(
        net,
        hn.input.clone(),
        &layers(&["conv3", "conv4"], 1.0),
        300,
        "random".into(),
    )?);
    models.push(bench_model("camal HybridNet architecture (random weights) conv3 + conv4", hspec, &setup)?);

    let stream = if args.no_stream {
        None
    } else {
        eprintln!("streaming pipeline ...");
        // The pipeline's default split: a single-threaded CNN worker per core.
        let opts = Options { decoders: 1, cnn: cores, regions: 1, vlad: 1, cnn_threads: 1, skip_bad_frames: false };
        Some(bench_stream(spec, opts, 128)?)
    };
    let bench = Bench {
        cpu: cpu_model(),
        cores,
        sgemm_gflops: peak,
        sgemm_gflops_one_thread: peak1,
        memory_read_gb_s: bandwidth,
        models,
        stream,
        peak_rss_mib: peak_rss_mib(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&bench).unwrap_or_default());
    } else {
        print!("{}", table(&bench));
    }
    Ok(())
}

/// The report, laid out like the paper's Table II.
pub fn table(b: &Bench) -> String {
    let mut s = format!(
        "camal bench on {} ({} cores); SGEMM peak {:.0} GFLOP/s ({:.0} on one thread); memory read {:.1} GB/s\n\n",
        b.cpu, b.cores, b.sgemm_gflops, b.sgemm_gflops_one_thread, b.memory_read_gb_s
    );
    s += &format!(
        "{:<58} {:>8} {:>8} {:>8} {:>8} {:>10} {:>10} {:>8} {:>10}\n",
        "Method", "M_f ms", "M_e ms", "M_v ms", "t_e ms", "M_m ms", "M_q ms", "mAh", "desc. KB"
    );
    s += &format!(
        "{:<58} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>10.5} {:>10.2} {:>8.2} {:>10.0}\n",
        "CAMAL, paper (Xeon Gold 6134, 32 cores; float64)", 13.85, 110.0, 2.68, 126.53, 0.07, 240.07, 3.48, 393.0
    );
    for m in &b.models {
        let mq = m.m_q.iter().find(|(r, _)| *r == 1622).map(|p| p.1).unwrap_or(0.0);
        s += &format!(
            "{:<58} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>10.5} {:>10.2} {:>8.3} {:>10.0}\n",
            m.name,
            m.m_f.median,
            m.m_e.median,
            m.m_v.median,
            m.t_e.median,
            m.m_m_single.median,
            mq,
            m.battery_mah,
            m.descriptor_bytes as f64 / 1000.0
        );
    }
    s += "\nmedians; min..max in --json. M_m: one query against R = 1622; M_q = t_e + M_m * R at R = 1622;\n";
    s += "mAh = (U_e * t_e + U_m * t_m) * Q / (2.5 * 3600), t in ms, Q = 1622, U measured CPU utilisation.\n\n";
    for m in &b.models {
        s += &format!("{}:\n", m.name);
        s += &format!(
            "  CNN {:.3} GFLOP at {}: {:.1} GFLOP/s = {:.0}% of SGEMM peak; M_f {:.2} ms ({:.2}..{:.2})\n",
            m.cnn_gflop,
            m.input,
            m.cnn_gflops,
            100.0 * m.cnn_share_of_peak,
            m.m_f.median,
            m.m_f.min,
            m.m_f.max
        );
        s += &format!(
            "  regions: {:.0} per layer before selection, N = {}; M_e {:.3} ms ({:.3}..{:.3}); M_v {:.3} ms ({:.3}..{:.3})\n",
            m.regions_per_layer, m.n, m.m_e.median, m.m_e.min, m.m_e.max, m.m_v.median, m.m_v.min, m.m_v.max
        );
        s += &format!(
            "  matching: single query {:.5} ms/pair ({:.0}% of memory bandwidth at {} B/reference; i8 storage {:.5} ms/pair, {:.0}%), batched {:.6} ms/pair ({:.0} GFLOP/s = {:.0}% of peak)\n",
            m.m_m_single.median,
            100.0 * m.single_share_of_bandwidth,
            m.database_bytes_per_reference,
            m.m_m_single_i8.median,
            100.0 * m.single_i8_share_of_bandwidth,
            m.m_m_batched.median,
            m.batched_gflops,
            100.0 * m.batched_share_of_peak
        );
        let mq: Vec<String> = m.m_q.iter().map(|(r, t)| format!("R={r}: {t:.1}")).collect();
        s += &format!("  M_q ms: {}\n", mq.join(", "));
    }
    if let Some(st) = &b.stream {
        s += &format!(
            "\nstreaming {} frames of {}: {:.1} frames/s; bound by the slowest stage {:.1}/s ({:.0}%); no overlap would give {:.1}/s\n",
            st.frames,
            st.log,
            st.frames_per_second,
            st.bound_frames_per_second,
            100.0 * st.share_of_bound,
            st.serial_frames_per_second
        );
        let stages: Vec<String> =
            st.stage_ms.iter().map(|(k, v)| format!("{k} {v:.2} ms x{}", st.workers[k])).collect();
        s += &format!("  stages: {}\n", stages.join(", "));
    }
    s += &format!("\npeak resident memory {:.0} MiB\n", b.peak_rss_mib);
    s
}
