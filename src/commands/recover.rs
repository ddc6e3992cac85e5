//! `camal recover`: a log cut short (no summary, a partial last chunk) rewritten as a
//! complete one, with every message that reads before the damage. After a SIGKILL or a
//! power loss, camal's own results are in the hidden temporary file beside
//! `results.mcap`; this gets them back.

use crate::cli::RecoverArgs;
use crate::error::{Error, Result};
use crate::files::{AtomicFile, Inputs};
use crate::sink::mcap::copy_messages;
use crate::source::mcap::Extra;
use crate::source::McapLog;

/// Runs the command.
pub fn run(args: &RecoverArgs) -> Result<()> {
    let mut inputs = Inputs::default();
    inputs.add(&args.log);
    inputs.check(&args.output)?;
    if args.output.is_dir() {
        return Err(Error::Output {
            path: args.output.clone(),
            reason: "it is a directory: name the file to write the recovered log to".into(),
        });
    }
    let log = McapLog::open_all(&args.log)?;
    let file = AtomicFile::create(&args.output)?;
    let (w, tmp, path) = file.into_parts();
    // A failure to write (a full disk) is the error, not the writer's complaint about
    // the next write after it; and no temporary file is left behind.
    let failed = |e: Error| {
        let _ = std::fs::remove_file(&tmp);
        match e {
            // The system's reason (no space left on device), not the MCAP writer's.
            Error::WriteMcap { path, source: mcap::McapError::Io(io) } => {
                Error::Output { path, reason: format!("cannot write the recovered log: {io}") }
            }
            e => e,
        }
    };
    let err = |e: mcap::McapError| Error::WriteMcap { path: args.output.clone(), source: e };
    let mut out =
        mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)).create(w).map_err(err).map_err(failed)?;
    let res = copy_messages(&mut out, &args.output, &log, None);
    if let Err(e @ Error::WriteMcap { .. }) = res {
        return Err(failed(e));
    }
    // Attachments and metadata records (a results file's `camal` and `camal.summary`),
    // every one that reads before the damage.
    let (mut attachments, mut metadata) = (0usize, 0usize);
    log.for_each_extra(&mut |extra| match extra {
        Extra::Attachment(a) => {
            attachments += 1;
            out.attach(&a)
        }
        Extra::Metadata(m) => {
            metadata += 1;
            out.write_metadata(&m)
        }
    })
    .map_err(err)
    .map_err(failed)?;
    out.finish().map_err(err).map_err(failed)?;
    let f = out.into_inner().into_inner().map_err(|e| failed(Error::io(&tmp, e.into_error())))?;
    f.sync_all().map_err(|e| failed(Error::io(&tmp, e)))?;
    drop(f);
    crate::files::commit_path(&tmp, &path).map_err(failed)?;
    let extras = format!("{attachments} attachment(s) and {metadata} metadata record(s)");
    match res {
        Ok(n) => println!("recovered {n} messages (the whole log), {extras} into {}", args.output.display()),
        Err(e) => {
            println!("recovered the messages up to the damage ({e}), {extras} into {}", args.output.display())
        }
    }
    Ok(())
}
