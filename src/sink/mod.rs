//! Where results go. [`Outputs`] takes every query's final answer, in frame order, and
//! fans it out to the writers: `matches.csv` ([`csv`]), `results.mcap` ([`mcap`],
//! with attention heatmaps from [`attention`]), the Rerun recordings ([`review`]),
//! then evaluates and writes `summary.json` ([`summary`]) when the stream ends.
//!
//! Every writer takes the same [`Answer`] (the matcher's, completed by the sequence
//! stage) through [`AnswerSink::answer`], and makes its own record of it. The types
//! shared by the writers live here: [`QueryFrame`] (a query's pictures),
//! [`MatchView`] (what the review shows of an answer) and [`RerunTarget`].

pub mod attention;
pub mod csv;
pub mod mcap;
mod outputs;
#[cfg(feature = "rerun")]
pub mod rerun;
pub mod review;
pub mod summary;

use std::path::PathBuf;

pub use outputs::{Located, Outcome, OutputPaths, Outputs, RunFacts};

use crate::database::Database;
use crate::eval::GroundTruth;
pub use summary::{Quality, Summary};

pub use crate::answer::{Answer, AnswerSink, SequenceAnswer};
use crate::matcher::Candidate;
use crate::regions::LayerRegions;
use crate::source::Frame;
use crate::timing::FrameTimes;

/// A query frame's pictures as it leaves the encoder: the image and its regions, for
/// the review and the heatmaps.
#[derive(Debug, Clone, Copy)]
pub struct QueryFrame<'a> {
    /// Position in the stream (the `frame` timeline).
    pub seq: usize,
    pub frame: &'a Frame,
    /// The selected regions of each layer.
    pub layers: &'a [LayerRegions],
}

/// Frames a second whose pictures a live recording gets.
pub const LIVE_FPS: f64 = 15.0;

/// Candidates shown in the strip under the images.
pub const STRIP: usize = 5;

/// Where a Rerun recording goes.
#[derive(Debug, Clone, PartialEq)]
pub enum RerunTarget {
    /// An `.rrd` file.
    Save(PathBuf),
    /// A running viewer (gRPC proxy URL; None: the viewer's local default).
    Connect(Option<String>),
    /// Start the `rerun` viewer found on PATH and stream to it.
    Spawn,
}

/// A place on the review's map: local metres and, for geodetic positions, latitude and
/// longitude (degrees).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MapPoint {
    pub x: f64,
    pub y: f64,
    pub geo: Option<(f64, f64)>,
}

/// One query's match, as the review shows it.
#[derive(Debug, Clone, Default)]
pub struct MatchView {
    /// Position of the query in the stream (the `frame` timeline).
    pub seq: usize,
    /// The query's index in its traverse.
    pub query_index: usize,
    pub stamp_ns: i64,
    /// The final answer (a position in the reference traverse) and its score.
    pub best: usize,
    pub score: f32,
    /// The second best score (NaN with one reference).
    pub runner_up: f32,
    /// Whether the best reference is right, when there is ground truth.
    pub correct: Option<bool>,
    /// The sequence confidence, when the stage is on.
    pub confidence: Option<f32>,
    /// A correct reference (the middle one of the ground truth's), when known.
    pub truth: Option<usize>,
    /// The single-image best match, when the sequence stage gave the answer.
    pub image_best: Option<usize>,
    /// The first candidates of the final ranking, best first, each with whether it is
    /// right (when there is ground truth).
    pub top: Vec<(Candidate, Option<bool>)>,
    pub times: FrameTimes,
    /// With positions: the answer's distance from the query, metres.
    pub error_m: Option<f64>,
    /// With positions: where the query and its answer's reference were taken.
    pub query_at: Option<MapPoint>,
    pub answer_at: Option<MapPoint>,
}

impl MatchView {
    /// What the review shows of an answer (`references`: the reference traverse's
    /// length, for the ground truth's middle reference).
    pub fn of(a: &Answer, gt: Option<&GroundTruth>, references: usize) -> MatchView {
        let best = a.best();
        let top = a.top();
        let right = |r: usize| gt.map(|g| g.is_correct(a.query_index, r));
        MatchView {
            seq: a.seq,
            query_index: a.query_index,
            stamp_ns: a.query_stamp_ns,
            best: best.reference,
            score: best.score,
            runner_up: top.get(1).map_or(f32::NAN, |c| c.score),
            correct: right(best.reference),
            confidence: a.sequence.as_ref().map(|s| s.confidence),
            truth: gt.and_then(|g| g.truth(a.query_index, references)),
            image_best: a.sequence.as_ref().map(|_| a.image_best().reference),
            top: top.iter().take(STRIP).map(|c| (*c, right(c.reference))).collect(),
            times: a.times,
            error_m: None,
            query_at: None,
            answer_at: None,
        }
    }
}

/// The reference traverse as the writers name its frames: stamp and name by position
/// in the traverse (a skipped frame has stamp -1 and no name).
pub struct References<'a> {
    db: &'a Database,
    stamps: Vec<i64>,
    rows: Vec<Option<usize>>,
}

impl<'a> References<'a> {
    /// The references of a map.
    pub fn of(db: &'a Database) -> References<'a> {
        let mut stamps = vec![-1; db.traverse_len()];
        let mut rows = vec![None; db.traverse_len()];
        for row in 0..db.len() {
            stamps[db.frame_index(row)] = db.stamps_ns[row];
            rows[db.frame_index(row)] = Some(row);
        }
        References { db, stamps, rows }
    }

    /// The stamp of the reference at position `i` (-1: none).
    pub fn stamp(&self, i: usize) -> i64 {
        self.stamps.get(i).copied().unwrap_or(-1)
    }

    /// The name (topic or file) of the reference at position `i` ("" : none).
    pub fn name(&self, i: usize) -> &str {
        self.rows.get(i).copied().flatten().and_then(|row| self.db.names.get(row)).map_or("", String::as_str)
    }
}
