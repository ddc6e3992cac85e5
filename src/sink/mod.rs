//! Where results go. [`Outputs`] takes every query's final answer, in frame order, and
//! fans it out to the writers: `matches.csv` ([`csv`]), `results.mcap` ([`mcap`],
//! with attention heatmaps from [`attention`]), the Rerun recordings ([`review`]),
//! then evaluates and writes `summary.json` ([`summary`]) when the stream ends.
//!
//! The types shared by the writers live here: [`QueryResult`] (one query's answer),
//! [`MatchView`] (what the review shows of it) and [`RerunTarget`].

pub mod attention;
pub mod csv;
pub mod mcap;
mod outputs;
#[cfg(feature = "rerun")]
pub mod rerun;
pub mod review;
pub mod summary;

use std::path::PathBuf;

pub use outputs::{Outcome, OutputPaths, Outputs, RunFacts};
pub use summary::{Quality, Summary};

use crate::matcher::Candidate;
use crate::timing::FrameTimes;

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

/// The sequence stage's answer for one query.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceAnswer {
    /// The reference the robot is at.
    pub reference: usize,
    /// The probability that `reference` is right, in 0..1 (0.5 or more: confident).
    pub confidence: f32,
    /// Candidates ranked by the sequence belief, best first (scores are posterior
    /// probabilities).
    pub top: Vec<Candidate>,
}

/// One query's answer, as the outputs write it.
#[derive(Debug, Clone, Default)]
pub struct QueryResult {
    /// Position in the stream (the `frame` timeline).
    pub seq: usize,
    /// The frame's index in its traverse.
    pub query_index: usize,
    pub query_stamp_ns: i64,
    /// Topic or file name.
    pub source: String,
    pub times: FrameTimes,
    /// The single-image candidates, best first (cosine scores).
    pub image_top: Vec<Candidate>,
    /// The sequence stage's answer, when it is on.
    pub sequence: Option<SequenceAnswer>,
}

impl QueryResult {
    /// The final answer's candidates: the sequence stage's when on, else the image's.
    pub fn top(&self) -> &[Candidate] {
        match &self.sequence {
            Some(s) => &s.top,
            None => &self.image_top,
        }
    }

    /// The final answer and its score (the confidence with the sequence stage on).
    pub fn best(&self) -> Candidate {
        match &self.sequence {
            Some(s) => Candidate { reference: s.reference, score: s.confidence },
            None => self.image_top.first().copied().unwrap_or(Candidate { reference: 0, score: f32::NAN }),
        }
    }

    /// The single-image best match.
    pub fn image_best(&self) -> Candidate {
        self.image_top.first().copied().unwrap_or(Candidate { reference: 0, score: f32::NAN })
    }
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
}
