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
    // Refused before the k-means: the files' directories must take them.
    let dir_of = |p: &std::path::Path| match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    if let Some(p) = &args.projection {
        job.inputs.check(p)?;
        crate::job::writable(&dir_of(p), "the projection's directory")?;
        if job.pipeline.dims.is_none() {
            return Err(crate::Error::Usage(
                "--projection needs [descriptor] dims in the pipeline (the size to project to)".into(),
            ));
        }
    }
    job.inputs.check(&args.codebook)?;
    crate::job::writable(&dir_of(&args.codebook), "the codebook's directory")?;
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
