//! Overrides of a pipeline file: one type for the command line's options (the CLI
//! flattens it into every command that reads a pipeline file) and the Python
//! bindings' keyword arguments (through serde). They are applied to the resolved
//! pipeline when a [`crate::job::Job`] opens it; paths in them are relative to the
//! working directory, as the user typed them.

use std::path::PathBuf;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use serde::{Deserialize, Serialize};

use crate::config::{BadFrames, GroundTruthSpec, PipelineSettings};
use crate::error::{Error, Result};
use crate::pipeline::{CnnMode, Options};
use crate::positions::{PoseInput, PosesSettings};
use crate::sink::RerunTarget;
use crate::source::StampSource;

/// What the command line (or a Python call) changes in a pipeline file.
#[derive(Debug, Clone, Default, PartialEq, clap::Args, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Overrides {
    /// Reference traverse (an image folder or an MCAP log), instead of the pipeline's.
    #[arg(long, value_name = "PATH")]
    pub reference: Option<PathBuf>,
    /// Query traverse (an image folder or an MCAP log), instead of the pipeline's.
    #[arg(long, value_name = "PATH")]
    pub query: Option<PathBuf>,
    /// Ground truth CSV (`query_index,reference_indices`).
    #[arg(long, value_name = "CSV", conflicts_with_all = ["tolerance", "radius"])]
    pub ground_truth: Option<PathBuf>,
    /// Ground truth for aligned traverses: query i matches reference j when |i - j| <= T.
    #[arg(long, value_name = "T", conflicts_with = "radius")]
    pub tolerance: Option<usize>,
    /// Positions of both traverses: a topic of both logs (`/gnss`, a NavSatFix, Odometry,
    /// PoseStamped, LocationFix or PoseInFrame topic) or a CSV, instead of the
    /// pipeline's [poses].
    #[arg(long, value_name = "TOPIC_OR_CSV")]
    pub poses: Option<String>,
    /// The reference traverse's positions alone (a topic or a CSV), as [poses]
    /// reference_topic / reference_file.
    #[arg(long, value_name = "TOPIC_OR_CSV")]
    pub reference_poses: Option<String>,
    /// The query traverse's positions alone, as [poses] query_topic / query_file.
    #[arg(long, value_name = "TOPIC_OR_CSV")]
    pub query_poses: Option<String>,
    /// Ground truth from positions: a query is right when its answer was taken within M
    /// metres of it (needs --poses or [poses]).
    #[arg(long, value_name = "M")]
    pub radius: Option<f64>,
    /// Read no positions, whatever the pipeline's [poses] says (its ground truth by
    /// radius then needs --ground-truth or --tolerance).
    #[arg(long, conflicts_with_all = ["poses", "reference_poses", "query_poses", "radius"])]
    pub no_poses: bool,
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
    #[arg(long, value_name = "SOURCE",
          value_parser = PossibleValuesParser::new(["log-time", "header"]).try_map(|s| s.parse::<StampSource>()))]
    pub stamp: Option<StampSource>,
    /// What to do with a frame that cannot be decoded.
    #[arg(long, value_name = "ACTION",
          value_parser = PossibleValuesParser::new(["fail", "skip"]).try_map(|s| s.parse::<BadFrames>()))]
    pub bad_frames: Option<BadFrames>,
    /// How the CNN uses the cores: one frame per core (throughput, the most frames per
    /// second) or every core on each frame (latency), instead of the pipeline's
    /// `[runtime] cnn_mode`.
    #[arg(long, value_name = "MODE",
          value_parser = PossibleValuesParser::new(["throughput", "latency"]).try_map(|s| s.parse::<CnnMode>()))]
    pub cnn_mode: Option<CnnMode>,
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
    /// The query's odometry for the sequence stage (a topic of its log or a CSV), instead
    /// of the pipeline's `[sequence] odometry`: how far the robot moved between frames.
    #[arg(long, value_name = "TOPIC_OR_CSV", conflicts_with = "no_sequence")]
    pub odometry: Option<String>,
    /// Frames the sequence stage may look ahead (0: causal, each answer from that frame
    /// and earlier ones only), instead of the pipeline's.
    #[arg(long, value_name = "FRAMES", conflicts_with = "no_sequence")]
    pub lag: Option<usize>,
}

impl Overrides {
    /// Applies them to a resolved pipeline; what they set replaces the file's.
    pub fn apply(&self, p: &mut PipelineSettings) -> Result<()> {
        let bad = |reason: String| Error::Config { path: p.source.clone(), reason };
        for (key, v) in [("start", self.start), ("end", self.end)] {
            if let Some(v) = v.filter(|v| !v.is_finite() || *v < 0.0) {
                return Err(bad(format!("{key} must be a finite number of seconds, 0 or more, got {v}")));
            }
        }
        if self.every == Some(0) {
            return Err(bad("every must be at least 1".into()));
        }
        if let Some(r) = &self.reference {
            p.reference = Some(r.clone());
        }
        if let Some(q) = &self.query {
            p.query = Some(q.clone());
        }
        if let Some(m) = &self.model {
            p.model = crate::cnn::model::ModelRef::Named(m.clone());
            p.base = PathBuf::from(".");
        }
        if let Some(d) = &self.model_dir {
            p.base = d.clone();
        }
        match (&self.ground_truth, self.tolerance, self.radius) {
            (Some(f), ..) => p.ground_truth = Some(GroundTruthSpec::File(f.clone())),
            (None, Some(t), _) => p.ground_truth = Some(GroundTruthSpec::Tolerance(t)),
            (None, None, Some(r)) => {
                let yaw = match &p.ground_truth {
                    Some(GroundTruthSpec::Radius { max_yaw_deg, .. }) => *max_yaw_deg,
                    _ => None,
                };
                p.ground_truth =
                    Some(GroundTruthSpec::radius(r, yaw).map_err(|e| Error::Usage(format!("--radius: {e}")))?);
            }
            (None, None, None) => {}
        }
        let side = |own: &Option<String>| own.as_ref().or(self.poses.as_ref()).map(|v| PoseInput::parse(v));
        match (side(&self.reference_poses), side(&self.query_poses), &mut p.poses) {
            (None, None, _) => {}
            (r, q, Some(s)) => {
                s.reference = r.unwrap_or_else(|| s.reference.clone());
                s.query = q.unwrap_or_else(|| s.query.clone());
            }
            (Some(reference), Some(query), None) => {
                p.poses =
                    Some(PosesSettings { reference, query, max_gap_s: crate::positions::MAX_GAP_S, any_frame: false })
            }
            (_, _, None) => {
                return Err(Error::Usage(
                    "--reference-poses and --query-poses go together when the pipeline has no [poses] (or use --poses \
                     for both)"
                        .into(),
                ))
            }
        }
        if self.no_poses {
            p.poses = None;
        }
        if matches!(p.ground_truth, Some(GroundTruthSpec::Radius { .. })) && p.poses.is_none() {
            return Err(Error::Usage(
                "ground truth by radius needs the traverses' positions: --poses TOPIC_OR_CSV or a [poses] section"
                    .into(),
            ));
        }
        if let Some(o) = &self.output {
            p.output = o.clone();
        }
        let s = &mut p.selection;
        if !self.topics.is_empty() {
            s.topics = self.topics.clone();
        }
        s.start_s = self.start.or(s.start_s);
        s.end_s = self.end.or(s.end_s);
        s.every = self.every.unwrap_or(s.every);
        s.stamp = self.stamp.unwrap_or(s.stamp);
        if self.cnn_mode.is_some() || self.bad_frames.is_some() {
            p.cnn_mode = self.cnn_mode.unwrap_or(p.cnn_mode);
            let skip = self.bad_frames.map_or(p.runtime.skip_bad_frames, |b| b == BadFrames::Skip);
            p.runtime = Options::new(p.cnn_mode, p.workers, skip);
        }
        p.write_mcap &= !self.no_mcap;
        p.copy_input |= self.copy_input;
        let mut rerun = Vec::new();
        if let Some(f) = &self.rerun_save {
            rerun.push(RerunTarget::Save(f.clone()));
        }
        if let Some(u) = &self.rerun_connect {
            rerun.push(RerunTarget::Connect((!u.is_empty()).then(|| u.clone())));
        }
        if self.rerun_spawn {
            rerun.push(RerunTarget::Spawn);
        }
        if self.no_rerun {
            p.rerun.clear();
        } else if !rerun.is_empty() {
            p.rerun = rerun;
        }
        if let (Some(o), false) = (&self.odometry, self.no_sequence) {
            let Some(s) = &mut p.sequence else {
                return Err(Error::Usage(format!(
                    "--odometry steers the sequence stage, but {} has no [sequence] section (the stage is off)",
                    p.source.display()
                )));
            };
            s.odometry = Some(o.clone());
        }
        if self.no_sequence {
            p.sequence = None;
        } else if let Some(lag) = self.lag {
            let Some(s) = &mut p.sequence else {
                return Err(Error::Usage(format!(
                    "--lag sets the sequence stage's look-ahead, but {} has no [sequence] section (the stage is off)",
                    p.source.display()
                )));
            };
            s.lag = lag;
            s.validate().map_err(bad)?;
        }
        Ok(())
    }
}

impl Overrides {
    /// Refuses the options that do nothing for a command that reads only the reference
    /// traverse (`camal index`, `camal vocab`), naming them, instead of ignoring them.
    pub fn reference_only(&self, command: &str) -> Result<()> {
        let given = [
            ("--query", self.query.is_some()),
            ("--ground-truth", self.ground_truth.is_some()),
            ("--tolerance", self.tolerance.is_some()),
            ("--poses", self.poses.is_some()),
            ("--reference-poses", self.reference_poses.is_some()),
            ("--query-poses", self.query_poses.is_some()),
            ("--radius", self.radius.is_some()),
            ("--no-poses", self.no_poses),
            ("--copy-input", self.copy_input),
            ("--no-mcap", self.no_mcap),
            ("--rerun-save", self.rerun_save.is_some()),
            ("--rerun-connect", self.rerun_connect.is_some()),
            ("--rerun-spawn", self.rerun_spawn),
            ("--lag", self.lag.is_some()),
            ("--odometry", self.odometry.is_some()),
            ("--no-sequence", self.no_sequence),
        ];
        let ignored: Vec<&str> = given.iter().filter(|(_, on)| *on).map(|(name, _)| *name).collect();
        if ignored.is_empty() {
            return Ok(());
        }
        Err(Error::Usage(format!(
            "`camal {command}` reads only the reference traverse: {} would do nothing here (they are options of \
             `camal run` and `camal match`)",
            ignored.join(", ")
        )))
    }
}

/// A time in seconds from the start of a log: finite and not negative.
fn seconds(s: &str) -> std::result::Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|_| format!("{s:?} is not a number of seconds"))?;
    if !v.is_finite() || v < 0.0 {
        return Err(format!("{s} is not a time from the start of the log (a finite number of seconds, 0 or more)"));
    }
    Ok(v)
}
