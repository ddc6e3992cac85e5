//! `camal vocab`: train a codebook and save it.

use crate::cli::VocabArgs;
use crate::error::Result;
use crate::job::Job;

/// Runs the command.
pub fn run(args: &VocabArgs) -> Result<()> {
    args.overrides.reference_only("vocab")?;
    let job = Job::open(&args.pipeline, &args.overrides)?;
    let images = match &args.images {
        Some(p) => crate::source::open(p, &job.pipeline.selection)?,
        None => job.reference()?,
    };
    if let Some(p) = &args.projection {
        job.inputs.check(p)?;
        if job.pipeline.dims.is_none() {
            return Err(crate::Error::Usage(
                "--projection needs [descriptor] dims in the pipeline (the size to project to)".into(),
            ));
        }
    }
    job.inputs.check(&args.codebook)?;
    let cb = job.train_codebook(&*images)?;
    cb.save(&args.codebook)?;
    println!("wrote codebook {} ({} words x {} dims)", args.codebook.display(), cb.words, cb.dim);
    if let (Some(path), Some(dims)) = (&args.projection, job.pipeline.dims) {
        let p = job.train_projection(&std::sync::Arc::new(cb), &*images, dims)?;
        p.save(path)?;
        println!("wrote projection {} ({} -> {} dims)", path.display(), p.input(), p.dims());
    }
    Ok(())
}
