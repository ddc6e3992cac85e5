//! Command-line arguments: one args struct per command.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use crate::overrides::Overrides;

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

#[derive(Debug, Args)]
pub struct RunArgs {
    /// The pipeline file (TOML); relative paths in it are relative to the file.
    pub pipeline: PathBuf,
    #[command(flatten)]
    pub overrides: Overrides,
    /// Print the summary as JSON on stdout instead of the report.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Args)]
pub struct IndexArgs {
    /// The pipeline file (its model, layers, regions and codebook settings are used).
    pub pipeline: PathBuf,
    #[command(flatten)]
    pub overrides: Overrides,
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
    pub overrides: Overrides,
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
    pub overrides: Overrides,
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
