//! Makes a long drive log from a short one, for throughput and memory measurements:
//! `cargo run --release --example repeat_log -- IN.mcap OUT.mcap TIMES`.
//! The messages of IN are written TIMES times, each copy shifted in time to follow the
//! previous one, so the result looks like one long recording.

use std::collections::BTreeMap;
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() == 4, "usage: repeat_log IN.mcap OUT.mcap TIMES");
    let times: u64 = args[3].parse()?;
    let log = camal::source::McapLog::open_all(Path::new(&args[1]))?;
    let span = log.end_time - log.start_time;
    let period = if log.messages > 1 { span / (log.messages - 1) } else { 1 };
    let out = std::fs::File::create(&args[2])?;
    let mut w =
        mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)).create(std::io::BufWriter::new(out))?;
    let mut channels = BTreeMap::new();
    let mut seq = 0u32;
    for copy in 0..times {
        let shift = copy * (span + period);
        log.for_each_message(None, &mut |m| {
            let id = match channels.get(&m.channel.id) {
                Some(&id) => id,
                None => {
                    let sid = match &m.channel.schema {
                        Some(s) => w
                            .add_schema(&s.name, &s.encoding, &s.data)
                            .map_err(|e| camal::Error::WriteMcap { path: (&args[2]).into(), source: e })?,
                        None => 0,
                    };
                    let id = w
                        .add_channel(sid, &m.channel.topic, &m.channel.message_encoding, &m.channel.metadata)
                        .map_err(|e| camal::Error::WriteMcap { path: (&args[2]).into(), source: e })?;
                    channels.insert(m.channel.id, id);
                    id
                }
            };
            seq += 1;
            let h = mcap::records::MessageHeader {
                channel_id: id,
                sequence: seq,
                log_time: m.log_time + shift,
                publish_time: m.publish_time + shift,
            };
            w.write_to_known_channel(&h, &m.data)
                .map_err(|e| camal::Error::WriteMcap { path: (&args[2]).into(), source: e })
        })?;
    }
    w.finish()?;
    println!("wrote {} messages to {}", seq, args[2]);
    Ok(())
}
