//! The sequence stage in the query chain: each [`Answer`] from the matcher waits here
//! until the filter's result for its frame is final (`lag` frames later), is completed
//! with the stage's match, confidence and candidates, and goes on in frame order.

use std::collections::VecDeque;
use std::time::Instant;

use super::{Observation, Scorer, SequenceMatcher, SequenceParams, SequenceResult};
use crate::answer::{Answer, AnswerSink, SequenceAnswer};
use crate::error::Result;
use crate::matcher::Candidate;

/// The [`SequenceMatcher`] with the answers it has not completed yet.
pub struct SequenceStage {
    filter: SequenceMatcher,
    waiting: VecDeque<Answer>,
    results: Vec<SequenceResult>,
    /// An index's candidates as the filter takes them.
    sparse: Vec<(usize, f32)>,
    /// The query's odometry, when the stage has it.
    odometry: Option<crate::positions::Odometry>,
}

impl SequenceStage {
    /// The stage over `references` database rows, keeping `top_k` candidates;
    /// `queue` answers may wait at once (the lag and a matcher block).
    pub fn new(params: &SequenceParams, references: usize, top_k: usize, queue: usize) -> SequenceStage {
        SequenceStage {
            filter: SequenceMatcher::new(params, references, top_k),
            waiting: VecDeque::with_capacity(params.lag + queue + 1),
            results: Vec::new(),
            sparse: Vec::new(),
            odometry: None,
        }
    }

    /// The stage over a map of several drives (`starts`: the first rows of the drives
    /// after the first), which it never steps across.
    pub fn with_drives(mut self, starts: &[usize]) -> SequenceStage {
        self.filter = self.filter.with_drives(starts);
        self
    }

    /// The stage with links between the drives (see [`SequenceMatcher::with_links`]).
    pub fn with_links(mut self, links: &[(usize, usize)]) -> SequenceStage {
        self.filter = self.filter.with_links(links);
        self
    }

    /// The stage with the query's odometry: each frame's advance steers the motion model.
    pub fn with_odometry(mut self, odometry: crate::positions::Odometry) -> SequenceStage {
        self.odometry = Some(odometry);
        self
    }

    /// The odometry, when the stage has it (how many frames it served).
    pub fn odometry(&self) -> Option<&crate::positions::Odometry> {
        self.odometry.as_ref()
    }

    /// A query's answer from the matcher, with its evidence: `scores` against every
    /// database row, or (when empty) an index's `candidates`, and `score`, which scores
    /// rows exactly (the places the belief holds that the index did not propose).
    /// Completed answers go to `out` in frame order; `position` turns a database row into
    /// its position in the reference traverse.
    pub fn push(
        &mut self,
        mut answer: Answer,
        scores: &[f32],
        candidates: &[Candidate],
        score: Option<Scorer<'_>>,
        position: &dyn Fn(usize) -> usize,
        out: &mut dyn AnswerSink,
    ) -> Result<()> {
        let t = Instant::now();
        let moved = self.odometry.as_mut().and_then(|o| o.advanced(answer.query_index, answer.query_stamp_ns));
        if scores.is_empty() {
            self.sparse.clear();
            self.sparse.extend(candidates.iter().map(|c| (c.reference, c.score)));
            self.filter.push_with(Observation::Candidates(&self.sparse), moved, score, &mut self.results);
        } else {
            self.filter.push_with(Observation::Row(scores), moved, None, &mut self.results);
        }
        answer.times.sequence = crate::timing::ms_since(t);
        self.waiting.push_back(answer);
        self.emit(position, out)
    }

    /// Places the belief supports now (the work per frame follows it).
    pub fn support(&self) -> usize {
        self.filter.support()
    }

    /// The end of the stream: the last `lag` answers.
    pub fn finish(&mut self, position: &dyn Fn(usize) -> usize, out: &mut dyn AnswerSink) -> Result<()> {
        self.filter.finish(&mut self.results);
        self.emit(position, out)
    }

    fn emit(&mut self, position: &dyn Fn(usize) -> usize, out: &mut dyn AnswerSink) -> Result<()> {
        for r in self.results.drain(..) {
            let Some(mut a) = self.waiting.pop_front() else { break };
            a.sequence = Some(SequenceAnswer {
                reference: position(r.reference),
                confidence: r.confidence,
                top: r.top.iter().map(|&(row, score)| Candidate { reference: position(row), score }).collect(),
            });
            out.answer(&a)?;
        }
        Ok(())
    }
}
