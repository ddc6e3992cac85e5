//! `camal recover`: a log cut short (no summary, a partial last chunk) rewritten as a
//! complete one, with every message that reads before the damage. After a SIGKILL or a
//! power loss, camal's own results are in the hidden temporary file beside
//! `results.mcap`; this gets them back.

use std::collections::HashMap;

use crate::cli::RecoverArgs;
use crate::error::{Error, Result};
use crate::files::{AtomicFile, Inputs};
use crate::source::McapLog;

/// Runs the command.
pub fn run(args: &RecoverArgs) -> Result<()> {
    let mut inputs = Inputs::default();
    inputs.add(&args.log);
    inputs.check(&args.output)?;
    let log = McapLog::open_all(&args.log)?;
    let file = AtomicFile::create(&args.output)?;
    let (w, tmp, path) = file.into_parts();
    let err = |e: mcap::McapError| Error::WriteMcap { path: args.output.clone(), source: e };
    let mut out = mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)).create(w).map_err(err)?;
    let (mut channels, mut schemas) = (HashMap::new(), HashMap::new());
    let mut copied = 0u64;
    let res = log.for_each_message(None, &mut |m| {
        let id = match channels.get(&m.channel.id) {
            Some(&id) => id,
            None => {
                let schema = match &m.channel.schema {
                    Some(s) => match schemas.get(&s.id) {
                        Some(&id) => id,
                        None => {
                            let id = out.add_schema(&s.name, &s.encoding, &s.data).map_err(err)?;
                            schemas.insert(s.id, id);
                            id
                        }
                    },
                    None => 0,
                };
                let id = out
                    .add_channel(schema, &m.channel.topic, &m.channel.message_encoding, &m.channel.metadata)
                    .map_err(err)?;
                channels.insert(m.channel.id, id);
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        out.write_to_known_channel(&header, &m.data).map_err(err)?;
        copied += 1;
        Ok(())
    });
    out.finish().map_err(err)?;
    let f = out.into_inner().into_inner().map_err(|e| Error::io(&tmp, e.into_error()))?;
    f.sync_all().map_err(|e| Error::io(&tmp, e))?;
    drop(f);
    crate::files::commit_path(&tmp, &path)?;
    match res {
        Ok(()) => println!("recovered {copied} messages (the whole log) into {}", args.output.display()),
        Err(e) => println!("recovered {copied} messages, up to the damage ({e}), into {}", args.output.display()),
    }
    Ok(())
}
