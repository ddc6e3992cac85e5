//! The fan-out to every writer of a matching run, and the end of the run: evaluation,
//! `summary.json`, finalising each file whatever happened to the stream.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::attention::AttentionRenderer;
use super::csv::MatchesCsv;
use super::mcap::McapSink;
use super::review::RerunRecordings;
use super::{Answer, AnswerSink, MatchView, Quality, QueryFrame, References, Summary};
use crate::cnn::Shape;
use crate::database::Database;
use crate::error::{Error, Result};
use crate::eval::{evaluate, GroundTruth, Metrics, TruthRows};
use crate::files::names;
use crate::pipeline::Stats;
use crate::source::McapLog;
use crate::timing::Times;

/// What a run writes, and where.
pub struct OutputPaths {
    /// The output directory (`matches.csv`, `summary.json`, `results.mcap`).
    pub dir: PathBuf,
    /// The `camal` metadata record of `results.mcap`; None: no MCAP output.
    pub mcap_metadata: Option<BTreeMap<String, String>>,
    /// Attention heatmaps in `results.mcap`.
    pub attention: bool,
    /// Copy this log's messages (these topics, or all) into `results.mcap`.
    pub copy_input: Option<(PathBuf, Vec<String>)>,
}

/// How a run ended: its summary, and what stopped it early if anything did (a damaged
/// log, a bad frame, an interrupt). Every output holds the results before the stop.
#[derive(Debug)]
pub struct Outcome {
    pub summary: Summary,
    pub stopped: Option<Error>,
}

impl Outcome {
    /// Ok when the whole stream was processed, else what stopped it.
    pub fn result(self) -> Result<()> {
        self.stopped.map_or(Ok(()), Err)
    }
}

/// The facts of a run the outputs do not see themselves.
#[derive(Debug, Default)]
pub struct RunFacts {
    /// M_m, measured on the single-query path (ms per reference).
    pub match_per_reference: f64,
    pub skipped_frames: usize,
    pub descriptor_floats: usize,
    pub model: String,
    pub pipeline: String,
    /// The sequence stage's settings, when it is on.
    pub sequence: Option<serde_json::Value>,
    /// Seconds the stream ran (also when it stopped early).
    pub wall_s: f64,
}

/// What evaluation needs of one query.
struct Scored {
    query_index: usize,
    top: Vec<usize>,
    best: f64,
    image_top: Vec<usize>,
    image_best: f64,
}

impl Scored {
    fn of(a: &Answer) -> Scored {
        Scored {
            query_index: a.query_index,
            top: a.top().iter().map(|c| c.reference).collect(),
            best: a.best().score as f64,
            image_top: a.image_top.iter().map(|c| c.reference).collect(),
            image_best: a.image_best().score as f64,
        }
    }
}

/// Every writer of a matching run. Answers arrive in frame order through
/// [`Outputs::answer`]; [`Outputs::finish`] evaluates and closes everything.
pub struct Outputs<'a> {
    db: &'a Database,
    references: References<'a>,
    gt: Option<GroundTruth>,
    dir: PathBuf,
    csv: MatchesCsv,
    mcap: Option<McapSink>,
    copy_input: Option<(PathBuf, Vec<String>)>,
    review: RerunRecordings,
    attention: Option<(AttentionRenderer, Vec<u8>, Vec<Shape>)>,
    scored: Vec<Scored>,
    sequence_on: bool,
    times: Times,
}

impl<'a> Outputs<'a> {
    /// Creates the files. `shapes` are the region layers' feature-map shapes (for the
    /// heatmaps); `review` the open Rerun recordings.
    pub fn open(
        paths: OutputPaths,
        db: &'a Database,
        gt: Option<GroundTruth>,
        shapes: &[Shape],
        review: RerunRecordings,
    ) -> Result<Outputs<'a>> {
        let csv = MatchesCsv::create(&paths.dir.join(names::MATCHES))?;
        let mcap = match paths.mcap_metadata {
            Some(meta) => Some(McapSink::create(&paths.dir.join(names::RESULTS), meta)?),
            None => None,
        };
        let attention =
            (paths.attention && mcap.is_some()).then(|| (AttentionRenderer::new(), Vec::new(), shapes.to_vec()));
        Ok(Outputs {
            db,
            references: References::of(db),
            gt,
            dir: paths.dir,
            csv,
            mcap,
            copy_input: paths.copy_input,
            review,
            attention,
            scored: Vec::new(),
            sequence_on: false,
            times: Times::default(),
        })
    }

    /// A query frame as it leaves the pipeline: its image and attention.
    pub fn query(&mut self, q: &QueryFrame<'_>) -> Result<()> {
        self.review.query(q);
        if let (Some((renderer, jpeg, shapes)), Some(m)) = (&mut self.attention, &mut self.mcap) {
            let layers: Vec<_> = q.layers.iter().collect();
            renderer.render_jpeg(q.frame, &layers, shapes, jpeg)?;
            m.write_attention(jpeg, q.frame.stamp_ns, "camera")?;
        }
        Ok(())
    }

    /// A query frame's attention heatmap rendered elsewhere (JPEG, as
    /// [`AttentionRenderer::render_jpeg`] makes it), for frames encoded outside the
    /// pipeline. Written only when the run writes heatmaps.
    pub fn attention(&mut self, jpeg: &[u8], stamp_ns: i64) -> Result<()> {
        match (&self.attention, &mut self.mcap) {
            (Some(_), Some(m)) => m.write_attention(jpeg, stamp_ns, "camera"),
            _ => Ok(()),
        }
    }

    /// A query's scores against every reference, as the matcher computes them.
    pub fn scores(&mut self, seq: usize, row: &[f32]) {
        self.review.scores(seq, row);
    }

    /// An index's candidates for a query (database rows), when there are no full scores.
    pub fn candidates(&mut self, seq: usize, candidates: &[crate::matcher::Candidate]) {
        self.review.candidates(seq, candidates);
    }

    /// Answers written so far.
    pub fn len(&self) -> usize {
        self.scored.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scored.is_empty()
    }

    /// Evaluates, writes `summary.json`, finalises every file (each even when another
    /// fails) and reports how the stream ended.
    pub fn finish(mut self, stream: Result<Stats>, facts: RunFacts) -> Result<Outcome> {
        let db = self.db;
        let (metrics, image_metrics) = match self.gt.as_ref().filter(|_| !self.scored.is_empty()) {
            Some(gt) => {
                let gt = by_position(gt, &self.scored);
                let eval = |top: &dyn Fn(&Scored) -> &Vec<usize>, best: &dyn Fn(&Scored) -> f64| -> Metrics {
                    let ranked: Vec<Vec<usize>> = self.scored.iter().map(|s| top(s).clone()).collect();
                    let scores: Vec<f64> = self.scored.iter().map(best).collect();
                    evaluate(&ranked, &scores, db.len(), &gt)
                };
                let m = eval(&|s| &s.top, &|s| s.best);
                let image = self.sequence_on.then(|| eval(&|s| &s.image_top, &|s| s.image_best));
                (Some(m), image)
            }
            None => (None, None),
        };
        let stopped = stream.err();
        self.times.wall_s = facts.wall_s;
        let timing = self.times.summary(facts.match_per_reference, db.len());
        let mut summary = Summary::new(self.scored.len(), db.len(), metrics.as_ref(), timing);
        summary.single_image = image_metrics.as_ref().map(Quality::of);
        summary.sequence = facts.sequence;
        summary.frames_per_second = self.times.frames_per_second();
        summary.descriptor_floats = facts.descriptor_floats;
        summary.model = facts.model;
        summary.pipeline = facts.pipeline;
        summary.skipped_frames = facts.skipped_frames;
        if let Some(e @ Error::Damaged { .. }) = &stopped {
            summary.input_damage = Some(e.to_string());
        }

        let csv_done = self.csv.finish();
        let mut mcap_done = Ok(());
        if let Some(mut m) = self.mcap.take() {
            if let Some((log, topics)) = &self.copy_input {
                copy_input(&mut m, log, topics);
            }
            let mut meta = BTreeMap::new();
            meta.insert("summary".to_string(), serde_json::to_string(&summary).unwrap_or_default());
            mcap_done = m.finish(meta);
        }
        let mut curves = Vec::new();
        if let Some(m) = &metrics {
            curves.push((if image_metrics.is_some() { "sequence" } else { "single images" }, &m.curve, m.auc_pr));
        }
        if let Some(m) = &image_metrics {
            curves.push(("single images", &m.curve, m.auc_pr));
        }
        let review_done = std::mem::take(&mut self.review).finish(&curves, &summary.markdown());
        summary.write(&self.dir.join(names::SUMMARY))?;
        review_done?;
        csv_done?;
        mcap_done?;
        Ok(Outcome { summary, stopped })
    }
}

impl AnswerSink for Outputs<'_> {
    /// A query's final answer (in frame order): each writer makes its own record of it.
    fn answer(&mut self, a: &Answer) -> Result<()> {
        let gt = self.gt.as_ref();
        let correct = gt.map(|g| g.is_correct(a.query_index, a.best().reference));
        self.csv.write(a, &self.references)?;
        if let Some(m) = &mut self.mcap {
            m.write_answer(a, &self.references, correct)?;
        }
        if self.review.is_active() {
            self.review.matched(&MatchView::of(a, gt, self.db.traverse_len()));
        }
        self.sequence_on |= a.sequence.is_some();
        self.scored.push(Scored::of(a));
        self.times.push(&a.times);
        Ok(())
    }
}

/// Copies the query log into the output log; a failure there only warns, since the
/// results are already safe.
fn copy_input(m: &mut McapSink, log: &Path, topics: &[String]) {
    match McapLog::open_all(log) {
        Ok(log) => {
            let topics = (!topics.is_empty()).then_some(topics);
            if let Err(e) = m.copy_log(&log, topics) {
                eprintln!("warning: copying the input log stopped: {e}");
            }
        }
        Err(e) => eprintln!("warning: the input log was not copied: {e}"),
    }
}

/// Ground truth is keyed by query frame index; answers are in stream order, which
/// differs when frames were skipped. Re-key by position.
fn by_position(gt: &GroundTruth, scored: &[Scored]) -> GroundTruth {
    match gt {
        GroundTruth::Tolerance(_) if scored.iter().enumerate().all(|(i, s)| s.query_index == i) => gt.clone(),
        _ => GroundTruth::Lists(TruthRows::from_lists(
            scored
                .iter()
                .map(|s| match gt {
                    GroundTruth::Tolerance(t) => {
                        (s.query_index.saturating_sub(*t)..=s.query_index.saturating_add(*t)).collect()
                    }
                    GroundTruth::Lists(l) => l.get(s.query_index).to_vec(),
                })
                .collect(),
        )),
    }
}
