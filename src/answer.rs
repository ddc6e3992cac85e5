//! The answer to one query, the one type that goes down the query chain: the matcher
//! makes it (the single-image candidates, the timing), the sequence stage completes it
//! (its match, confidence and candidates), and every output writes it
//! ([`crate::sink::Outputs::answer`]).

use crate::error::Result;
use crate::matcher::Candidate;
use crate::timing::FrameTimes;

/// Where a matching run's answers go, one per query in frame order: the outputs
/// ([`crate::sink::Outputs`], every writer), or anything a library user collects
/// them into (a closure). The sequence stage hands on each answer it completes to one.
pub trait AnswerSink {
    /// A query's final answer.
    fn answer(&mut self, answer: &Answer) -> Result<()>;
}

impl<F: FnMut(&Answer) -> Result<()>> AnswerSink for F {
    fn answer(&mut self, answer: &Answer) -> Result<()> {
        self(answer)
    }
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

/// One query's answer, as the outputs write it. References are positions in the
/// reference traverse (not database rows).
#[derive(Debug, Clone, Default)]
pub struct Answer {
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

impl Answer {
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
