//! `camal run`: the main job. Codebook (trained on the reference traverse unless the
//! pipeline names one), the map (database and index, cached in the output directory),
//! then the matching run.

use super::print_summary;
use crate::cli::RunArgs;
use crate::error::Result;
use crate::files::names;
use crate::job::Job;
use crate::{map, matching};

/// Runs the command.
pub fn run(args: &RunArgs) -> Result<()> {
    let job = Job::open(&args.pipeline, &args.overrides)?;
    job.preflight(true)?;
    let out = job.output_dir()?;
    let (cb, projection) = job.trained()?;
    let map = map::build(&job, &cb, projection.as_ref())?;
    let outcome = matching::match_map(&job, map, &cb, projection, matching::Feed::Log)?;
    print_summary(&outcome.summary, args.json);
    if !args.json {
        let mcap =
            if job.pipeline.write_mcap { format!(", {}", out.join(names::RESULTS).display()) } else { String::new() };
        println!("wrote {}, {}{mcap}", out.join(names::MATCHES).display(), out.join(names::SUMMARY).display());
    }
    outcome.result()
}
