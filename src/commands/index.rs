//! `camal index`: encode a reference traverse into a database file, with an IVF-PQ
//! index beside it when the pipeline has `[index]`; or append a drive to a database;
//! or write the map as shards.

use std::sync::Arc;

use crate::cli::IndexArgs;
use crate::error::{Error, Result};
use crate::files::DatabaseLock;
use crate::job::{writable, Job};
use crate::map::{append_target, check_append, default_database, write_map};

/// Runs the command.
pub fn run(args: &IndexArgs) -> Result<()> {
    args.overrides.reference_only("index")?;
    let mut job = Job::open(&args.pipeline, &args.overrides)?;
    if args.shards == 0 {
        return Err(Error::Usage("--shards must be at least 1".into()));
    }
    job.preflight(false)?;
    let out = job.output_dir()?;
    let path = match &args.database {
        Some(p) => p.clone(),
        None => default_database(&out),
    };
    // Everything that can refuse the command does so before the encoding.
    job.check_named_output(&path, &[])?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    writable(&dir, "the database's directory")?;
    let _lock = DatabaseLock::take(&path)?;
    let old = match args.append {
        true => {
            let old = append_target(&job, &path)?;
            // The drive is encoded as the map was: with the codebook and projection
            // it was built with, found by identity, never ones retrained on this drive.
            job.adopt_map(&path, &old, true);
            Some(old)
        }
        false => None,
    };
    let cb = Arc::new(job.codebook()?);
    let projection = job.projection(&cb)?;
    if let Some(old) = &old {
        let proj = projection.as_deref();
        check_append(&path, old, &job.database_identity(&cb, proj), &job.database_settings(&cb, proj))?;
    }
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
