//! `camal match`: stream a query traverse through the pipeline, match each frame
//! against a database, evaluate, and write `matches.csv`, `results.mcap` and
//! `summary.json`.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use super::{Job, Times};
use crate::cli::MatchArgs;
use crate::database::Database;
use crate::error::{Error, Result};
use crate::eval::{evaluate, GroundTruth};
use crate::matcher::{self, Candidate};
use crate::pipeline::{FrameTimes, Item, Product};
use crate::sink::attention::AttentionRenderer;
use crate::sink::csv::{MatchesCsv, QueryResult};
use crate::sink::mcap::{MatchMessage, McapSink, TimingMessage, TopEntry};
use crate::sink::review::{MatchView, Review};
use crate::sink::{median, Summary, Timing};
use crate::source::McapLog;
use crate::vlad::Codebook;

/// Runs the command.
pub fn run(args: &MatchArgs) -> Result<()> {
    let job = Job::open(&args.pipeline, &args.overrides.to_config())?;
    let out = job.output_dir()?;
    let db_path = args.database.clone().unwrap_or_else(|| out.join("reference.camaldb"));
    let mut db = Database::load(&db_path)?;
    db.set_storage(job.pipeline.storage);
    let cb = Arc::new(job.codebook()?);
    if db.identity != job.database_identity(&cb) {
        return Err(Error::Database {
            path: db_path,
            reason: format!(
                "it was built by a different pipeline (model, layers, N, input size or codebook differ): \
                 rebuild it with `camal index {}`.\n  database: {}\n  pipeline: {}",
                args.pipeline.display(),
                db.settings,
                job.spec.settings(cb.words, &cb.identity).json()
            ),
        });
    }
    let (summary, res) = match_and_report(&job, &db, &cb)?;
    print_summary(&summary, args.json);
    res
}

/// Prints the report, or the summary as JSON.
pub fn print_summary(s: &Summary, json: bool) {
    if json {
        println!("{}", serde_json::to_string_pretty(s).unwrap_or_default());
    } else {
        print!("{}", s.report());
    }
}

/// Query frames waiting to be matched as one GEMM block.
struct Pending {
    seq: usize,
    index: usize,
    stamp_ns: i64,
    name: String,
    times: FrameTimes,
}

/// Everything the sink writes to, per query.
struct Writers<'a> {
    db: &'a Database,
    gt: Option<&'a GroundTruth>,
    top_k: usize,
    csv: MatchesCsv,
    mcap: Option<McapSink>,
    review: Review,
    results: Vec<QueryResult>,
    times: Times,
    match_ms: Vec<f64>,
    block: Vec<f32>,
    pending: Vec<Pending>,
    scores: Vec<f32>,
    order: Vec<u32>,
    top: Vec<Candidate>,
}

/// Queries are matched in blocks of this many: one pass over the database per block
/// instead of per query (the database is far larger than the caches), while memory
/// stays bounded whatever the length of the query log.
const BLOCK: usize = 32;

impl Writers<'_> {
    fn push(&mut self, item: &Item) -> Result<()> {
        self.block.extend_from_slice(&item.descriptor);
        let f = &item.frame;
        self.pending.push(Pending {
            seq: item.seq,
            index: f.index,
            stamp_ns: f.stamp_ns,
            name: f.name.clone(),
            times: item.times,
        });
        if self.pending.len() == BLOCK {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let t = Instant::now();
        matcher::score_many(self.db, &self.block, &mut self.scores);
        let per_query = t.elapsed().as_secs_f64() * 1e3 / self.pending.len() as f64;
        let refs = self.db.len();
        for (i, p) in std::mem::take(&mut self.pending).into_iter().enumerate() {
            matcher::top_k(&self.scores[i * refs..(i + 1) * refs], self.top_k, &mut self.order, &mut self.top);
            let r = QueryResult { query_index: p.index, query_stamp_ns: p.stamp_ns, top: self.top.clone() };
            self.csv.write(&r, &self.db.stamps_ns)?;
            let best = r.top[0];
            if let Some(m) = &mut self.mcap {
                let log_time = p.stamp_ns.max(0) as u64;
                let msg = MatchMessage {
                    query_index: p.index,
                    query_stamp_ns: p.stamp_ns,
                    source_topic: &p.name,
                    reference_index: best.reference,
                    reference_stamp_ns: self.db.stamps_ns[best.reference],
                    reference_name: &self.db.names[best.reference],
                    score: best.score,
                    top: r
                        .top
                        .iter()
                        .map(|c| TopEntry {
                            reference_index: c.reference,
                            reference_stamp_ns: self.db.stamps_ns[c.reference],
                            score: c.score,
                        })
                        .collect(),
                    correct: self.gt.map(|g| g.is_correct(p.index, best.reference)),
                };
                m.write_match(&msg, log_time)?;
                let t = &p.times;
                let tm = TimingMessage {
                    query_index: p.index,
                    decode: t.decode,
                    cnn: t.cnn,
                    regions: t.regions,
                    vlad: t.vlad,
                    match_ms: per_query,
                    queued: t.queued,
                };
                m.write_timing(&tm, log_time)?;
            }
            if self.review.is_active() {
                let runner_up = r.top.get(1).map(|c| c.score).unwrap_or(f32::NAN);
                let correct = self.gt.map(|g| g.is_correct(p.index, best.reference));
                let row = &self.scores[i * refs..(i + 1) * refs];
                let view = MatchView {
                    seq: p.seq,
                    stamp_ns: p.stamp_ns,
                    best: best.reference,
                    score: best.score,
                    runner_up,
                    correct,
                    scores: row,
                };
                self.review.matched(&view, &p.times, per_query)?;
            }
            self.times.push(&p.times);
            self.match_ms.push(per_query);
            self.results.push(r);
        }
        self.block.clear();
        Ok(())
    }
}

/// Streams the query traverse, matches, evaluates and writes the outputs. The outputs
/// are finalised even when the pass fails part-way (damaged log, bad frame, Ctrl-C):
/// the summary is returned with the pass's error, for the caller to report after it.
pub fn match_and_report(job: &Job, db: &Database, cb: &Arc<Codebook>) -> Result<(Summary, Result<()>)> {
    if db.is_empty() {
        return Err(Error::Invalid("the reference database is empty".into()));
    }
    let query_path = job.query_path()?.to_path_buf();
    let query = job.query()?;
    let gt = match &job.pipeline.ground_truth {
        Some(g) => {
            let gt = g.load()?;
            let path = match g {
                crate::config::GroundTruthSpec::File(p) => p.clone(),
                _ => job.pipeline.source.clone(),
            };
            gt.check(usize::MAX, db.len(), &path)?;
            Some(gt)
        }
        None => None,
    };
    let out = job.output_dir()?;
    let mcap_path = out.join("results.mcap");
    if query_path.canonicalize().ok() == mcap_path.canonicalize().ok() {
        return Err(Error::Invalid(format!("{}: refusing to overwrite the input log", mcap_path.display())));
    }
    let mcap = if job.pipeline.write_mcap { Some(McapSink::create(&mcap_path, job.metadata(cb, db))?) } else { None };
    let layer_names: Vec<String> = job.spec.layers.iter().map(|l| l.name.clone()).collect();
    let review = if job.pipeline.rerun.is_empty() {
        Review::default()
    } else {
        Review::open(
            &job.pipeline.rerun,
            &*job.reference()?,
            &layer_names,
            job.spec.layer_shapes(),
            query.len_hint().unwrap_or(1),
        )?
    };
    let mut w = Writers {
        db,
        gt: gt.as_ref(),
        top_k: job.pipeline.top_k,
        csv: MatchesCsv::create(&out.join("matches.csv"))?,
        mcap,
        review,
        results: Vec::new(),
        times: Times::default(),
        match_ms: Vec::new(),
        block: Vec::with_capacity(BLOCK * cb.descriptor_len()),
        pending: Vec::with_capacity(BLOCK),
        scores: Vec::new(),
        order: Vec::new(),
        top: Vec::new(),
    };
    let mut renderer = AttentionRenderer::new();
    let mut jpeg = Vec::new();
    let shapes = job.spec.layer_shapes().to_vec();
    let attention = job.pipeline.attention && w.mcap.is_some();
    let (res, skipped) = job.stream(&*query, &|_| true, Product::Descriptor(cb.clone()), "query", |item| {
        w.review.query(item)?;
        if attention {
            let layers: Vec<_> = item.layers.iter().collect();
            renderer.render_jpeg(&item.frame, &layers, &shapes, &mut jpeg)?;
            if let Some(m) = &mut w.mcap {
                m.write_attention(&jpeg, item.frame.stamp_ns, "camera")?;
            }
        }
        w.push(item)
    });
    // Whatever happened, match what was encoded and finalise every output.
    let flushed = w.flush();
    let wall_s = res.as_ref().map(|s| s.wall_s).unwrap_or(0.0);

    let mut probe = Vec::new();
    let probes = w.results.len().min(16);
    let t = Instant::now();
    // M_m: the single-query path (one descriptor against every reference), the
    // paper's per-comparison figure; the batched path is what the run used.
    for q in 0..probes {
        matcher::score_one(db, &db.descriptor_f32(q % db.len()), &mut probe);
    }
    let per_ref = if probes > 0 { t.elapsed().as_secs_f64() * 1e3 / (probes * db.len()) as f64 } else { 0.0 };

    let metrics = gt.as_ref().filter(|_| !w.results.is_empty()).map(|gt| {
        let ranked: Vec<Vec<usize>> = w.results.iter().map(|r| r.top.iter().map(|c| c.reference).collect()).collect();
        let best: Vec<f64> = w.results.iter().map(|r| r.top[0].score as f64).collect();
        let index_gt = remap(gt, &w.results);
        evaluate(&ranked, &best, db.len(), &index_gt)
    });
    let times = &w.times;
    let (cnn, regions, vlad) = (median(&times.cnn), median(&times.regions), median(&times.vlad));
    let encode = cnn + regions + vlad;
    let timing = Timing {
        cnn,
        regions,
        vlad,
        encode,
        match_per_reference: per_ref,
        retrieval: encode + per_ref * db.len() as f64,
        decode: median(&times.decode),
        queued: median(&times.queued),
    };
    let mut summary = Summary::new(w.results.len(), db.len(), metrics.as_ref(), timing);
    summary.frames_per_second = if wall_s > 0.0 { w.results.len() as f64 / wall_s } else { 0.0 };
    summary.descriptor_floats = cb.descriptor_len();
    summary.model = format!("{} ({})", job.model.spec.name, job.model.identity);
    summary.pipeline = job.pipeline.source.display().to_string();
    summary.skipped_frames = skipped;
    if let Err(e @ Error::Damaged { .. }) = &res {
        summary.input_damage = Some(e.to_string());
    }
    let csv_done = w.csv.finish();
    let mut mcap_done = Ok(());
    if let Some(mut m) = w.mcap.take() {
        if job.pipeline.copy_input {
            if let Ok(log) = McapLog::open_all(&query_path) {
                let topics = (!job.pipeline.selection.topics.is_empty()).then_some(&job.pipeline.selection.topics[..]);
                if let Err(e) = m.copy_log(&log, topics) {
                    eprintln!("warning: copying the input log stopped: {e}");
                }
            }
        }
        let mut meta = BTreeMap::new();
        meta.insert("summary".to_string(), serde_json::to_string(&summary).unwrap_or_default());
        mcap_done = m.finish(meta);
    }
    let review_done = std::mem::take(&mut w.review).finish(metrics.as_ref().map(|m| &m.curve), &summary.markdown());
    summary.write(&out.join("summary.json"))?;
    review_done?;
    csv_done?;
    mcap_done?;
    flushed?;
    Ok((summary, res.map(|_| ())))
}

/// Ground truth is keyed by query frame index; results are in stream order, which
/// differs when frames were skipped. Re-key by result position.
fn remap(gt: &GroundTruth, results: &[QueryResult]) -> GroundTruth {
    match gt {
        GroundTruth::Tolerance(_) if results.iter().enumerate().all(|(i, r)| r.query_index == i) => gt.clone(),
        _ => {
            // Expand to explicit lists of what is correct for each result's own index.
            let lists = results
                .iter()
                .map(|r| match gt {
                    GroundTruth::Tolerance(t) => (r.query_index.saturating_sub(*t)..=r.query_index + t).collect(),
                    GroundTruth::Lists(l) => l.get(r.query_index).cloned().unwrap_or_default(),
                })
                .collect();
            GroundTruth::Lists(lists)
        }
    }
}
