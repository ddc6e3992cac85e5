//! MCAP drive logs as a frame source.
//!
//! The file is memory-mapped, so reading an hours-long log costs address space, not
//! resident memory. When the log has a summary, its chunk indexes are used to visit
//! only the chunks that hold selected channels inside the time range; when it has none
//! (a recording that was cut short), records are streamed in order up to the damage.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use sha2::{Digest, Sha256};

use super::messages::{classify, ImageKind};
use super::{FrameSource, Payload, RawFrame};
use crate::error::{Error, Result};

/// Which frame time to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StampSource {
    /// The message's log time.
    #[default]
    #[serde(alias = "log-time")]
    LogTime,
    /// The image header's stamp (log time when the message has none).
    Header,
}

impl std::str::FromStr for StampSource {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "log-time" | "log_time" => Ok(StampSource::LogTime),
            "header" => Ok(StampSource::Header),
            _ => Err(format!("{s:?} is not \"log-time\" or \"header\"")),
        }
    }
}

/// Which messages of a log make the traverse.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Selection {
    /// Topics to read; empty: the log's only image topic.
    pub topics: Vec<String>,
    /// Seconds from the first message of the log.
    pub start_s: Option<f64>,
    pub end_s: Option<f64>,
    /// Keep every N-th selected message (1: all).
    pub every: usize,
    pub stamp: StampSource,
}

/// One channel of a log, for `camal info` and topic selection.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub schema: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub messages: u64,
    #[serde(skip)]
    pub kind: Option<ImageKind>,
}

/// The size of a channel's first frame, or why it does not decode.
pub type Probe = std::result::Result<(usize, usize), String>;

/// An opened MCAP log.
pub struct McapLog {
    pub path: PathBuf,
    arc_path: Arc<Path>,
    map: memmap2::Mmap,
    summary: Option<mcap::Summary>,
    /// Why the summary could not be used, if it could not.
    pub summary_problem: Option<String>,
    pub channels: Vec<ChannelInfo>,
    /// Selected channel ids and their kinds.
    selected: BTreeMap<u16, ImageKind>,
    pub selection: Selection,
    /// Log time of the first and last message (ns).
    pub start_time: u64,
    pub end_time: u64,
    pub messages: u64,
    /// Chunks skipped because they failed their CRC or did not decompress: which one,
    /// its time range and message count, and why.
    damaged: std::sync::Mutex<Vec<String>>,
    /// The decompressed chunk being read, and the zstd context: kept from chunk to
    /// chunk, since a fresh multi-megabyte buffer for each chunk of camera-size raw
    /// frames cost more in page faults than the decompression itself.
    chunk: std::sync::Mutex<ChunkBuffer>,
}

#[derive(Default)]
struct ChunkBuffer {
    zstd: Option<zstd::bulk::Decompressor<'static>>,
    data: Vec<u8>,
}

fn log_err(path: &Path, reason: impl std::fmt::Display) -> Error {
    Error::Log { path: path.to_path_buf(), reason: reason.to_string() }
}

impl McapLog {
    /// Opens a log and resolves the selection (topics must exist and be images).
    pub fn open(path: &Path, selection: &Selection) -> Result<McapLog> {
        let mut log = Self::open_all(path)?;
        log.select(selection)?;
        Ok(log)
    }

    /// Opens a log without selecting channels (for `camal info`).
    pub fn open_all(path: &Path) -> Result<McapLog> {
        // A folder or a FIFO is no log; a FIFO would also block the open forever.
        match std::fs::metadata(path) {
            Ok(m) if m.is_dir() => {
                return Err(log_err(path, "it is a folder (camal reads image folders as traverses, not as logs)"))
            }
            Ok(m) if !m.is_file() => return Err(log_err(path, "it is not a regular file")),
            Ok(_) => {}
            Err(e) => return Err(Error::io(path, e)),
        }
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the map is read-only; camal never writes its inputs. Another process
        // truncating the file while it is read is outside what a reader can defend
        // against (as for every mmap-based MCAP reader).
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        if map.len() < 8 || &map[..8] != b"\x89MCAP0\r\n" {
            return Err(log_err(path, "it does not start with the MCAP magic bytes"));
        }
        // A summary that fails its CRC is not trusted: one flipped bit in a chunk index
        // would drop intact chunks, one in a schema refuse the whole log.
        let read = match summary_crc_problem(&map) {
            Some(problem) => Err(problem),
            None => mcap::Summary::read(&map).map_err(|e| format!("it is unreadable ({e})")),
        };
        let (summary, summary_problem) = match read {
            Ok(Some(s)) if !s.channels.is_empty() || s.stats.as_ref().is_some_and(|st| st.message_count == 0) => {
                (Some(s), None)
            }
            Ok(Some(_)) => (None, Some("the summary lists no channels".to_string())),
            Ok(None) => (None, Some("the log has no summary".to_string())),
            Err(e) => (None, Some(format!("the summary is not used: {e}; the data section is read in order"))),
        };
        let mut log = McapLog {
            path: path.to_path_buf(),
            arc_path: Arc::from(path),
            map,
            summary,
            summary_problem,
            damaged: Default::default(),
            chunk: Default::default(),
            channels: Vec::new(),
            selected: BTreeMap::new(),
            selection: Selection { every: 1, ..Default::default() },
            start_time: 0,
            end_time: 0,
            messages: 0,
        };
        log.describe_channels()?;
        Ok(log)
    }

    fn describe_channels(&mut self) -> Result<()> {
        let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
        let mut chans: BTreeMap<u16, Arc<mcap::Channel<'static>>> = BTreeMap::new();
        let complete_stats = self
            .summary
            .as_ref()
            .and_then(|s| s.stats.clone())
            .filter(|st| st.channel_message_counts.values().sum::<u64>() == st.message_count);
        match (&self.summary, complete_stats) {
            (Some(s), Some(st)) => {
                for (id, c) in &s.channels {
                    chans.insert(*id, c.clone());
                }
                counts = st.channel_message_counts.clone();
                self.start_time = st.message_start_time;
                self.end_time = st.message_end_time;
                self.messages = st.message_count;
            }
            _ => {
                // No usable statistics: count by streaming (up to any damage).
                let (mut first, mut last, mut n) = (u64::MAX, 0u64, 0u64);
                for m in mcap::MessageStream::new(&self.map).map_err(|e| log_err(&self.path, e))? {
                    let Ok(m) = m else { break };
                    *counts.entry(m.channel.id).or_default() += 1;
                    chans.entry(m.channel.id).or_insert_with(|| m.channel.clone());
                    first = first.min(m.log_time);
                    last = last.max(m.log_time);
                    n += 1;
                }
                self.start_time = if n == 0 { 0 } else { first };
                self.end_time = last;
                self.messages = n;
                if let Some(s) = &self.summary {
                    for (id, c) in &s.channels {
                        chans.entry(*id).or_insert_with(|| c.clone());
                    }
                }
            }
        }
        self.channels = chans
            .values()
            .map(|c| {
                let (schema, enc) = c.schema.as_ref().map(|s| (s.name.clone(), s.encoding.clone())).unwrap_or_default();
                ChannelInfo {
                    id: c.id,
                    topic: c.topic.clone(),
                    kind: classify(&schema, &enc, &c.message_encoding),
                    schema,
                    schema_encoding: enc,
                    message_encoding: c.message_encoding.clone(),
                    messages: counts.get(&c.id).copied().unwrap_or(0),
                }
            })
            .collect();
        Ok(())
    }

    /// The channels camal can decode as images.
    pub fn image_channels(&self) -> Vec<&ChannelInfo> {
        self.channels.iter().filter(|c| c.kind.is_some()).collect()
    }

    fn select(&mut self, sel: &Selection) -> Result<()> {
        let images = self.image_channels();
        let chosen: Vec<&ChannelInfo> = if sel.topics.is_empty() {
            match images.len() {
                0 => {
                    let all: Vec<String> =
                        self.channels.iter().map(|c| format!("{} ({})", c.topic, c.schema)).collect();
                    return Err(log_err(
                        &self.path,
                        format!("no image topic camal can read; channels: {}", list_or_none(&all)),
                    ));
                }
                1 => images,
                _ => {
                    let t: Vec<String> = images.iter().map(|c| c.topic.clone()).collect();
                    return Err(log_err(
                        &self.path,
                        format!("several image topics, name one with --topic: {}", t.join(", ")),
                    ));
                }
            }
        } else {
            let mut v = Vec::new();
            for t in &sel.topics {
                let found: Vec<&ChannelInfo> = self.channels.iter().filter(|c| &c.topic == t).collect();
                if found.is_empty() {
                    let all: Vec<String> = self.channels.iter().map(|c| c.topic.clone()).collect();
                    return Err(log_err(&self.path, format!("no topic {t:?}; topics are: {}", list_or_none(&all))));
                }
                for c in found {
                    if c.kind.is_none() {
                        return Err(log_err(
                            &self.path,
                            format!(
                                "topic {t:?} has schema {:?} ({} / {}), which camal cannot read as images",
                                c.schema, c.schema_encoding, c.message_encoding
                            ),
                        ));
                    }
                    v.push(c);
                }
            }
            v
        };
        self.selected = chosen.iter().filter_map(|c| Some((c.id, c.kind?))).collect();
        if let (Some(s), Some(e)) = (sel.start_s, sel.end_s) {
            if e <= s {
                return Err(Error::Usage(format!("--end ({e} s) must be after --start ({s} s)")));
            }
        }
        if let (Some(s), true) = (sel.start_s, self.messages > 0) {
            let span = self.end_time.saturating_sub(self.start_time) as f64 / 1e9;
            if s > span {
                return Err(log_err(
                    &self.path,
                    format!(
                        "--start {s} s is past the end of the log, which spans {span:.3} s from its first message: \
                         no frame would be selected"
                    ),
                ));
            }
        }
        self.selection = Selection { every: sel.every.max(1), ..sel.clone() };
        Ok(())
    }

    fn time_window(&self) -> (u64, u64) {
        let at = |s: f64| self.start_time.saturating_add((s.max(0.0) * 1e9) as u64);
        (self.selection.start_s.map(at).unwrap_or(0), self.selection.end_s.map(at).unwrap_or(u64::MAX))
    }

    /// Selected messages (before time range and stride).
    fn selected_messages(&self) -> u64 {
        self.channels.iter().filter(|c| self.selected.contains_key(&c.id)).map(|c| c.messages).sum()
    }

    /// Calls `f` for each selected message in the time window, in file order, and for
    /// each such message of a chunk skipped as damaged (so the frames after it keep
    /// their places); stops when `f` returns false. Damage that the walk cannot step
    /// over ends it with an error.
    fn walk(&self, f: &mut dyn FnMut(Seen<'_, '_>) -> bool) -> Result<()> {
        let (t0, t1) = self.time_window();
        let f = std::cell::RefCell::new(f);
        let mut visit = |m: &mcap::Message<'_>| -> bool {
            match self.selected.get(&m.channel.id) {
                Some(&k) if m.log_time >= t0 && m.log_time < t1 => (f.borrow_mut())(Seen::Message(m, k)),
                _ => true,
            }
        };
        let mut lost = |channel: u16, log_time: u64| -> bool {
            match self.selected.contains_key(&channel) && log_time >= t0 && log_time < t1 {
                true => (f.borrow_mut())(Seen::Lost),
                false => true,
            }
        };
        let damaged = |e: mcap::McapError| Error::Log { path: self.path.clone(), reason: e.to_string() };
        if let Some(s) = self.summary.as_ref().filter(|s| !s.chunk_indexes.is_empty()) {
            let mut chunks: Vec<&mcap::records::ChunkIndex> = s
                .chunk_indexes
                .iter()
                .filter(|c| c.message_end_time >= t0 && c.message_start_time < t1)
                .filter(|c| {
                    c.message_index_offsets.is_empty()
                        || c.message_index_offsets.keys().any(|id| self.selected.contains_key(id))
                })
                .collect();
            chunks.sort_by_key(|c| c.chunk_start_offset);
            for c in chunks {
                if !self.visit_chunk(s, c, &mut visit, &mut lost)? {
                    return Ok(());
                }
                // Done with this chunk: drop its pages from our resident set, so memory
                // stays flat over an hours-long log (the pages are clean file pages;
                // touching them again just reads the file).
                let (start, len) = (c.chunk_start_offset as usize, c.chunk_length as usize);
                if start.checked_add(len).is_some_and(|end| end <= self.map.len()) {
                    // SAFETY: a read-only private file mapping; DONTNEED only discards
                    // pages that are re-read from the file on the next access.
                    let _ = unsafe { self.map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, len) };
                }
            }
            Ok(())
        } else {
            let opts = mcap::read::Options::ValidateChunkCrcs.into();
            for m in mcap::MessageStream::new_with_options(&self.map, opts).map_err(damaged)? {
                if !visit(&m.map_err(damaged)?) {
                    return Ok(());
                }
            }
            Ok(())
        }
    }

    /// Decompresses a chunk and checks its CRC before anything in it is used, then
    /// calls `visit` with its messages; returns false when `visit` asked to stop. A chunk
    /// that fails is skipped whole and reported ([`FrameSource::damage`]), so nothing
    /// from it reaches any output.
    fn visit_chunk(
        &self,
        s: &mcap::Summary,
        c: &mcap::records::ChunkIndex,
        visit: &mut dyn FnMut(&mcap::Message<'_>) -> bool,
        lost: &mut dyn FnMut(u16, u64) -> bool,
    ) -> Result<bool> {
        // A walk inside another walk of the same log (none today) gets a buffer of its
        // own rather than waiting for its caller's.
        let mut own = ChunkBuffer::default();
        let mut kept = match self.chunk.try_lock() {
            Ok(guard) => Some(guard),
            Err(std::sync::TryLockError::Poisoned(p)) => Some(p.into_inner()),
            Err(std::sync::TryLockError::WouldBlock) => None,
        };
        let buffer = match kept.as_deref_mut() {
            Some(b) => b,
            None => &mut own,
        };
        let data = match verified_chunk(&self.map, c, buffer) {
            Ok(d) => d,
            Err(why) => {
                // The chunk's message indexes (outside it, in the data section) say
                // which messages it held; each is a frame that keeps its place.
                let held = lost_messages(&self.map, c);
                let msgs: usize = c.message_index_offsets.len();
                let report = format!(
                    "chunk at byte {} (log time {:.3} to {:.3} s, {} channel{}) skipped: {why}",
                    c.chunk_start_offset,
                    c.message_start_time.saturating_sub(self.start_time) as f64 / 1e9,
                    c.message_end_time.saturating_sub(self.start_time) as f64 / 1e9,
                    msgs,
                    if msgs == 1 { "" } else { "s" }
                );
                let report = match &held {
                    Some(h) => format!("{report}; it held {} message(s), whose frames are left out", h.len()),
                    None => format!("{report}; it has no message index, so the frames after it may be renumbered"),
                };
                eprintln!("warning: {}: {report}", self.path.display());
                self.damaged.lock().unwrap_or_else(|p| p.into_inner()).push(report);
                for (channel, log_time) in held.unwrap_or_default() {
                    if !lost(channel, log_time) {
                        return Ok(false);
                    }
                }
                return Ok(true);
            }
        };
        let bad = |e: mcap::McapError| Error::Log { path: self.path.clone(), reason: e.to_string() };
        for record in mcap::read::LinearReader::sans_magic(data) {
            if let mcap::records::Record::Message { header, data } = record.map_err(bad)? {
                let Some(channel) = s.channels.get(&header.channel_id) else {
                    return Err(bad(mcap::McapError::UnknownChannel(header.sequence, header.channel_id)));
                };
                let m = mcap::Message {
                    channel: channel.clone(),
                    sequence: header.sequence,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data,
                };
                if !visit(&m) {
                    return Ok(false);
                }
            }
        }
        Ok(true)
    }

    /// The first selected message of each image channel, decoded, for `camal info`:
    /// (topic, Ok((width, height)) or the decode error).
    pub fn probe_sizes(&self) -> Vec<(String, Probe)> {
        let mut out = Vec::new();
        for c in self.image_channels() {
            let kind = c.kind.expect("image channel");
            let mut found = None;
            let id = c.id;
            let _ = self.walk_all(&mut |m| {
                if m.channel.id != id {
                    return true;
                }
                let mut frame = super::Frame::default();
                found = Some(super::messages::decode(kind, &m.data, &mut frame).map(|_| (frame.width, frame.height)));
                false
            });
            out.push((c.topic.clone(), found.unwrap_or_else(|| Err("no messages".into()))));
        }
        out
    }

    fn walk_all(&self, f: &mut dyn FnMut(&mcap::Message<'_>) -> bool) -> Result<()> {
        self.walk_channels(None, f)
    }

    /// The messages of these channels (None: all), in file order, up to where `f`
    /// returns false; with chunk indexes only the chunks that hold them are read (a
    /// GNSS topic beside a camera: its chunks, not the images').
    pub fn for_each_on(
        &self,
        channels: &std::collections::BTreeSet<u16>,
        f: &mut dyn FnMut(&mcap::Message<'_>) -> bool,
    ) -> Result<()> {
        self.walk_channels(Some(channels), &mut |m| !channels.contains(&m.channel.id) || f(m))
    }

    fn walk_channels(
        &self,
        only: Option<&std::collections::BTreeSet<u16>>,
        f: &mut dyn FnMut(&mcap::Message<'_>) -> bool,
    ) -> Result<()> {
        // With chunk indexes, chunk by chunk, each verified before use (a copied log must
        // not carry a damaged chunk's messages under a fresh CRC).
        if let Some(s) = self.summary.as_ref().filter(|s| !s.chunk_indexes.is_empty()) {
            let mut chunks: Vec<&mcap::records::ChunkIndex> = s
                .chunk_indexes
                .iter()
                .filter(|c| {
                    only.is_none_or(|ids| {
                        c.message_index_offsets.is_empty() || c.message_index_offsets.keys().any(|id| ids.contains(id))
                    })
                })
                .collect();
            chunks.sort_by_key(|c| c.chunk_start_offset);
            for c in chunks {
                if !self.visit_chunk(s, c, f, &mut |_, _| true)? {
                    break;
                }
            }
            return Ok(());
        }
        let opts = mcap::read::Options::ValidateChunkCrcs.into();
        for m in mcap::MessageStream::new_with_options(&self.map, opts).map_err(|e| log_err(&self.path, e))? {
            let m = m.map_err(|e| log_err(&self.path, e))?;
            if !f(&m) {
                break;
            }
        }
        Ok(())
    }

    /// The attachments and metadata records of the log's data section, in file order, up
    /// to any damage (for `camal recover`, which keeps every record that still reads).
    pub fn for_each_extra(
        &self,
        f: &mut dyn FnMut(Extra<'_>) -> std::result::Result<(), mcap::McapError>,
    ) -> std::result::Result<(), mcap::McapError> {
        let Ok(reader) = mcap::read::LinearReader::new(&self.map) else { return Ok(()) };
        for record in reader {
            match record {
                Ok(mcap::records::Record::Attachment { header, data, .. }) => f(Extra::Attachment(mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                }))?,
                Ok(mcap::records::Record::Metadata(m)) => f(Extra::Metadata(m))?,
                Ok(_) => {}
                // The damage: what came before it is all there is.
                Err(_) => break,
            }
        }
        Ok(())
    }

    /// Every message of the log in file order (for copying the input into the output).
    pub fn for_each_message(
        &self,
        topics: Option<&[String]>,
        f: &mut dyn FnMut(&mcap::Message<'_>) -> Result<()>,
    ) -> Result<()> {
        let mut err = None;
        self.walk_all(&mut |m| {
            if topics.is_some_and(|t| !t.iter().any(|t| t == &m.channel.topic)) {
                return true;
            }
            match f(m) {
                Ok(()) => true,
                Err(e) => {
                    err = Some(e);
                    false
                }
            }
        })?;
        err.map_or(Ok(()), Err)
    }
}

fn list_or_none(v: &[String]) -> String {
    if v.is_empty() {
        "(none)".into()
    } else {
        v.join(", ")
    }
}

impl FrameSource for McapLog {
    fn describe(&self) -> String {
        self.path.display().to_string()
    }

    fn damage(&self) -> Vec<String> {
        self.damaged.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    fn len_hint(&self) -> Option<usize> {
        let n = self.selected_messages() as f64;
        let dur = (self.end_time.saturating_sub(self.start_time)) as f64 / 1e9;
        let frac = match (self.selection.start_s, self.selection.end_s) {
            (None, None) => 1.0,
            (s, e) if dur > 0.0 => ((e.unwrap_or(dur).min(dur) - s.unwrap_or(0.0).max(0.0)) / dur).clamp(0.0, 1.0),
            _ => 1.0,
        };
        Some(((n * frac) as usize).div_ceil(self.selection.every.max(1)))
    }

    fn fingerprint(&self) -> String {
        let mut h = Sha256::new();
        super::hash_file_identity(&mut h, &self.path);
        h.update(format!("{:?}{:?}", self.selected.keys().collect::<Vec<_>>(), self.selection).as_bytes());
        format!("sha256:{:x}", h.finalize())
    }

    fn stream(&self, keep: &dyn Fn(usize) -> bool, emit: &mut dyn FnMut(RawFrame) -> bool) -> Result<()> {
        let mut seen = 0usize;
        let mut index = 0usize;
        let mut names: BTreeMap<u16, Arc<str>> = BTreeMap::new();
        let every = self.selection.every.max(1);
        let header = self.selection.stamp == StampSource::Header;
        self.walk(&mut |event| {
            let take = seen % every == 0;
            seen += 1;
            if !take {
                return true;
            }
            let i = index;
            index += 1;
            let Seen::Message(m, kind) = event else { return true };
            if !keep(i) {
                return true;
            }
            let name = names.entry(m.channel.id).or_insert_with(|| Arc::from(m.channel.topic.as_str())).clone();
            emit(RawFrame {
                index: i,
                stamp_ns: m.log_time as i64,
                name,
                payload: Payload::Message {
                    kind,
                    data: super::payload(&m.data),
                    log: self.arc_path.clone(),
                    log_time: m.log_time,
                    use_header_stamp: header,
                },
            })
        })
        .map_err(|e| match e {
            Error::Log { path, reason } => Error::Damaged { path, frames: index, reason },
            e => e,
        })
    }
}

/// A record of a log's data section that is not a message: what `camal recover` keeps
/// beside the messages.
pub enum Extra<'a> {
    Attachment(mcap::Attachment<'a>),
    Metadata(mcap::records::Metadata),
}

/// What [`McapLog::walk`] reports: a selected message, or one lost with its chunk.
enum Seen<'a, 'b> {
    Message(&'a mcap::Message<'b>, ImageKind),
    Lost,
}

/// (channel, log time) of every message a chunk held, by log time, from its message
/// index records; None when it has none or they do not read.
fn lost_messages(map: &[u8], c: &mcap::records::ChunkIndex) -> Option<Vec<(u16, u64)>> {
    if c.message_index_offsets.is_empty() {
        return None;
    }
    let mut out = Vec::new();
    for (&channel, &offset) in &c.message_index_offsets {
        let at = usize::try_from(offset).ok()?;
        let len = u64::from_le_bytes(map.get(at + 1..at + 9)?.try_into().ok()?) as usize;
        if *map.get(at)? != mcap::records::op::MESSAGE_INDEX {
            return None;
        }
        let body = map.get(at + 9..(at + 9).checked_add(len)?)?;
        match mcap::read::parse_record(mcap::records::op::MESSAGE_INDEX, body) {
            Ok(mcap::records::Record::MessageIndex(ix)) if ix.channel_id == channel => {
                out.extend(ix.records.iter().map(|e| (channel, e.log_time)));
            }
            _ => return None,
        }
    }
    out.sort_by_key(|&(_, t)| t);
    Some(out)
}

/// Why the summary section cannot be trusted, when the footer records a CRC of it that
/// it fails (None when it passes, or there is no summary or CRC to check).
fn summary_crc_problem(map: &[u8]) -> Option<String> {
    // Footer: opcode, length, summary_start, summary_offset_start, summary_crc; then
    // the closing magic.
    const FOOTER: usize = 1 + 8 + 8 + 8 + 4;
    let f = map.len().checked_sub(8 + FOOTER)?;
    if map[f] != mcap::records::op::FOOTER {
        return None;
    }
    let start = u64::from_le_bytes(map[f + 9..f + 17].try_into().ok()?) as usize;
    let crc = u32::from_le_bytes(map[f + 25..f + 29].try_into().ok()?);
    if start == 0 || crc == 0 {
        return None;
    }
    // The CRC covers the summary section and the footer up to its own field.
    let Some(covered) = map.get(start..f + 25) else {
        return Some("the footer's summary offset lies past the footer".into());
    };
    let got = crc32fast::hash(covered);
    (got != crc).then(|| format!("it fails its CRC ({got:08x} where the footer says {crc:08x})"))
}

/// The uncompressed records of the chunk that `c` indexes, after checking its CRC (when
/// the writer recorded one), or why it cannot be used.
fn verified_chunk<'a>(
    map: &'a [u8],
    c: &mcap::records::ChunkIndex,
    buffer: &'a mut ChunkBuffer,
) -> std::result::Result<&'a [u8], String> {
    let start = c.chunk_start_offset as usize;
    let end = start
        .checked_add(c.chunk_length as usize)
        .filter(|&e| e <= map.len())
        .ok_or("it lies past the end of the file")?;
    // Opcode and record length come first.
    let body = map.get(start + 9..end).ok_or("it is too short")?;
    let (header, data) = match mcap::read::parse_record(mcap::records::op::CHUNK, body) {
        Ok(mcap::records::Record::Chunk { header, data }) => (header, data),
        Ok(_) => return Err("the index points at something else".into()),
        Err(e) => return Err(format!("its header does not parse: {e}")),
    };
    let size = header.uncompressed_size as usize;
    if size > MAX_CHUNK {
        return Err(format!("it claims {size} bytes uncompressed"));
    }
    let ChunkBuffer { zstd, data: out } = buffer;
    let raw: &'a [u8] = match (header.compression.as_str(), data) {
        ("", Cow::Borrowed(d)) => d,
        ("", Cow::Owned(d)) => {
            *out = d;
            out
        }
        ("zstd", d) => {
            let dctx = match zstd {
                Some(z) => z,
                None => zstd.insert(zstd::bulk::Decompressor::new().map_err(|e| format!("zstd: {e}"))?),
            };
            out.clear();
            out.reserve(size);
            dctx.decompress_to_buffer(&d, out).map_err(|e| format!("zstd: {e}"))?;
            out
        }
        ("lz4", d) => {
            out.clear();
            std::io::Read::read_to_end(&mut lz4::Decoder::new(&d[..]).map_err(|e| format!("lz4: {e}"))?, out)
                .map_err(|e| format!("lz4: {e}"))?;
            out
        }
        (other, _) => return Err(format!("unknown compression {other:?}")),
    };
    if raw.len() != size {
        return Err(format!("it decompresses to {} bytes, its header says {size}", raw.len()));
    }
    if header.uncompressed_crc != 0 {
        let crc = crc32fast::hash(raw);
        if crc != header.uncompressed_crc {
            return Err(format!("CRC {crc:08x} where the chunk says {:08x}", header.uncompressed_crc));
        }
    }
    Ok(raw)
}

/// The largest chunk camal decompresses (far above what writers produce, and a bound
/// against a corrupt size field).
const MAX_CHUNK: usize = 1 << 31;
