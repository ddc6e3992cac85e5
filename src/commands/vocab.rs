//! `camal vocab`: train a codebook and save it.

use super::Job;
use crate::cli::VocabArgs;
use crate::error::Result;

/// Runs the command.
pub fn run(args: &VocabArgs) -> Result<()> {
    let job = Job::open(&args.pipeline, &args.overrides.to_config())?;
    let images = match &args.images {
        Some(p) => crate::source::open(p, &job.pipeline.selection)?,
        None => job.reference()?,
    };
    let cb = job.train_codebook(&*images)?;
    cb.save(&args.codebook)?;
    println!("wrote codebook {} ({} words x {} dims)", args.codebook.display(), cb.words, cb.dim);
    Ok(())
}
