//! `camal match`: the wiring of a matching run. Frames flow one way:
//!
//! ```text
//! source -> pipeline (decode, cnn, regions, vlad) -> matcher -> sequence -> outputs
//! ```
//!
//! The pipeline's sink runs on this thread: each encoded frame goes to the
//! [`BlockMatcher`], whose scored queries go (through the sequence stage, when on) to
//! [`Outputs`] in frame order.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use super::Job;
use crate::cli::MatchArgs;
use crate::database::Database;
use crate::error::{Error, Result};
use crate::index::{Index, SearchParams};
use crate::matcher::{self, BlockMatcher, Candidate, Matched, Shard};
use crate::pipeline::Product;
use crate::projection::Projection;
use crate::sequence::{Observation, SequenceMatcher, SequenceResult};
use crate::sink::review::{Review, ReviewSetup};
use crate::sink::{Outcome, OutputPaths, Outputs, QueryResult, RunFacts, SequenceAnswer, Summary};
use crate::timing::FrameTimes;
use crate::vlad::Codebook;

/// Runs the command.
pub fn run(args: &MatchArgs) -> Result<()> {
    let mut job = Job::open(&args.pipeline, &args.overrides.to_config())?;
    job.preflight(true)?;
    let out = job.output_dir()?;
    let paths = if args.database.is_empty() { vec![out.join("reference.camaldb")] } else { args.database.clone() };
    let (cb, projection) = job.trained()?;
    let map = open_map(&mut job, &paths, &cb, projection.as_deref())?;
    let outcome = match_map(&job, map, &cb, projection, Feed::Log)?;
    print_summary(&outcome.summary, args.json);
    outcome.result()
}

/// A map opened for matching: one database (with its index when the pipeline has
/// `[index]`) or every shard of one.
pub enum Map {
    One {
        db: Database,
        index: Option<Arc<Index>>,
    },
    /// `catalog` names the references of all the shards, in map order.
    Shards {
        catalog: Database,
        shards: Vec<Shard>,
    },
}

/// Opens the map's files (one database, or all its shards in any order), each checked
/// to be built by this pipeline (model, layers, codebook, projection) and the shards to
/// cover the map once, contiguously.
pub fn open_map(job: &mut Job, paths: &[PathBuf], cb: &Codebook, projection: Option<&Projection>) -> Result<Map> {
    let identity = job.database_identity(cb, projection);
    let mut shards = Vec::new();
    for path in paths {
        // With an index only the candidates' rows are read: map the file and check
        // each block of rows when it is first used, instead of reading it all now.
        let mut db = if job.pipeline.index.is_some() { Database::open(path)? } else { Database::load(path)? };
        job.inputs.add(path);
        if db.storage() != job.pipeline.storage {
            // Converting reads every row: check them first.
            db.verify()?;
            db.set_storage(job.pipeline.storage);
        }
        if db.identity != identity {
            return Err(Error::Database {
                path: path.clone(),
                reason: format!(
                    "it was built by a different pipeline (model, layers, N, input size, codebook or projection \
                     differ): rebuild it with `camal index {}`.\n  database: {}\n  pipeline: {}",
                    job.pipeline.source.display(),
                    db.settings,
                    job.database_settings(cb, projection)
                ),
            });
        }
        let index = match job.pipeline.index {
            Some(_) => Some(Arc::new(super::index::load_index(path, &db)?)),
            None => None,
        };
        shards.push((path.clone(), Shard { db, index }));
    }
    if shards.len() == 1 {
        let (_, Shard { db, index }) = shards.pop().expect("one shard");
        return Ok(Map::One { db, index });
    }
    shards.sort_by_key(|(_, s)| s.db.first_row);
    let mut next = shards.first().map_or(0, |(_, s)| s.db.first_row);
    for (path, s) in &shards {
        if s.db.first_row != next {
            return Err(Error::Database {
                path: path.clone(),
                reason: format!(
                    "this shard starts at row {} of its map but the shards before it end at row {next}: \
                     give every shard of the map, once",
                    s.db.first_row
                ),
            });
        }
        next += s.db.len();
    }
    let catalog = Database::catalog(&shards.iter().map(|(_, s)| &s.db).collect::<Vec<_>>());
    Ok(Map::Shards { catalog, shards: shards.into_iter().map(|(_, s)| s).collect() })
}

/// Where a matching run's query frames come from.
pub enum Feed<'a> {
    /// The pipeline's query traverse, streamed through the encoder.
    Log,
    /// Frames encoded elsewhere (a Python encoder, a Ray actor), in frame order:
    /// `descriptors` holds one row per frame, already projected when the pipeline has a
    /// projection. No images: heatmaps only as the frames bring them, no Rerun
    /// recording.
    Encoded { frames: &'a [EncodedFrame], descriptors: &'a [f32] },
}

/// A query frame encoded elsewhere: what the outputs say of it.
#[derive(Debug, Clone, Default)]
pub struct EncodedFrame {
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

/// Matches the query frames against an opened map and writes every output.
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
        Map::One { db, index } => stream_and_report(job, &db, &db, cb, matcher.with_index(index.zip(params)), feed),
        Map::Shards { catalog, shards } => {
            let first = shards[0].db.clone();
            stream_and_report(job, &catalog, &first, cb, matcher.with_shards(shards, params), feed)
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
    let map = open_map(&mut job, paths, &cb, projection.as_deref())?;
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
    frames: &[EncodedFrame],
    descriptors: &[f32],
) -> Result<Outcome> {
    let (cb, projection) = job.trained()?;
    let mut job = job.with_output(results.to_path_buf());
    let map = open_map(&mut job, paths, &cb, projection.as_deref())?;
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

/// The search settings of a pipeline's `[index]`.
pub fn search_params(s: &crate::config::IndexSection) -> SearchParams {
    SearchParams { nprobe: s.nprobe, candidates: s.candidates }
}

/// Prints the report, or the summary as JSON.
pub fn print_summary(s: &Summary, json: bool) {
    if json {
        println!("{}", serde_json::to_string_pretty(s).unwrap_or_default());
    } else {
        print!("{}", s.report());
    }
}

/// Streams the query traverse, matches, evaluates and writes the outputs. The outputs
/// are finalised even when the stream stops part-way (damaged log, bad frame, Ctrl-C):
/// the [`Outcome`] then says what stopped it.
pub fn match_and_report(
    job: &Job,
    db: &Database,
    cb: &Arc<Codebook>,
    projection: Option<Arc<Projection>>,
    index: Option<(Arc<Index>, SearchParams)>,
) -> Result<Outcome> {
    let matcher = BlockMatcher::new(job.pipeline.top_k, matcher::BLOCK).with_projection(projection).with_index(index);
    stream_and_report(job, db, db, cb, matcher, Feed::Log)
}

/// The run itself: `db` names the references (its rows are read only when `matcher`
/// has no shards of its own), `probe` is a database whose rows time M_m.
fn stream_and_report(
    job: &Job,
    db: &Database,
    probe: &Database,
    cb: &Arc<Codebook>,
    mut matcher: BlockMatcher<QueryResult>,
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
    let gt = match &job.pipeline.ground_truth {
        Some(g) => {
            let gt = g.load()?;
            let path = match g {
                crate::config::GroundTruthSpec::File(p) => p.clone(),
                _ => job.pipeline.source.clone(),
            };
            gt.check(usize::MAX, db.traverse_len(), &path)?;
            Some(gt)
        }
        None => None,
    };
    let out = job.output_dir()?;
    // Every output is checked against every input by identity before anything is
    // written.
    for name in ["results.mcap", "matches.csv", "summary.json"] {
        job.output_file(name)?;
    }
    for t in &job.pipeline.rerun {
        if let crate::sink::RerunTarget::Save(p) = t {
            job.inputs.check(p)?;
        }
    }
    let layer_names: Vec<String> = job.spec.layers.iter().map(|l| l.name.clone()).collect();
    let review = if job.pipeline.rerun.is_empty() || query.is_none() {
        Review::default()
    } else {
        let clock = if query_path.is_dir() {
            None
        } else if job.pipeline.selection.stamp == crate::source::StampSource::Header {
            Some("header_stamp")
        } else {
            Some("log_time")
        };
        Review::open(
            &job.pipeline.rerun,
            &*job.reference()?,
            ReviewSetup {
                layer_names: &layer_names,
                shapes: job.spec.layer_shapes(),
                expected_queries: query.as_ref().and_then(|q| q.len_hint()).unwrap_or(1),
                clock,
                has_truth: gt.is_some(),
            },
        )?
    };
    let p = &job.pipeline;
    let paths = OutputPaths {
        dir: out.clone(),
        mcap_metadata: p.write_mcap.then(|| job.metadata(cb, db)),
        attention: p.attention,
        copy_input: p.copy_input.then(|| (query_path.clone(), p.selection.topics.clone())),
    };
    let sequence = p.sequence.as_ref().map(|params| Sequencer {
        stage: SequenceMatcher::new(params, db.len(), p.top_k),
        waiting: VecDeque::with_capacity(params.lag + matcher::BLOCK + 1),
        answers: Vec::new(),
        sparse: Vec::new(),
    });
    let mut down = Downstream { db, sequence, outputs: Outputs::open(paths, db, gt, job.spec.layer_shapes(), review)? };
    let started = Instant::now();
    let (res, skipped) = match (&query, feed) {
        (Some(query), Feed::Log) => job.stream(&**query, &|_| true, Product::Descriptor(cb.clone()), "query", |item| {
            down.outputs.query(item)?;
            let f = &item.frame;
            let tag = QueryResult {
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
                let tag = QueryResult {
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
        res = Err(Error::Damaged {
            path: query_path.clone(),
            frames: stats.frames,
            reason: format!("{} damaged chunk(s) skipped, nothing from them used: {}", damage.len(), damage.join("; ")),
        });
    }
    let wall_s = started.elapsed().as_secs_f64();
    let facts = RunFacts {
        wall_s,
        match_per_reference: match_per_reference(probe),
        skipped_frames: skipped,
        descriptor_floats: db.dim,
        model: format!("{} ({})", job.model.spec.name, job.model.identity),
        pipeline: job.pipeline.source.display().to_string(),
        sequence: p.sequence.as_ref().and_then(|s| serde_json::to_value(s).ok()),
    };
    down.outputs.finish(res, facts)
}

/// What follows the matcher: the sequence stage (when on), then the outputs.
struct Downstream<'a> {
    db: &'a Database,
    sequence: Option<Sequencer>,
    outputs: Outputs<'a>,
}

/// The sequence stage with the queries whose answers it has not given yet (`lag` of
/// them at most), so the outputs still receive every query in frame order.
struct Sequencer {
    stage: SequenceMatcher,
    waiting: VecDeque<QueryResult>,
    answers: Vec<SequenceResult>,
    /// An index's candidates as the sequence stage takes them.
    sparse: Vec<(usize, f32)>,
}

impl Downstream<'_> {
    /// A scored query from the matcher.
    fn matched(&mut self, m: Matched<'_, QueryResult>) -> Result<()> {
        let Matched { mut tag, scores, candidates, top, ms } = m;
        if !scores.is_empty() {
            self.outputs.scores(tag.seq, scores);
        } else {
            self.outputs.candidates(tag.seq, candidates);
        }
        tag.times.matching = ms;
        // Answers name references by their position in the reference traverse, which
        // differs from the database row when reference frames were skipped.
        let db = self.db;
        tag.image_top.extend(top.iter().map(|c| Candidate { reference: db.frame_index(c.reference), score: c.score }));
        let Some(s) = &mut self.sequence else {
            return self.outputs.push(&tag);
        };
        let t = Instant::now();
        if scores.is_empty() {
            s.sparse.clear();
            s.sparse.extend(candidates.iter().map(|c| (c.reference, c.score)));
            s.stage.push(Observation::Candidates(&s.sparse), &mut s.answers);
        } else {
            s.stage.push(Observation::Row(scores), &mut s.answers);
        }
        tag.times.sequence = crate::timing::ms_since(t);
        s.waiting.push_back(tag);
        self.emit()
    }

    /// The end of the stream: the last `lag` answers.
    fn finish(&mut self) -> Result<()> {
        if let Some(s) = &mut self.sequence {
            s.stage.finish(&mut s.answers);
        }
        self.emit()
    }

    /// Hands the queries whose sequence answers are final to the outputs, in order.
    fn emit(&mut self) -> Result<()> {
        let db = self.db;
        let Some(s) = &mut self.sequence else { return Ok(()) };
        for a in s.answers.drain(..) {
            let Some(mut q) = s.waiting.pop_front() else { break };
            q.sequence = Some(SequenceAnswer {
                reference: db.frame_index(a.reference),
                confidence: a.confidence,
                top: a.top.iter().map(|&(r, score)| Candidate { reference: db.frame_index(r), score }).collect(),
            });
            self.outputs.push(&q)?;
        }
        Ok(())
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
