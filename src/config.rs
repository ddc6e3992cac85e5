//! Pipeline files: the declarative TOML that `camal run` executes.
//!
//! Raw file contents ([`PipelineFile`]) are kept apart from the resolved [`PipelineSettings`]
//! (paths relative to the file resolved, values checked); the command line's overrides
//! are applied to it by [`crate::overrides`].

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::cnn::caffe::CaffeFiles;
use crate::cnn::model::ModelRef;
use crate::encoder::LayerSetting;
use crate::error::{Error, Result};
use crate::eval::GroundTruth;
use crate::pipeline::{CnnMode, Options};
use crate::positions::{PoseInput, PosesSettings};
use crate::sequence::SequenceParams;
use crate::sink::RerunTarget;
use crate::source::{Selection, StampSource};

/// Most regions per layer a pipeline may ask for (a 224 x 224 input's mid layers hold
/// tens of thousands at most).
const MAX_REGIONS: usize = 100_000;
/// Most codebook words (the descriptor is words x channels floats).
const MAX_WORDS: usize = 4096;

/// A pipeline file as written.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PipelineFile {
    #[serde(default)]
    pub input: InputSection,
    #[serde(default)]
    pub model: ModelSection,
    #[serde(default)]
    pub layers: Vec<LayerSetting>,
    #[serde(default)]
    pub regions: RegionsSection,
    #[serde(default)]
    pub vlad: VladSection,
    #[serde(default)]
    pub descriptor: DescriptorSection,
    /// An approximate nearest-neighbour index for large maps (absent: exact search).
    pub index: Option<IndexSection>,
    #[serde(default)]
    pub ground_truth: GroundTruthSection,
    #[serde(default, rename = "match")]
    pub matching: MatchSection,
    #[serde(default)]
    pub output: OutputSection,
    #[serde(default)]
    pub runtime: RuntimeSection,
    #[serde(default)]
    pub rerun: RerunSection,
    /// The sequence stage (absent: off, every answer from its own image).
    pub sequence: Option<SequenceParams>,
    /// Where the robot was: position topics or CSVs of the traverses.
    pub poses: Option<PosesSection>,
}

/// `[poses]`: the traverses' positions (GNSS fixes or poses), for ground truth by
/// distance and errors in metres.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PosesSection {
    /// A topic both logs carry (`/gnss`).
    pub topic: Option<String>,
    pub reference_topic: Option<String>,
    pub query_topic: Option<String>,
    /// A CSV of positions for both traverses (relative to the pipeline file).
    pub file: Option<PathBuf>,
    pub reference_file: Option<PathBuf>,
    pub query_file: Option<PathBuf>,
    /// A frame with no fix within this many seconds on either side has no position.
    pub max_gap_s: Option<f64>,
    /// "any": accept local poses whose frame ids differ between the logs.
    pub frame: Option<String>,
}

impl PosesSection {
    /// The resolved settings (CSV paths relative to `rel`'s base).
    fn resolve(&self, rel: &dyn Fn(&PathBuf) -> PathBuf) -> std::result::Result<PosesSettings, String> {
        // A traverse's own key wins over the shared one.
        let side =
            |which: &str, topic: &Option<String>, file: &Option<PathBuf>| -> std::result::Result<PoseInput, String> {
                let pick = |topic: &Option<String>, file: &Option<PathBuf>, keys: &str| match (topic, file) {
                    (Some(_), Some(_)) => Err(format!("[poses] sets both {keys}; keep one")),
                    (Some(t), None) => Ok(Some(PoseInput::Topic(t.clone()))),
                    (None, Some(f)) => Ok(Some(PoseInput::Csv(rel(f)))),
                    (None, None) => Ok(None),
                };
                let own = pick(topic, file, &format!("{which}_topic and {which}_file"))?;
                match own.or(pick(&self.topic, &self.file, "topic and file")?) {
                    Some(input) => Ok(input),
                    None => Err(format!(
                    "[poses] says nothing of the {which}'s positions: set topic or {which}_topic (a log's), or file \
                     or {which}_file (a CSV)"
                )),
                }
            };
        let max_gap_s = self.max_gap_s.unwrap_or(crate::positions::MAX_GAP_S);
        if !(max_gap_s.is_finite() && max_gap_s > 0.0) {
            return Err(format!("[poses] max_gap_s must be a positive number of seconds, got {max_gap_s}"));
        }
        let any_frame = match self.frame.as_deref() {
            None => false,
            Some("any") => true,
            Some(other) => return Err(format!("[poses] frame must be \"any\" (or absent), got {other:?}")),
        };
        Ok(PosesSettings {
            reference: side("reference", &self.reference_topic, &self.reference_file)?,
            query: side("query", &self.query_topic, &self.query_file)?,
            max_gap_s,
            any_frame,
        })
    }
}

/// Rerun recording of the run, for review in the viewer.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RerunSection {
    /// Write an `.rrd` recording here (relative to the pipeline file).
    pub save: Option<PathBuf>,
    /// Stream to a running viewer at this gRPC URL ("" for the viewer's local default).
    pub connect: Option<String>,
    /// Start the `rerun` viewer found on PATH and stream to it.
    #[serde(default)]
    pub spawn: bool,
}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct InputSection {
    /// An image folder or an MCAP log.
    pub reference: Option<PathBuf>,
    pub query: Option<PathBuf>,
    /// Image topics to read from MCAP logs (default: the log's only image topic).
    #[serde(default)]
    pub topics: Vec<String>,
    /// Seconds from the start of the log.
    pub start: Option<f64>,
    pub end: Option<f64>,
    /// Keep every N-th frame.
    pub every: Option<usize>,
    /// "log_time" (default) or "header".
    pub stamp: Option<StampSource>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// "default" (the embedded model) or a path to a camal model file.
    #[serde(default = "default_model")]
    pub path: String,
    /// Input size `[height, width]`; the model's own when absent.
    pub input_size: Option<[usize; 2]>,
    /// Caffe models: the folder holding `prototxt`, `weights` and `mean` (relative to
    /// the pipeline file; default: the pipeline file's folder). `--model-dir` overrides it.
    pub dir: Option<PathBuf>,
    /// Caffe network definition, relative to `dir` (default "deploy.prototxt").
    pub prototxt: Option<PathBuf>,
    /// Caffe weights (`.caffemodel`), relative to `dir`.
    pub weights: Option<PathBuf>,
    /// Caffe input mean: a `.npy` or `.binaryproto` file relative to `dir` (its
    /// per-channel mean), or `[B, G, R]` values in 0..255.
    pub mean: Option<crate::cnn::caffe::Mean>,
}

impl Default for ModelSection {
    fn default() -> Self {
        ModelSection { path: default_model(), input_size: None, dir: None, prototxt: None, weights: None, mean: None }
    }
}

impl ModelSection {
    /// The model to load and the folder its relative paths start at: the Caffe keys
    /// (from `dir`), or `path` (from the pipeline's folder).
    fn resolve(&self, base: &Path) -> std::result::Result<(ModelRef, PathBuf), String> {
        let caffe = self.dir.is_some() || self.prototxt.is_some() || self.weights.is_some() || self.mean.is_some();
        if !caffe {
            return Ok((ModelRef::Named(self.path.clone()), base.to_path_buf()));
        }
        if self.path != default_model() {
            return Err(
                "[model] names two models: path, and the Caffe keys dir / prototxt / weights / mean; keep one".into()
            );
        }
        let weights = self.weights.clone().ok_or(
            "[model] weights is missing: name the Caffe .caffemodel (relative to [model] dir), e.g. weights = \"HybridNet.caffemodel\"",
        )?;
        let mean = self.mean.clone().ok_or(
            "[model] mean is missing: a .npy or .binaryproto mean file (relative to [model] dir), or [B, G, R] values",
        )?;
        let dir = match &self.dir {
            Some(d) if d.is_absolute() => d.clone(),
            Some(d) => base.join(d),
            None => base.to_path_buf(),
        };
        let prototxt = self.prototxt.clone().unwrap_or_else(|| PathBuf::from("deploy.prototxt"));
        Ok((ModelRef::Caffe(CaffeFiles { prototxt, weights: Some(weights), mean: Some(mean) }), dir))
    }
}

fn default_model() -> String {
    crate::cnn::model::DEFAULT_MODEL_NAME.to_string()
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionsSection {
    /// Regions kept per layer.
    #[serde(default = "default_n")]
    pub n: usize,
}

impl Default for RegionsSection {
    fn default() -> Self {
        RegionsSection { n: default_n() }
    }
}

fn default_n() -> usize {
    300
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VladSection {
    #[serde(default = "default_words")]
    pub words: usize,
    /// "train" (on the reference traverse, cached in the output directory) or a
    /// codebook file.
    #[serde(default = "default_codebook")]
    pub codebook: String,
    #[serde(default = "default_iterations")]
    pub iterations: usize,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// At most this many reference frames feed k-means (evenly spaced).
    #[serde(default = "default_train_frames")]
    pub train_frames: usize,
    /// At most this many regional rows feed k-means (a seeded sample).
    #[serde(default = "default_train_rows")]
    pub train_rows: usize,
}

impl Default for VladSection {
    fn default() -> Self {
        VladSection {
            words: default_words(),
            codebook: default_codebook(),
            iterations: default_iterations(),
            seed: default_seed(),
            train_frames: default_train_frames(),
            train_rows: default_train_rows(),
        }
    }
}

fn default_words() -> usize {
    128
}
fn default_codebook() -> String {
    "train".into()
}
fn default_iterations() -> usize {
    50
}
fn default_seed() -> u64 {
    7
}
fn default_train_frames() -> usize {
    400
}
fn default_train_rows() -> usize {
    120_000
}

/// The descriptor a map stores: the full VLAD, or a whitened projection of it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DescriptorSection {
    /// Dimensions after projection (PCA with whitening), or "full" for the VLAD itself.
    #[serde(default)]
    pub dims: Dims,
    /// "train" (on the reference traverse, cached in the output directory like the
    /// codebook) or a projection file.
    #[serde(default = "default_codebook")]
    pub projection: String,
    /// At most this many reference frames (evenly spaced) teach the projection.
    #[serde(default = "default_projection_frames")]
    pub train_frames: usize,
    /// Whitening exponent: components are divided by their variance to this power
    /// (0.5: full whitening; 0: plain PCA).
    #[serde(default = "default_whitening")]
    pub whitening: f64,
}

fn default_whitening() -> f64 {
    crate::projection::WHITENING
}

impl Default for DescriptorSection {
    fn default() -> Self {
        DescriptorSection {
            dims: Dims::Full,
            projection: default_codebook(),
            train_frames: default_projection_frames(),
            whitening: default_whitening(),
        }
    }
}

fn default_projection_frames() -> usize {
    2048
}

/// `dims = 512` or `dims = "full"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Dims {
    #[default]
    Full,
    Projected(usize),
}

impl<'de> Deserialize<'de> for Dims {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Dims, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(i64),
            Text(String),
            Other(toml::Value),
        }
        let bad = |what: String| {
            serde::de::Error::custom(format!("dims must be a number of dimensions (1 or more) or \"full\", not {what}"))
        };
        match Raw::deserialize(d)? {
            Raw::Number(n) if n >= 0 => Ok(Dims::Projected(n as usize)),
            Raw::Text(s) if s == "full" => Ok(Dims::Full),
            Raw::Number(n) => Err(bad(n.to_string())),
            Raw::Text(s) => Err(bad(format!("{s:?}"))),
            Raw::Other(v) => Err(bad(v.to_string())),
        }
    }
}

/// `[index]`: an IVF-PQ index built by `camal index` beside the database.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexSection {
    /// Coarse lists (0: about 4 sqrt(references)).
    #[serde(default)]
    pub lists: usize,
    /// Bytes of product-quantised code per reference (the dims must divide by it).
    #[serde(default = "default_pq_bytes")]
    pub pq_bytes: usize,
    /// Lists searched per query: more is more recall and more time.
    #[serde(default = "default_nprobe")]
    pub nprobe: usize,
    /// Candidates re-ranked exactly from the stored descriptors.
    #[serde(default = "default_candidates")]
    pub candidates: usize,
}

// The defaults are the index's own, written once there.
fn default_pq_bytes() -> usize {
    crate::index::IndexParams::default().pq_bytes
}
fn default_nprobe() -> usize {
    crate::index::SearchParams::default().nprobe
}
fn default_candidates() -> usize {
    crate::index::SearchParams::default().candidates
}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct GroundTruthSection {
    /// Aligned traverses: query i matches reference j when |i - j| <= tolerance.
    pub tolerance: Option<usize>,
    /// A CSV `query_index,reference_indices`.
    pub file: Option<PathBuf>,
    /// From positions ([poses]): a query is right when its answer was taken within this
    /// many metres of it.
    pub radius_m: Option<f64>,
    /// With `radius_m`: and its heading within this many degrees (40: the MSLS rule).
    pub max_yaw_deg: Option<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MatchSection {
    #[serde(default = "default_k")]
    pub top_k: usize,
    /// How the reference descriptors are held while matching: "f16" (default) or
    /// "i8" (half the memory and the single-query time; scores within about 1e-4).
    #[serde(default)]
    pub storage: crate::database::Storage,
}

impl Default for MatchSection {
    fn default() -> Self {
        MatchSection { top_k: default_k(), storage: Default::default() }
    }
}

fn default_k() -> usize {
    10
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSection {
    pub dir: Option<PathBuf>,
    /// Write `results.mcap` (matches, timing, attention heatmaps).
    #[serde(default = "yes")]
    pub mcap: bool,
    /// Attention heatmaps in the MCAP output.
    #[serde(default = "yes")]
    pub attention: bool,
    /// Copy the query log's messages into the MCAP output.
    #[serde(default)]
    pub copy_input: bool,
}

impl Default for OutputSection {
    fn default() -> Self {
        OutputSection { dir: None, mcap: true, attention: true, copy_input: false }
    }
}

fn yes() -> bool {
    true
}

/// What to do with a single frame that cannot be decoded.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum BadFrames {
    /// Stop with an error naming the frame (outputs so far are finalised).
    #[default]
    Fail,
    /// Warn, count it, and go on.
    Skip,
}

#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct RuntimeSection {
    /// Workers per stage (0: automatic: decoders and CNN workers one per core, the
    /// others 1).
    #[serde(default)]
    pub decoders: usize,
    #[serde(default)]
    pub cnn: usize,
    #[serde(default)]
    pub regions: usize,
    #[serde(default)]
    pub vlad: usize,
    /// Threads inside each CNN worker (0: cores / CNN workers).
    #[serde(default)]
    pub cnn_threads: usize,
    /// Frames per second (one frame per core) or one frame's latency (all cores on each
    /// frame); `cnn` and `cnn_threads`, when set, override what the mode gives.
    #[serde(default)]
    pub cnn_mode: CnnMode,
    #[serde(default)]
    pub bad_frames: BadFrames,
}

impl std::str::FromStr for BadFrames {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "fail" => Ok(BadFrames::Fail),
            "skip" => Ok(BadFrames::Skip),
            _ => Err(format!("{s:?} is not \"fail\" or \"skip\"")),
        }
    }
}

/// A resolved, checked pipeline.
#[derive(Debug, Clone)]
pub struct PipelineSettings {
    /// The file it came from (for messages), or a placeholder.
    pub source: PathBuf,
    pub reference: Option<PathBuf>,
    pub query: Option<PathBuf>,
    pub model: ModelRef,
    /// Directory model paths are relative to.
    pub base: PathBuf,
    pub input_size: Option<[usize; 2]>,
    pub layers: Vec<LayerSetting>,
    pub n: usize,
    pub vlad: VladSection,
    /// Resolved codebook path when not "train".
    pub codebook: Option<PathBuf>,
    /// Projected dimensions (None: the full VLAD).
    pub dims: Option<usize>,
    /// Resolved projection path when not "train".
    pub projection: Option<PathBuf>,
    pub projection_frames: usize,
    pub whitening: f64,
    pub index: Option<IndexSection>,
    pub ground_truth: Option<GroundTruthSpec>,
    pub top_k: usize,
    /// In-memory precision of the database while matching.
    pub storage: crate::database::Storage,
    pub output: PathBuf,
    pub selection: Selection,
    pub runtime: Options,
    /// `[runtime] cnn_mode` and the workers the file sets (0: automatic), from which
    /// `runtime` follows.
    pub cnn_mode: CnnMode,
    pub workers: [usize; 5],
    pub write_mcap: bool,
    pub attention: bool,
    pub copy_input: bool,
    /// Rerun sinks (none: no recording).
    pub rerun: Vec<RerunTarget>,
    /// The sequence stage's parameters, when it is on.
    pub sequence: Option<SequenceParams>,
    /// The traverses' positions, when the pipeline names them.
    pub poses: Option<PosesSettings>,
}

/// Where ground truth comes from.
#[derive(Debug, Clone)]
pub enum GroundTruthSpec {
    Tolerance(usize),
    File(PathBuf),
    /// From positions: the references within `radius_m` (and `max_yaw_deg`).
    Radius {
        radius_m: f64,
        max_yaw_deg: Option<f64>,
    },
}

impl GroundTruthSpec {
    /// The index-based ground truth (a radius is decided per query as positions come:
    /// it starts with no rows).
    pub fn load(&self) -> Result<GroundTruth> {
        match self {
            GroundTruthSpec::Tolerance(t) => Ok(GroundTruth::Tolerance(*t)),
            GroundTruthSpec::File(p) => GroundTruth::from_csv(p),
            GroundTruthSpec::Radius { .. } => Ok(GroundTruth::Lists(Default::default())),
        }
    }

    /// Checks a radius and heading limit.
    pub fn radius(radius_m: f64, max_yaw_deg: Option<f64>) -> std::result::Result<GroundTruthSpec, String> {
        if !(radius_m.is_finite() && radius_m > 0.0) {
            return Err(format!("the ground truth's radius must be a positive number of metres, got {radius_m}"));
        }
        if let Some(y) = max_yaw_deg.filter(|y| !(y.is_finite() && *y > 0.0 && *y <= 180.0)) {
            return Err(format!("[ground_truth] max_yaw_deg must be above 0 and at most 180, got {y}"));
        }
        Ok(GroundTruthSpec::Radius { radius_m, max_yaw_deg })
    }
}

impl PipelineSettings {
    /// Reads and resolves a pipeline file.
    pub fn load(path: &Path) -> Result<PipelineSettings> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let file: PipelineFile =
            toml::from_str(&text).map_err(|e| Error::Config { path: path.to_path_buf(), reason: e.to_string() })?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let base = if base.as_os_str().is_empty() { PathBuf::from(".") } else { base };
        Self::resolve(file, path, &base)
    }

    /// Resolves parsed contents: file paths relative to `base`. The command line's
    /// overrides are applied to the result ([`crate::overrides::Overrides::apply`]).
    pub fn resolve(file: PipelineFile, source: &Path, base: &Path) -> Result<PipelineSettings> {
        let bad = |reason: String| Error::Config { path: source.to_path_buf(), reason };
        let rel = |p: &PathBuf| if p.is_absolute() { p.clone() } else { base.join(p) };
        if file.layers.is_empty() {
            return Err(bad("no [[layers]]: name at least one layer to take regions from".into()));
        }
        for l in &file.layers {
            if !(l.scale.is_finite() && l.scale > 0.0) {
                return Err(bad(format!("layer {:?}: scale must be a positive number, got {}", l.name, l.scale)));
            }
        }
        // Upper bounds before anything is allocated: the regions a layer can hold are
        // checked against the model's layers when the encoder is built.
        if file.regions.n == 0 || file.regions.n > MAX_REGIONS {
            return Err(bad(format!("[regions] n must be 1 to {MAX_REGIONS}, got {}", file.regions.n)));
        }
        if file.vlad.words == 0 || file.vlad.words > MAX_WORDS {
            return Err(bad(format!("[vlad] words must be 1 to {MAX_WORDS}, got {}", file.vlad.words)));
        }
        let rt = &file.runtime;
        let limit = 4 * crate::pipeline::cores();
        for (key, v) in [
            ("decoders", rt.decoders),
            ("cnn", rt.cnn),
            ("regions", rt.regions),
            ("vlad", rt.vlad),
            ("cnn_threads", rt.cnn_threads),
        ] {
            if v > limit {
                return Err(bad(format!(
                    "[runtime] {key} = {v} is more than 4 per core ({limit} on this machine): more workers only wait"
                )));
            }
        }
        for (key, v) in [("start", file.input.start), ("end", file.input.end)] {
            if let Some(v) = v.filter(|v| !v.is_finite() || *v < 0.0) {
                return Err(bad(format!("[input] {key} must be a finite number of seconds, 0 or more, got {v}")));
            }
        }
        if file.matching.top_k == 0 {
            return Err(bad("[match] top_k must be at least 1".into()));
        }
        if let Some([h, w]) = file.model.input_size {
            if h < 16 || w < 16 || h > 4096 || w > 4096 {
                return Err(bad(format!("[model] input_size {h}x{w} is outside 16..4096")));
            }
        }
        let g = &file.ground_truth;
        let ground_truth = match (&g.file, g.tolerance, g.radius_m) {
            (Some(_), Some(_), _) | (Some(_), _, Some(_)) | (_, Some(_), Some(_)) => {
                return Err(bad("[ground_truth] has more than one of file, tolerance and radius_m; keep one".into()))
            }
            (Some(p), ..) => Some(GroundTruthSpec::File(rel(p))),
            (_, Some(t), _) => Some(GroundTruthSpec::Tolerance(t)),
            (.., Some(r)) => Some(GroundTruthSpec::radius(r, g.max_yaw_deg).map_err(bad)?),
            _ => None,
        };
        if g.max_yaw_deg.is_some() && g.radius_m.is_none() {
            return Err(bad("[ground_truth] max_yaw_deg goes with radius_m".into()));
        }
        let poses = file.poses.as_ref().map(|p| p.resolve(&rel)).transpose().map_err(bad)?;
        if matches!(ground_truth, Some(GroundTruthSpec::Radius { .. })) && poses.is_none() {
            return Err(bad("[ground_truth] radius_m needs the traverses' positions: add a [poses] section".into()));
        }
        let codebook = match file.vlad.codebook.as_str() {
            "train" => None,
            p => Some(rel(&PathBuf::from(p))),
        };
        let dims = match file.descriptor.dims {
            Dims::Full => None,
            Dims::Projected(0) => return Err(bad("[descriptor] dims must be at least 1 (or \"full\")".into())),
            Dims::Projected(d) => Some(d),
        };
        let projection = match (dims, file.descriptor.projection.as_str()) {
            (_, "train") => None,
            (None, _) => return Err(bad("[descriptor] projection needs dims (a number)".into())),
            (Some(_), p) => Some(rel(&PathBuf::from(p))),
        };
        if !(0.0..=1.0).contains(&file.descriptor.whitening) {
            return Err(bad(format!("[descriptor] whitening must be 0 to 1, got {}", file.descriptor.whitening)));
        }
        if let Some(ix) = &file.index {
            if ix.nprobe == 0 || ix.candidates == 0 || ix.pq_bytes == 0 {
                return Err(bad("[index] nprobe, candidates and pq_bytes must be at least 1".into()));
            }
        }
        let (model, model_base) = file.model.resolve(base).map_err(bad)?;
        let workers = [rt.decoders, rt.cnn, rt.regions, rt.vlad, rt.cnn_threads];
        let runtime = Options::new(rt.cnn_mode, workers, rt.bad_frames == BadFrames::Skip);
        let every = file.input.every.unwrap_or(1);
        if every == 0 {
            return Err(bad("[input] every must be at least 1".into()));
        }
        let selection = Selection {
            topics: file.input.topics.clone(),
            start_s: file.input.start,
            end_s: file.input.end,
            every,
            stamp: file.input.stamp.unwrap_or_default(),
        };
        Ok(PipelineSettings {
            source: source.to_path_buf(),
            reference: file.input.reference.as_ref().map(rel),
            query: file.input.query.as_ref().map(rel),
            model,
            base: model_base,
            input_size: file.model.input_size,
            layers: file.layers,
            n: file.regions.n,
            vlad: file.vlad,
            codebook,
            dims,
            projection,
            projection_frames: file.descriptor.train_frames.max(3),
            whitening: file.descriptor.whitening,
            index: file.index,
            ground_truth,
            top_k: file.matching.top_k,
            storage: file.matching.storage,
            output: file.output.dir.as_ref().map(rel).unwrap_or_else(|| base.join("camal-out")),
            selection,
            runtime,
            cnn_mode: rt.cnn_mode,
            workers,
            write_mcap: file.output.mcap,
            attention: file.output.attention,
            copy_input: file.output.copy_input,
            rerun: rerun_targets(&file.rerun, &rel),
            sequence: match file.sequence {
                None => None,
                Some(mut s) => {
                    s.validate().map_err(bad)?;
                    // A CSV is relative to the pipeline file, like every path in it.
                    if let Some(o) = s.odometry.as_ref().filter(|o| o.to_ascii_lowercase().ends_with(".csv")) {
                        s.odometry = Some(rel(&PathBuf::from(o)).to_string_lossy().into_owned());
                    }
                    Some(s)
                }
            },
            poses,
        })
    }
}

/// The file's Rerun sinks (the command line's replace them).
fn rerun_targets(section: &RerunSection, rel: &dyn Fn(&PathBuf) -> PathBuf) -> Vec<RerunTarget> {
    let connect = |u: &str| RerunTarget::Connect((!u.is_empty()).then(|| u.to_string()));
    let mut v = Vec::new();
    if let Some(p) = &section.save {
        v.push(RerunTarget::Save(rel(p)));
    }
    if let Some(u) = &section.connect {
        v.push(connect(u));
    }
    if section.spawn {
        v.push(RerunTarget::Spawn);
    }
    v
}
