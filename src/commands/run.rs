//! `camal run`: the main job. Codebook (trained on the reference traverse unless the
//! pipeline names one), reference database, then `match`.

use std::sync::Arc;

use super::index;
use super::match_::{match_and_report, print_summary, search_params};
use super::Job;
use crate::cli::RunArgs;
use crate::error::Result;

/// Runs the command.
pub fn run(args: &RunArgs) -> Result<()> {
    let job = Job::open(&args.pipeline, &args.overrides.to_config())?;
    job.preflight(true)?;
    let out = job.output_dir()?;
    let cb = Arc::new(job.codebook()?);
    let projection = job.projection(&cb)?;
    let db_path = job.output_file("reference.camaldb")?;
    let mut db = job.database(&cb, projection.as_ref(), &db_path)?;
    db.set_storage(job.pipeline.storage);
    let index = match &job.pipeline.index {
        Some(s) => {
            let ix = match index::load_index(&db_path, &db) {
                Ok(ix) => ix,
                Err(_) => {
                    let mut ix = index::train_index(&db, s)?;
                    index::fill(&mut ix, &db)?;
                    ix.database = db.content_id();
                    let p = job.output_file("reference.camalidx")?;
                    ix.save(&p)?;
                    ix
                }
            };
            Some((Arc::new(ix), search_params(s)))
        }
        None => None,
    };
    let outcome = match_and_report(&job, &db, &cb, projection, index)?;
    print_summary(&outcome.summary, args.json);
    if !args.json {
        let mcap =
            if job.pipeline.write_mcap { format!(", {}", out.join("results.mcap").display()) } else { String::new() };
        println!("wrote {}, {}{mcap}", out.join("matches.csv").display(), out.join("summary.json").display());
    }
    outcome.result()
}
