//! The fan-out to every writer of a matching run, and the end of the run: evaluation,
//! `summary.json`, finalising each file whatever happened to the stream.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::attention::AttentionRenderer;
use super::csv::MatchesCsv;
use super::mcap::McapSink;
use super::review::RerunRecordings;
use super::summary::PositionReport;
use super::{Answer, AnswerSink, MatchView, Quality, QueryFrame, References, Summary};
use crate::cnn::Shape;
use crate::database::Database;
use crate::error::{Error, Result};
use crate::eval::{evaluate, GroundTruth, Metrics, TruthRows};
use crate::files::names;
use crate::pipeline::Stats;
use crate::positions::{Coverage, ErrorStats, Pose, RunPositions};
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
    /// With positions: whether the query has one, and the answers' errors in metres.
    located: bool,
    error_m: Option<f64>,
    image_error_m: Option<f64>,
}

impl Scored {
    fn of(a: &Answer, at: &Located) -> Scored {
        Scored {
            query_index: a.query_index,
            top: a.top().iter().map(|c| c.reference).collect(),
            best: a.best().score as f64,
            image_top: a.image_top.iter().map(|c| c.reference).collect(),
            image_best: a.image_best().score as f64,
            located: at.query.is_some(),
            error_m: at.error_m(),
            image_error_m: at.query.zip(at.image).map(|(q, r)| q.distance(&r)),
        }
    }
}

/// Where a query and its answers were taken, when the run has positions.
#[derive(Debug, Clone, Copy, Default)]
pub struct Located {
    pub query: Option<Pose>,
    /// The final answer's reference.
    pub answer: Option<Pose>,
    /// The single-image answer's reference.
    pub image: Option<Pose>,
}

impl Located {
    /// The final answer's distance from the query.
    pub fn error_m(&self) -> Option<f64> {
        Some(self.query?.distance(&self.answer?))
    }
}

/// A region box over the query image, `(x0, y0, x1, y1)` in pixels, and its layer.
type AnnotatedBox = ([f32; 4], usize);

/// Ground truth by distance: the radius and heading limit.
#[derive(Debug, Clone, Copy)]
struct Radius {
    radius_m: f64,
    max_yaw_deg: Option<f64>,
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
    positions: Option<RunPositions>,
    radius: Option<Radius>,
    /// The region layers' feature-map shapes, and the boxes of the query frames whose
    /// answers are still to come (by stream position), for `/camal/annotations`.
    shapes: Vec<Shape>,
    boxes: std::collections::VecDeque<(usize, Vec<AnnotatedBox>)>,
    /// Located queries with no reference within the radius.
    off_map: usize,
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
            positions: None,
            radius: None,
            off_map: 0,
            shapes: shapes.to_vec(),
            boxes: Default::default(),
        })
    }

    /// Gives the run its positions: every answer gets its error in metres and, with
    /// `radius` (the ground truth's, then decided here per query), its correctness.
    pub fn with_positions(
        mut self,
        positions: RunPositions,
        radius: Option<(f64, Option<f64>)>,
    ) -> Result<Outputs<'a>> {
        self.radius = radius.map(|(radius_m, max_yaw_deg)| Radius { radius_m, max_yaw_deg });
        if let Some(m) = &mut self.mcap {
            m.add_position_channel(positions.origin.is_some(), &positions.frame_id)?;
        }
        self.positions = Some(positions);
        Ok(self)
    }

    /// A query frame as it leaves the pipeline: its image and attention.
    pub fn query(&mut self, q: &QueryFrame<'_>) -> Result<()> {
        self.review.query(q);
        if self.mcap.is_some() {
            // In the image's own pixels: the boxes overlay the log's image topic.
            let (w, h) = q.frame.source_size();
            let mut boxes = Vec::new();
            for (layer, (l, s)) in q.layers.iter().zip(&self.shapes).enumerate() {
                let (sx, sy) = (w as f32 / s.w.max(1) as f32, h as f32 / s.h.max(1) as f32);
                boxes.extend(l.regions.iter().take(super::mcap::ANNOTATED_BOXES).map(|r| {
                    let [y0, x0, y1, x1] = r.bbox.map(f32::from);
                    ([x0 * sx, y0 * sy, x1 * sx, y1 * sy], layer)
                }));
            }
            self.boxes.push_back((q.seq, boxes));
        }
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
        // By radius, a query without a position is neither right nor wrong: it is left
        // out of the metrics (and counted in the summary).
        let evaluated: Vec<&Scored> = self.scored.iter().filter(|s| self.radius.is_none() || s.located).collect();
        let (metrics, image_metrics) = match self.gt.as_ref().filter(|_| !evaluated.is_empty()) {
            Some(gt) => {
                let gt = by_position(gt, &evaluated);
                let eval = |top: &dyn Fn(&Scored) -> &Vec<usize>, best: &dyn Fn(&Scored) -> f64| -> Metrics {
                    let ranked: Vec<Vec<usize>> = evaluated.iter().map(|s| top(s).clone()).collect();
                    let scores: Vec<f64> = evaluated.iter().map(|s| best(s)).collect();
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
        if let Some(p) = &self.positions {
            let located = self.scored.iter().filter(|s| s.located).count();
            summary.positions = Some(PositionReport {
                reference: p.reference_coverage.clone(),
                query: Coverage {
                    source: p.query_source().to_string(),
                    frames: self.scored.len(),
                    with_position: located,
                },
                frame: if p.origin.is_some() { "geodetic".into() } else { p.frame_id.clone() },
                origin: p.origin.map(|o| [o.latitude, o.longitude, o.altitude]),
                radius_m: self.radius.map(|r| r.radius_m),
                max_yaw_deg: self.radius.and_then(|r| r.max_yaw_deg),
                off_map: self.radius.map(|_| self.off_map),
            });
            let radius = self.radius.map(|r| r.radius_m);
            let (e, r) = metres(&self.scored, |s| s.error_m, radius);
            summary.error_m = e;
            summary.recall_at_m = r;
            if let Some(q) = &mut summary.single_image {
                (q.error_m, q.recall_at_m) = metres(&self.scored, |s| s.image_error_m, radius);
            }
            if located < self.scored.len() {
                eprintln!(
                    "warning: {}: {} of the {} queries have no position (no fix within the gap either side){}",
                    p.query_source(),
                    self.scored.len() - located,
                    self.scored.len(),
                    if self.radius.is_some() { "; they are left out of the metrics" } else { "" }
                );
            }
        }
        if let Some(e @ (Error::Damaged { .. } | Error::DamageSkipped { .. })) = &stopped {
            summary.input_damage = Some(e.to_string());
        }

        let csv_done = self.csv.finish();
        let mut mcap_done = Ok(());
        let wrote_mcap = self.mcap.is_some();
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
        // The directory holds one run's outputs: what this run could not write is
        // removed rather than left from an earlier run, and the summary says which
        // files are this run's and why it failed.
        let mut files = vec![(names::MATCHES, csv_done.as_ref().err())];
        if wrote_mcap {
            files.push((names::RESULTS, mcap_done.as_ref().err()));
        }
        for (name, failed) in &files {
            match failed {
                None => summary.outputs.push(name.to_string()),
                Some(_) => {
                    let _ = std::fs::remove_file(self.dir.join(name));
                }
            }
        }
        let failure = files.iter().find_map(|(_, e)| *e).or(review_done.as_ref().err());
        summary.error = failure.map(|e| e.to_string()).or_else(|| stopped.as_ref().map(|e| e.to_string()));
        summary.outputs.push(names::SUMMARY.to_string());
        if let Err(e) = summary.write(&self.dir.join(names::SUMMARY)) {
            let _ = std::fs::remove_file(self.dir.join(names::SUMMARY));
            return Err(e);
        }
        review_done?;
        csv_done?;
        mcap_done?;
        Ok(Outcome { summary, stopped })
    }
}

impl AnswerSink for Outputs<'_> {
    /// A query's final answer (in frame order): each writer makes its own record of it.
    fn answer(&mut self, a: &Answer) -> Result<()> {
        let mut at = Located::default();
        if let Some(p) = &mut self.positions {
            at = Located {
                query: p.query_at(a.query_index, a.query_stamp_ns),
                answer: p.reference(a.best().reference),
                image: p.reference(a.image_best().reference),
            };
            if let (Some(r), Some(q)) = (self.radius, at.query) {
                let truth = p.within(&q, r.radius_m, r.max_yaw_deg);
                self.off_map += usize::from(truth.is_empty());
                if let Some(GroundTruth::Lists(l)) = &mut self.gt {
                    l.insert(a.query_index, truth);
                }
            }
        }
        // By radius, a query without a position has no truth to be judged by.
        let gt = self.gt.as_ref().filter(|_| self.radius.is_none() || at.query.is_some());
        let correct = gt.map(|g| g.is_correct(a.query_index, a.best().reference));
        self.csv.write(a, &self.references, &at)?;
        if let Some(m) = &mut self.mcap {
            m.write_answer(a, &self.references, correct)?;
            // Answers come in stream order: the boxes of frames before this one (none
            // when frames were encoded elsewhere) have had their answers.
            while self.boxes.front().is_some_and(|(seq, _)| *seq < a.seq) {
                self.boxes.pop_front();
            }
            let boxes = match self.boxes.front() {
                Some((seq, _)) if *seq == a.seq => self.boxes.pop_front().map(|(_, b)| b).unwrap_or_default(),
                _ => Vec::new(),
            };
            m.write_annotations(a, &boxes, correct, at.error_m())?;
            if self.positions.is_some() {
                let origin = self.positions.as_ref().and_then(|p| p.origin);
                m.write_position(a, &at, origin.as_ref(), correct)?;
            }
        }
        if self.review.is_active() {
            let mut view = MatchView::of(a, gt, self.db.traverse_len());
            view.error_m = at.error_m();
            if let Some(p) = &self.positions {
                view.query_at = at.query.map(|q| p.map_point(&q));
                view.answer_at = at.answer.map(|r| p.map_point(&r));
            }
            self.review.matched(&view);
        }
        self.sequence_on |= a.sequence.is_some();
        self.scored.push(Scored::of(a, &at));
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
fn by_position(gt: &GroundTruth, scored: &[&Scored]) -> GroundTruth {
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

/// The distances R@1 is reported within, metres (and the ground truth's radius).
const WITHIN_M: [f64; 4] = [2.0, 5.0, 10.0, 25.0];

/// Error statistics of one kind of answer, and R@1 within each distance over the
/// located queries (an answer without a position is not within any).
fn metres(
    scored: &[Scored],
    error: impl Fn(&Scored) -> Option<f64>,
    radius: Option<f64>,
) -> (Option<ErrorStats>, Option<BTreeMap<String, f64>>) {
    let errors: Vec<f64> = scored.iter().filter_map(&error).collect();
    let located = scored.iter().filter(|s| s.located).count();
    if located == 0 {
        return (None, None);
    }
    let mut within = WITHIN_M.to_vec();
    if let Some(r) = radius.filter(|r| !WITHIN_M.contains(r)) {
        within.push(r);
    }
    let recall =
        within.iter().map(|&d| (d.to_string(), errors.iter().filter(|&&e| e <= d).count() as f64 / located as f64));
    (ErrorStats::of(&errors), Some(recall.collect()))
}
