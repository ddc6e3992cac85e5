//! `camal run`: the main job. Codebook (trained on the reference traverse unless the
//! pipeline names one), reference database, then `match`.

use std::sync::Arc;

use super::match_::{match_and_report, print_summary};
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
    let mut db = job.database(&cb, projection.as_ref(), &job.output_file("reference.camaldb")?)?;
    db.set_storage(job.pipeline.storage);
    let outcome = match_and_report(&job, &db, &cb, projection)?;
    print_summary(&outcome.summary, args.json);
    if !args.json {
        let mcap =
            if job.pipeline.write_mcap { format!(", {}", out.join("results.mcap").display()) } else { String::new() };
        println!("wrote {}, {}{mcap}", out.join("matches.csv").display(), out.join("summary.json").display());
    }
    outcome.result()
}
