//! `camal match`: encode a query traverse, match it against a database, evaluate,
//! write `matches.csv` and `summary.json`.

use std::sync::Arc;
use std::time::Instant;

use super::Job;
use crate::cli::MatchArgs;
use crate::database::Database;
use crate::error::{Error, Result};
use crate::eval::evaluate;
use crate::matcher::{self, match_all};
use crate::output::{median, write_matches_csv, QueryResult, Summary, Timing};
use crate::vlad::Codebook;

/// Runs the command.
pub fn run(args: &MatchArgs) -> Result<()> {
    let job = Job::open(&args.pipeline, &args.overrides.to_config())?;
    let out = job.output_dir()?;
    let db_path = args.database.clone().unwrap_or_else(|| out.join("reference.camaldb"));
    let db = Database::load(&db_path)?;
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
    let summary = match_and_report(&job, &db, &cb)?;
    print_summary(&summary, args.json);
    Ok(())
}

/// Prints the report, or the summary as JSON.
pub fn print_summary(s: &Summary, json: bool) {
    if json {
        println!("{}", serde_json::to_string_pretty(s).unwrap_or_default());
    } else {
        print!("{}", s.report());
    }
}

/// Encodes the query traverse, matches, evaluates and writes the outputs.
pub fn match_and_report(job: &Job, db: &Database, cb: &Arc<Codebook>) -> Result<Summary> {
    if db.is_empty() {
        return Err(Error::Invalid("the reference database is empty".into()));
    }
    let query = job.query()?;
    let gt = match &job.pipeline.ground_truth {
        Some(g) => {
            let gt = g.load()?;
            let path = match g {
                crate::config::GroundTruthSpec::File(p) => p.clone(),
                _ => job.pipeline.source.clone(),
            };
            gt.check(query.len(), db.len(), &path)?;
            Some(gt)
        }
        None => None,
    };
    let dim = cb.descriptor_len();
    let mut descriptors = Vec::with_capacity(query.len() * dim);
    let mut stamps = Vec::with_capacity(query.len());
    let times = job.encode(&query, cb, "query", |e| {
        descriptors.extend_from_slice(&e.data);
        stamps.push(e.stamp_ns);
    })?;

    // Queries are all known here, so they are scored as one batched GEMM. M_m is
    // measured on the single-query path, the paper's per-comparison figure.
    let top = match_all(db, &descriptors, job.pipeline.top_k);
    let mut scores = Vec::new();
    let probes = stamps.len().min(20);
    let t = Instant::now();
    for q in 0..probes {
        matcher::score_one(db, &descriptors[q * dim..(q + 1) * dim], &mut scores);
    }
    let per_ref = t.elapsed().as_secs_f64() * 1e3 / (probes.max(1) * db.len()) as f64;

    let results: Vec<QueryResult> = top
        .into_iter()
        .enumerate()
        .map(|(i, t)| QueryResult { query_index: i, query_stamp_ns: stamps[i], top: t })
        .collect();
    let out = job.output_dir()?;
    write_matches_csv(&out.join("matches.csv"), &results, &db.stamps_ns)?;

    let metrics = gt.as_ref().map(|gt| {
        let ranked: Vec<Vec<usize>> = results.iter().map(|r| r.top.iter().map(|c| c.reference).collect()).collect();
        let best: Vec<f64> = results.iter().map(|r| r.top[0].score as f64).collect();
        evaluate(&ranked, &best, db.len(), gt)
    });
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
    };
    let mut summary = Summary::new(results.len(), db.len(), metrics.as_ref(), timing);
    summary.frames_per_second = results.len() as f64 / times.wall_s.max(1e-9);
    summary.descriptor_floats = dim;
    summary.model = format!("{} ({})", job.model.spec.name, job.model.identity);
    summary.pipeline = job.pipeline.source.display().to_string();
    summary.write(&out.join("summary.json"))?;
    Ok(summary)
}
