//! `camal index`: encode a reference traverse into a database file, with an IVF-PQ
//! index beside it when the pipeline has `[index]`; or append a drive to a database;
//! or write the map as shards.

use std::sync::Arc;

use crate::cli::IndexArgs;
use crate::error::{Error, Result};
use crate::job::Job;
use crate::map::{default_database, write_map};

/// Runs the command.
pub fn run(args: &IndexArgs) -> Result<()> {
    args.overrides.reference_only("index")?;
    let mut job = Job::open(&args.pipeline, &args.overrides)?;
    // A drive appended to a map must be encoded as the map was: with the codebook
    // and projection it was built with (cached beside it), not ones retrained on the
    // new drive. The database identity check below makes sure of it.
    job.reuse_trained = args.append;
    job.preflight(false)?;
    if args.shards == 0 {
        return Err(Error::Usage("--shards must be at least 1".into()));
    }
    let out = job.output_dir()?;
    let path = match &args.database {
        Some(p) => p.clone(),
        None => default_database(&out),
    };
    job.inputs.check(&path)?;
    let cb = Arc::new(job.codebook()?);
    let projection = job.projection(&cb)?;
    let (mut db, times) = job.build_database(&cb, projection.as_ref())?;
    let encoded = db.len();
    if args.append {
        db = crate::map::appended(&path, &db)?;
    }
    let written = write_map(&job, &mut db, &path, args.shards)?;
    let what = if args.append {
        format!("appended {encoded} references ({} in all)", db.len())
    } else {
        format!("indexed {} references", db.len())
    };
    println!(
        "{what} ({} dimensions, {} bytes each) in {:.1} s into {}",
        db.dim,
        db.bytes_per_reference(),
        times.wall_s,
        written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    );
    Ok(())
}
