//! `camal match`: the query traverse against a map written by `camal index` (one
//! database or its shards); the run itself is [`crate::matching`].

use super::print_summary;
use crate::cli::MatchArgs;
use crate::error::Result;
use crate::job::Job;
use crate::matching::{match_map, Feed};

/// Runs the command.
pub fn run(args: &MatchArgs) -> Result<()> {
    let mut job = Job::open(&args.pipeline, &args.overrides)?;
    job.preflight(true)?;
    let out = job.output_dir()?;
    let paths = if args.database.is_empty() { vec![crate::map::default_database(&out)] } else { args.database.clone() };
    let (cb, projection) = job.trained()?;
    let map = crate::map::open(&mut job, &paths, &cb, projection.as_deref())?;
    let outcome = match_map(&job, map, &cb, projection, Feed::Log)?;
    print_summary(&outcome.summary, args.json);
    outcome.result()
}
