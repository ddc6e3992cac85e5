//! `camal index`: encode a reference traverse into a database file.

use std::sync::Arc;

use super::Job;
use crate::cli::IndexArgs;
use crate::error::Result;

/// Runs the command.
pub fn run(args: &IndexArgs) -> Result<()> {
    let job = Job::open(&args.pipeline, &args.overrides.to_config())?;
    job.preflight(false)?;
    let out = job.output_dir()?;
    let path = match &args.database {
        Some(p) => p.clone(),
        None => out.join("reference.camaldb"),
    };
    job.inputs.check(&path)?;
    let cb = Arc::new(job.codebook()?);
    let projection = job.projection(&cb)?;
    let (mut db, times) = job.build_database(&cb, projection.as_ref())?;
    db.set_storage(job.pipeline.storage);
    db.save(&path)?;
    println!(
        "indexed {} references ({} floats each) in {:.1} s into {}",
        db.len(),
        db.dim,
        times.wall_s,
        path.display()
    );
    Ok(())
}
