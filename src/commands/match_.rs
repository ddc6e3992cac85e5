//! `camal match`: the query traverse against a map written by `camal index` (one
//! database or its shards); the run itself is [`crate::matching`].

use super::print_summary;
use crate::cli::MatchArgs;
use crate::database::Database;
use crate::error::Result;
use crate::job::Job;
use crate::matching::{match_map, Feed};

/// Runs the command.
pub fn run(args: &MatchArgs) -> Result<()> {
    let mut job = Job::open(&args.pipeline, &args.overrides)?;
    let paths = if args.database.is_empty() {
        vec![crate::map::default_database(&job.pipeline.output)]
    } else {
        args.database.clone()
    };
    // The map is an input: no output may name its files.
    for p in &paths {
        job.inputs.add(p);
        job.inputs.add(&crate::map::index_path(p));
    }
    job.preflight(true)?;
    // The map's own codebook and projection, by the identities it records: the
    // pipeline's reference is needed only for pictures.
    if let Some(first) = paths.first() {
        if let Ok(db) = Database::open(first) {
            job.adopt_map(first, &db, false);
        }
    }
    let (cb, projection) = job.trained()?;
    let map = crate::map::open(&mut job, &paths, &cb, projection.as_deref())?;
    let outcome = match_map(&job, map, &cb, projection, Feed::Log)?;
    print_summary(&outcome.summary, args.json);
    outcome.result()
}
