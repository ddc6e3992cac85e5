//! A matching run, from the query source to every output. Frames flow one way:
//!
//! ```text
//! source -> pipeline (decode, cnn, regions, vlad) -> matcher -> sequence -> outputs
//! ```
//!
//! The pipeline's sink runs on this thread: each encoded frame goes to the
//! [`BlockMatcher`], whose scored queries go (through the sequence stage, when on) to
//! [`Outputs`] in frame order. `camal run`, `camal match` and the Python bindings all
//! run it through [`match_map`].

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::database::Database;
use crate::error::{Error, Result};
use crate::files::names;
use crate::job::Job;
use crate::map::{self, search_params, Map};
use crate::matcher::{self, BlockMatcher, Candidate, Matched, Search};
use crate::pipeline::Product;
use crate::positions::RunPositions;
use crate::projection::Projection;
use crate::sequence::SequenceStage;
use crate::sink::review::{RecordingSetup, RerunRecordings};
use crate::sink::{Answer, AnswerSink, Outcome, OutputPaths, Outputs, QueryFrame, RunFacts};
use crate::timing::FrameTimes;
use crate::vlad::Codebook;

/// Where a matching run's query frames come from.
pub enum Feed<'a> {
    /// The pipeline's query traverse, streamed through the encoder.
    Log,
    /// Frames encoded elsewhere (a Python encoder, a Ray actor), in frame order:
    /// `descriptors` holds one row per frame, already projected when the pipeline has a
    /// projection. No images: heatmaps only as the frames bring them, no Rerun
    /// recording.
    Encoded { frames: &'a [EncodedElsewhere], descriptors: &'a [f32] },
}

/// A query frame encoded elsewhere: what the outputs say of it.
#[derive(Debug, Clone, Default)]
pub struct EncodedElsewhere {
    /// Position in the traverse.
    pub index: usize,
    pub stamp_ns: i64,
    /// Topic or file name.
    pub name: String,
    /// The encoder's stage times (decode, cnn, regions, vlad).
    pub times: FrameTimes,
    /// Its attention heatmap as `results.mcap` carries it (JPEG; empty: none).
    pub attention: Vec<u8>,
}

/// Matches the query frames against an opened map, evaluates, and writes every
/// output. The outputs are finalised even when the stream stops part-way (damaged log,
/// bad frame, Ctrl-C): the [`Outcome`] then says what stopped it.
pub fn match_map(
    job: &Job,
    map: Map,
    cb: &Arc<Codebook>,
    projection: Option<Arc<Projection>>,
    feed: Feed<'_>,
) -> Result<Outcome> {
    let params = job.pipeline.index.as_ref().map(search_params);
    // Encoded frames come projected already.
    let projection = if matches!(feed, Feed::Log) { projection } else { None };
    let matcher = BlockMatcher::new(job.pipeline.top_k, matcher::BLOCK).with_projection(projection);
    match map {
        Map::One { db, index } => {
            let search = index.zip(params).map_or(Search::Exact, |(ix, p)| Search::Index(ix, p));
            stream_and_report(job, &db, &db, cb, matcher.with_search(search), feed)
        }
        Map::Shards { catalog, shards } => {
            let first = shards[0].db.clone();
            stream_and_report(job, &catalog, &first, cb, matcher.with_search(Search::Shards { shards, params }), feed)
        }
    }
}

/// `camal match --query` with the outputs in `results` (matches.csv, results.mcap,
/// summary.json) and the map's files `paths`: the whole streaming pipeline on the job's
/// query traverse, with `job`'s codebook and projection read from its output directory
/// (the map's). What a Ray worker runs for one log.
pub fn match_log(job: Job, paths: &[PathBuf], results: &Path) -> Result<Outcome> {
    let (cb, projection) = job.trained()?;
    // Checked and locked is the results directory: runs of other logs read the map's
    // directory at the same time.
    let mut job = job.with_output(results.to_path_buf());
    job.preflight(true)?;
    let map = map::open(&mut job, paths, &cb, projection.as_deref())?;
    match_map(&job, map, &cb, projection, Feed::Log)
}

/// `camal match` on frames encoded elsewhere ([`Feed::Encoded`]): the map's files
/// `paths`, the outputs in `results` (matches.csv, results.mcap, summary.json), the
/// same answers and files as `camal match` on the pipeline's query traverse. `job`'s
/// codebook and projection are read from its output directory (the map's).
pub fn match_encoded(
    job: Job,
    paths: &[PathBuf],
    results: &Path,
    frames: &[EncodedElsewhere],
    descriptors: &[f32],
) -> Result<Outcome> {
    let (cb, projection) = job.trained()?;
    let mut job = job.with_output(results.to_path_buf());
    let map = map::open(&mut job, paths, &cb, projection.as_deref())?;
    let dim = match &map {
        Map::One { db, .. } | Map::Shards { catalog: db, .. } => db.dim,
    };
    if descriptors.len() != frames.len() * dim {
        return Err(Error::Usage(format!(
            "{} frames but {} descriptor floats: the map takes {dim} per frame",
            frames.len(),
            descriptors.len()
        )));
    }
    match_map(&job, map, &cb, projection, Feed::Encoded { frames, descriptors })
}

/// The run itself: `db` names the references (its rows are read only when `matcher`
/// has no shards of its own), `probe` is a database whose rows time M_m.
fn stream_and_report(
    job: &Job,
    db: &Database,
    probe: &Database,
    cb: &Arc<Codebook>,
    mut matcher: BlockMatcher<Answer>,
    feed: Feed<'_>,
) -> Result<Outcome> {
    if db.is_empty() {
        return Err(Error::Database { path: "the reference database".into(), reason: "it is empty".into() });
    }
    let query_path = job.query_path()?.to_path_buf();
    // Encoded frames come with no source to open (their log may be remote).
    let query = match feed {
        Feed::Log => Some(job.query()?),
        Feed::Encoded { .. } => None,
    };
    let radius = match &job.pipeline.ground_truth {
        Some(crate::config::GroundTruthSpec::Radius { radius_m, max_yaw_deg }) => Some((*radius_m, *max_yaw_deg)),
        _ => None,
    };
    let gt = match &job.pipeline.ground_truth {
        Some(g) => {
            let gt = g.load()?;
            let path = match g {
                crate::config::GroundTruthSpec::File(p) => p.clone(),
                _ => job.pipeline.source.clone(),
            };
            let queries = match &feed {
                Feed::Log => query.as_ref().and_then(|q| q.len_hint()),
                Feed::Encoded { frames, .. } => frames.iter().map(|f| f.index + 1).max(),
            };
            // By radius the rows come with the queries' positions.
            if !matches!(g, crate::config::GroundTruthSpec::Radius { .. }) {
                for w in gt.check(queries, db.traverse_len(), &path)? {
                    eprintln!("warning: {w}");
                }
            }
            Some(gt)
        }
        None => None,
    };
    let positions = match &job.pipeline.poses {
        Some(settings) => {
            let reference = job.pose_reference()?;
            let mut stamps = vec![-1; db.traverse_len()];
            for row in 0..db.len() {
                stamps[db.frame_index(row)] = db.stamps_ns[row];
            }
            let cell = radius.map_or(10.0, |(r, _)| r);
            Some(RunPositions::open(
                settings,
                reference,
                &query_path,
                job.pipeline.selection.stamp,
                &stamps,
                job.pipeline.selection.every,
                cell,
            )?)
        }
        None => None,
    };
    let spacing = positions.as_ref().and_then(RunPositions::spacing_m);
    let out = job.output_dir()?;
    // Every output is checked against every input by identity before anything is
    // written.
    for name in [names::RESULTS, names::MATCHES, names::SUMMARY] {
        job.output_file(name)?;
    }
    for t in &job.pipeline.rerun {
        if let crate::sink::RerunTarget::Save(p) = t {
            job.inputs.check(p)?;
        }
    }
    let layer_names: Vec<String> = job.spec.layers.iter().map(|l| l.name.clone()).collect();
    let review = if job.pipeline.rerun.is_empty() || query.is_none() {
        RerunRecordings::default()
    } else {
        let clock = if query_path.is_dir() {
            None
        } else if job.pipeline.selection.stamp == crate::source::StampSource::Header {
            Some("header_stamp")
        } else {
            Some("log_time")
        };
        RerunRecordings::open(
            &job.pipeline.rerun,
            &*job.reference()?,
            RecordingSetup {
                layer_names: &layer_names,
                shapes: job.spec.layer_shapes(),
                expected_queries: query.as_ref().and_then(|q| q.len_hint()).unwrap_or(1),
                clock,
                has_truth: gt.is_some(),
                route: positions.as_ref().map(RunPositions::route).unwrap_or_default(),
            },
        )?
    };
    let p = &job.pipeline;
    let paths = OutputPaths {
        dir: out.clone(),
        mcap_metadata: p.write_mcap.then(|| job.metadata(cb, db)),
        attention: p.attention,
        copy_input: p.copy_input.then(|| {
            // The query's own positions go beside the answers', so a map shows both.
            let mut topics = p.selection.topics.clone();
            if let (false, Some(crate::positions::PoseInput::Topic(t))) =
                (topics.is_empty(), p.poses.as_ref().map(|s| &s.query))
            {
                topics.push(t.clone());
            }
            (query_path.clone(), topics)
        }),
    };
    let mut sequence = p.sequence.as_ref().map(|params| {
        SequenceStage::new(params, db.len(), p.top_k, matcher::BLOCK)
            .with_drives(&db.drive_starts())
            .with_links(&crate::map::drive_links(db))
    });
    if let Some(odo) = p.sequence.as_ref().and_then(|s| s.odometry.as_ref()) {
        let spacing = spacing.ok_or_else(|| Error::Config {
            path: p.source.clone(),
            reason: "[sequence] odometry needs the reference's positions, for how far apart its places are: add \
                     [poses] (with at least two reference frames a distance apart)"
                .into(),
        })?;
        let max_places =
            2.0 * p.sequence.as_ref().map_or(4.0, |s| s.speeds.iter().fold(1.0f32, |m, &v| m.max(v))) as f64;
        let max_gap = p.poses.as_ref().map_or(crate::positions::MAX_GAP_S, |s| s.max_gap_s);
        let odometry = crate::positions::Odometry::open(
            &crate::positions::PoseInput::parse(odo),
            &query_path,
            p.selection.stamp,
            max_gap,
            p.selection.every,
            spacing,
            max_places,
        )?;
        sequence = sequence.map(|stage| stage.with_odometry(odometry));
    }
    let mut outputs = Outputs::open(paths, db, gt, job.spec.layer_shapes(), review)?;
    if let Some(p) = positions {
        outputs = outputs.with_positions(p, radius)?;
    }
    let mut down = AnswerChain { db, sequence, outputs };
    let started = Instant::now();
    let (res, skipped) = match (&query, feed) {
        (Some(query), Feed::Log) => job.stream(&**query, &|_| true, Product::Descriptor(cb.clone()), "query", |item| {
            down.outputs.query(&QueryFrame { seq: item.seq, frame: &item.frame, layers: &item.layers })?;
            let f = &item.frame;
            let tag = Answer {
                seq: item.seq,
                query_index: f.index,
                query_stamp_ns: f.stamp_ns,
                source: f.name.clone(),
                times: item.times,
                ..Default::default()
            };
            matcher.push(db, &item.descriptor, tag, &mut |m| down.matched(m))
        }),
        (_, Feed::Encoded { frames, descriptors }) => {
            let mut pushed = Ok(());
            let interrupt = &job.pipeline.runtime.interrupt;
            for (seq, (f, d)) in frames.iter().zip(descriptors.chunks_exact(db.dim)).enumerate() {
                if interrupt.load(std::sync::atomic::Ordering::Relaxed) {
                    pushed = Err(Error::Interrupted { frames: seq });
                    break;
                }
                if !f.attention.is_empty() {
                    if let Err(e) = down.outputs.attention(&f.attention, f.stamp_ns) {
                        pushed = Err(e);
                        break;
                    }
                }
                let tag = Answer {
                    seq,
                    query_index: f.index,
                    query_stamp_ns: f.stamp_ns,
                    source: f.name.clone(),
                    times: f.times,
                    ..Default::default()
                };
                if let Err(e) = matcher.push(db, d, tag, &mut |m| down.matched(m)) {
                    pushed = Err(e);
                    break;
                }
            }
            let stats = crate::pipeline::Stats { frames: frames.len(), wall_s: started.elapsed().as_secs_f64() };
            (pushed.map(|_| stats), 0)
        }
        // A log feed always opens its query above.
        (None, Feed::Log) => (Ok(crate::pipeline::Stats::default()), 0),
    };
    // Whatever happened, match what was encoded and finalise every output.
    let flushed = matcher.flush(db, &mut |m| down.matched(m)).and_then(|_| down.finish());
    let mut res = match (res, flushed) {
        (Err(e), _) | (Ok(_), Err(e)) => Err(e),
        (Ok(s), Ok(())) => Ok(s),
    };
    let damage = query.as_ref().map(|q| q.damage()).unwrap_or_default();
    if let (Ok(stats), false) = (&res, damage.is_empty()) {
        res = Err(Error::DamageSkipped {
            path: query_path.clone(),
            frames: stats.frames,
            reason: format!("{} damaged chunk(s) skipped, nothing from them used: {}", damage.len(), damage.join("; ")),
        });
    }
    let wall_s = started.elapsed().as_secs_f64();
    let mut sequence = p.sequence.as_ref().and_then(|s| serde_json::to_value(s).ok());
    if let (Some(o), Some(serde_json::Value::Object(m))) =
        (down.sequence.as_ref().and_then(|s| s.odometry()), &mut sequence)
    {
        // Frames whose odometry was missing or jumped went by the motion model alone.
        m.insert("odometry_frames".into(), serde_json::json!({"used": o.used, "of": o.frames}));
        if o.used + o.used / 9 < o.frames {
            eprintln!(
                "warning: {}: the odometry served {} of {} frames (it stops, jumps or is missing for the others, \
                 which the sequence stage follows without it)",
                o.source(),
                o.used,
                o.frames
            );
        }
    }
    let facts = RunFacts {
        wall_s,
        match_per_reference: match_per_reference(probe),
        skipped_frames: skipped,
        descriptor_floats: db.dim,
        model: format!("{} ({})", job.model.spec.name, job.model.identity),
        pipeline: job.pipeline.source.display().to_string(),
        sequence,
    };
    down.outputs.finish(res, facts)
}

/// What follows the matcher, in the order an answer takes: the sequence stage (when
/// on), then the outputs.
struct AnswerChain<'a> {
    db: &'a Database,
    sequence: Option<SequenceStage>,
    outputs: Outputs<'a>,
}

impl AnswerChain<'_> {
    /// A scored query from the matcher.
    fn matched(&mut self, m: Matched<'_, Answer>) -> Result<()> {
        let Matched { tag: mut answer, scores, candidates, top, ms, query } = m;
        if !scores.is_empty() {
            self.outputs.scores(answer.seq, scores);
        } else {
            self.outputs.candidates(answer.seq, candidates);
        }
        answer.times.matching = ms;
        // Answers name references by their position in the reference traverse, which
        // differs from the database row when reference frames were skipped.
        let db = self.db;
        answer
            .image_top
            .extend(top.iter().map(|c| Candidate { reference: db.frame_index(c.reference), score: c.score }));
        let outputs = &mut self.outputs;
        match &mut self.sequence {
            None => outputs.answer(&answer),
            Some(s) => {
                // The belief's own places scored exactly from the map (a damaged row is
                // the run's error, as it is when a candidate's is).
                let mut failed = None;
                let mut score = |rows: &[usize], out: &mut Vec<f32>| {
                    if let Err(e) = matcher::score_rows(db, query, rows, out) {
                        failed.get_or_insert(e);
                    }
                };
                let scorer: Option<crate::sequence::Scorer<'_>> = db.has_rows().then_some(&mut score);
                s.push(answer, scores, candidates, scorer, &|row| db.frame_index(row), outputs)?;
                failed.map_or(Ok(()), Err)
            }
        }
    }

    /// The end of the stream: the sequence stage's last `lag` answers.
    fn finish(&mut self) -> Result<()> {
        let db = self.db;
        let outputs = &mut self.outputs;
        match &mut self.sequence {
            None => Ok(()),
            Some(s) => s.finish(&|row| db.frame_index(row), outputs),
        }
    }
}

/// M_m: the single-query path (one descriptor against every reference), the paper's
/// per-comparison figure; the batched path is what the run used. Timed on at most
/// `PROBE_ROWS` references: a mapped map searched through its index must not be read
/// whole (made resident) for a timing.
fn match_per_reference(db: &Database) -> f64 {
    const PROBE_ROWS: usize = 20_000;
    let sample;
    let db = if db.len() > PROBE_ROWS {
        sample = db.slice(0..PROBE_ROWS);
        &sample
    } else {
        db
    };
    let probes = 16.min(db.len());
    let mut scores = Vec::new();
    let t = Instant::now();
    for q in 0..probes {
        matcher::score_one(db, &db.descriptor_f32(q % db.len()), &mut scores);
    }
    if probes > 0 {
        t.elapsed().as_secs_f64() * 1e3 / (probes * db.len()) as f64
    } else {
        0.0
    }
}
