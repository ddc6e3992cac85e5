//! Command-line arguments: one args struct per command.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

/// CAMAL visual place recognition on robot drive logs: for every query frame, find the
/// reference frame taken at the same place.
#[derive(Debug, Parser)]
#[command(name = "camal", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run a pipeline file end to end: codebook, reference database, matching,
    /// evaluation, report.
    Run(RunArgs),
    /// Encode a reference traverse into a database file.
    Index(IndexArgs),
    /// Match a query traverse against a database; write matches.csv and summary.json.
    Match(MatchArgs),
    /// Train a VLAD codebook (k-means) on the regional features of a set of images.
    Vocab(VocabArgs),
    /// Describe an MCAP log: channels, schemas, encodings, counts, time range, and
    /// which channels camal can read as images, at what size. Given a database
    /// (.camaldb): its references, dimensions, bytes, and the index beside it.
    Info(InfoArgs),
    /// Recover an MCAP log cut short (a run killed by SIGKILL or a power loss leaves its
    /// results in `.results.mcap.camal-PID.tmp`): every message up to the damage, into
    /// a complete log.
    Recover(RecoverArgs),
    /// Measure every stage on this machine: the paper's Table II, the SGEMM peak and
    /// the CNN's share of it, matching, streaming throughput, memory.
    Bench(BenchArgs),
    /// Inspect models.
    #[command(subcommand)]
    Model(ModelCommand),
}

#[derive(Debug, Args)]
pub struct RecoverArgs {
    /// The damaged or cut-short log (never written).
    pub log: PathBuf,
    /// Where to write the recovered log.
    pub output: PathBuf,
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Frames to time per stage (after warm-up).
    #[arg(long, default_value_t = 40)]
    pub frames: usize,
    /// Fewer database sizes and repetitions.
    #[arg(long)]
    pub quick: bool,
    /// Skip the streaming-pipeline measurement.
    #[arg(long)]
    pub no_stream: bool,
    /// The drive to measure on (an MCAP log or an image folder); default: the sample
    /// drive of the checkout camal was built from, else generated frames.
    #[arg(long, value_name = "PATH")]
    pub log: Option<std::path::PathBuf>,
    /// Print all figures as JSON.
    #[arg(long)]
    pub json: bool,
    /// Large-map figures (bytes per reference, index build and query time, recall of
    /// the exact top-10, peak memory) at 10,000 and 100,000 references, on maps made
    /// from the descriptors of the databases given with --map-from.
    #[arg(long)]
    pub large_map: bool,
    /// Also the 1,000,000-reference map (minutes).
    #[arg(long, requires = "large_map")]
    pub large: bool,
    /// Databases (from `camal index`, projected) whose descriptors seed the large maps.
    #[arg(long, value_name = "DB", requires = "large_map")]
    pub map_from: Vec<std::path::PathBuf>,
    /// Only say where the machine has two of its cores: a cache line's round trip
    /// between them, in ns (about 75 where they share a cache; a virtual machine's host
    /// may move them apart, and a multi-threaded pass is then slower). For scripts that
    /// compare runs, such as tools/peer_bench.py.
    #[arg(long, conflicts_with_all = ["large_map", "log"])]
    pub core_round_trip: bool,
}

#[derive(Debug, Args)]
pub struct InfoArgs {
    /// The MCAP log, or a database (`.camaldb`) with the index beside it.
    pub log: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Overrides shared by the commands that read a pipeline file.
#[derive(Debug, Args, Clone, Default)]
pub struct PipelineOverrides {
    /// Reference traverse (an image folder or an MCAP log), instead of the pipeline's.
    #[arg(long, value_name = "PATH")]
    pub reference: Option<PathBuf>,
    /// Query traverse (an image folder or an MCAP log), instead of the pipeline's.
    #[arg(long, value_name = "PATH")]
    pub query: Option<PathBuf>,
    /// Ground truth CSV (`query_index,reference_indices`).
    #[arg(long, value_name = "CSV", conflicts_with = "tolerance")]
    pub ground_truth: Option<PathBuf>,
    /// Ground truth for aligned traverses: query i matches reference j when |i - j| <= T.
    #[arg(long, value_name = "T")]
    pub tolerance: Option<usize>,
    /// Output directory (created if missing).
    #[arg(long, short, value_name = "DIR")]
    pub output: Option<PathBuf>,
    /// Model: "default" (embedded), a camal model file, or a Caffe .prototxt / folder
    /// (caffemodel and mean file beside it), instead of the pipeline's.
    #[arg(long, value_name = "MODEL")]
    pub model: Option<String>,
    /// Folder the model's files are read from, instead of the pipeline's `[model] dir`
    /// (Caffe: its prototxt, weights and mean file).
    #[arg(long, value_name = "DIR")]
    pub model_dir: Option<PathBuf>,
    /// Image topic to read from MCAP logs (repeatable; default: the log's only image topic).
    #[arg(long = "topic", value_name = "TOPIC")]
    pub topics: Vec<String>,
    /// Skip frames before this many seconds from the start of the log.
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true, value_parser = seconds)]
    pub start: Option<f64>,
    /// Stop at this many seconds from the start of the log.
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true, value_parser = seconds)]
    pub end: Option<f64>,
    /// Keep every N-th frame.
    #[arg(long, value_name = "N")]
    pub every: Option<usize>,
    /// Frame time: the message's log time or its image header stamp.
    #[arg(long, value_enum, value_name = "SOURCE")]
    pub stamp: Option<StampArg>,
    /// What to do with a frame that cannot be decoded.
    #[arg(long, value_enum, value_name = "ACTION")]
    pub bad_frames: Option<crate::config::BadFrames>,
    /// How the CNN uses the cores: one frame per core (throughput, the most frames per
    /// second) or every core on each frame (latency), instead of the pipeline's
    /// `[runtime] cnn_mode`.
    #[arg(long, value_enum, value_name = "MODE")]
    pub cnn_mode: Option<crate::pipeline::CnnMode>,
    /// Copy the query log's channels and messages into results.mcap (an augmented drive log).
    #[arg(long)]
    pub copy_input: bool,
    /// Do not write results.mcap.
    #[arg(long)]
    pub no_mcap: bool,
    /// Write a Rerun recording (.rrd) of the run, laid out for review (open it with
    /// `rerun FILE.rrd`). Complete: the pipeline waits for it when it is behind.
    #[arg(long, value_name = "FILE.rrd")]
    pub rerun_save: Option<PathBuf>,
    /// Stream the run to a running Rerun viewer (default: the viewer's local address,
    /// rerun+http://127.0.0.1:9876/proxy). Never slows the pipeline: pictures go for at
    /// most 15 frames a second, scores and matches for every frame.
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = "")]
    pub rerun_connect: Option<String>,
    /// Start the `rerun` viewer found on PATH and stream the run to it (as
    /// --rerun-connect).
    #[arg(long)]
    pub rerun_spawn: bool,
    /// No Rerun recording, whatever the pipeline file says.
    #[arg(long, conflicts_with_all = ["rerun_save", "rerun_connect", "rerun_spawn"])]
    pub no_rerun: bool,
    /// Turn the pipeline's sequence stage off: every answer from its own image.
    #[arg(long)]
    pub no_sequence: bool,
    /// Frames the sequence stage may look ahead (0: causal, each answer from that frame
    /// and earlier ones only), instead of the pipeline's.
    #[arg(long, value_name = "FRAMES", conflicts_with = "no_sequence")]
    pub lag: Option<usize>,
}

/// `--stamp` values.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum StampArg {
    LogTime,
    Header,
}

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The pipeline file (TOML); relative paths in it are relative to the file.
    pub pipeline: PathBuf,
    #[command(flatten)]
    pub overrides: PipelineOverrides,
    /// Print the summary as JSON on stdout instead of the report.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct IndexArgs {
    /// The pipeline file (its model, layers, regions and codebook settings are used).
    pub pipeline: PathBuf,
    #[command(flatten)]
    pub overrides: PipelineOverrides,
    /// Database file to write (default: OUTPUT/reference.camaldb).
    #[arg(long, value_name = "FILE")]
    pub database: Option<PathBuf>,
    /// Add the reference traverse to the existing database (a new drive of the same
    /// route) without re-encoding what it holds; its frames follow the existing ones.
    #[arg(long)]
    pub append: bool,
    /// Write the map as N shards (NAME-00-of-N.camaldb, ...), each a valid database
    /// with its own index; per-query results of the shards merge to exactly the
    /// single database's.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub shards: usize,
}

#[derive(Debug, Args)]
pub struct MatchArgs {
    /// The pipeline file that built the database.
    pub pipeline: PathBuf,
    #[command(flatten)]
    pub overrides: PipelineOverrides,
    /// Database file from `camal index` (default: OUTPUT/reference.camaldb); repeat it
    /// for each shard of a map written with `camal index --shards` (answers are the
    /// same as from one database of them all).
    #[arg(long, value_name = "FILE")]
    pub database: Vec<PathBuf>,
    /// Print the summary as JSON on stdout instead of the report.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct VocabArgs {
    /// The pipeline file (model, layers, N, words and k-means settings).
    pub pipeline: PathBuf,
    #[command(flatten)]
    pub overrides: PipelineOverrides,
    /// Images to train on (default: the pipeline's reference traverse).
    #[arg(long, value_name = "DIR")]
    pub images: Option<PathBuf>,
    /// Codebook file to write.
    #[arg(long, value_name = "FILE")]
    pub codebook: PathBuf,
    /// Also learn the pipeline's projection (`[descriptor] dims`) on the same images
    /// with the new codebook, and write it here.
    #[arg(long, value_name = "FILE")]
    pub projection: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// List a model's layers with output shapes, parameters and FLOPs.
    Inspect(InspectArgs),
    /// Write the HybridNet architecture with the seeded random weights `camal bench`
    /// times, as a camal model file (for the peer benchmark, tools/peer_bench.py, or
    /// `--model`).
    ExportBench(ExportBenchArgs),
}

#[derive(Debug, Args)]
pub struct ExportBenchArgs {
    /// Output model file (.safetensors).
    pub output: PathBuf,
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// "default" (the embedded model), a camal model file, or a Caffe .prototxt (the
    /// architecture; with zero weights unless a .caffemodel is beside it), .caffemodel
    /// or folder.
    #[arg(default_value = "default")]
    pub model: String,
    /// The Caffe network definition of a .caffemodel (default: the deploy.prototxt beside it).
    #[arg(long, value_name = "PROTOTXT")]
    pub prototxt: Option<PathBuf>,
    /// Input size HxW (default: the model's own), e.g. 224x224.
    #[arg(long, value_name = "HxW")]
    pub input_size: Option<String>,
    /// Mark the layers this pipeline file uses.
    #[arg(long, value_name = "TOML")]
    pub pipeline: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

impl PipelineOverrides {
    /// Converts to the library's override set.
    pub fn to_config(&self) -> crate::config::Overrides {
        crate::config::Overrides {
            reference: self.reference.clone(),
            query: self.query.clone(),
            ground_truth: self.ground_truth.clone(),
            tolerance: self.tolerance,
            output: self.output.clone(),
            model: self.model.clone(),
            model_dir: self.model_dir.clone(),
            topics: self.topics.clone(),
            start: self.start,
            end: self.end,
            every: self.every,
            stamp: self.stamp.map(|s| match s {
                StampArg::LogTime => crate::source::StampSource::LogTime,
                StampArg::Header => crate::source::StampSource::Header,
            }),
            bad_frames: self.bad_frames,
            cnn_mode: self.cnn_mode,
            copy_input: self.copy_input,
            no_mcap: self.no_mcap,
            rerun_save: self.rerun_save.clone(),
            rerun_connect: self.rerun_connect.clone(),
            rerun_spawn: self.rerun_spawn,
            no_rerun: self.no_rerun,
            no_sequence: self.no_sequence,
            lag: self.lag,
        }
    }
}

/// A time in seconds from the start of a log: finite and not negative.
fn seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("{s:?} is not a number of seconds"))?;
    if !v.is_finite() || v < 0.0 {
        return Err(format!("{s} is not a time from the start of the log (a finite number of seconds, 0 or more)"));
    }
    Ok(v)
}
