//! Where frames come from: image folders and MCAP drive logs.
//!
//! A source streams [`RawFrame`]s in traverse order (cheap: a path, or a message's
//! bytes); decode workers turn each into pixels with [`decode`]. Sources never hold
//! more than the frame being emitted, so memory does not grow with the log.

pub mod fit;
pub mod images;
pub mod mcap;
pub mod messages;

use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use fit::Fit;
pub use images::{ImageFolder, IMAGE_EXTENSIONS};
pub use mcap::{McapLog, Selection, StampSource};
pub use messages::IMAGE_SCHEMAS;

use crate::error::{Error, Result};
use messages::ImageKind;

/// One decoded frame: RGB8 pixels plus where it came from.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// Position in the traverse (0-based, after any selection).
    pub index: usize,
    pub stamp_ns: i64,
    /// File name or topic.
    pub name: String,
    /// The size of `rgb`: the image's own, or less where it was decoded for a [`Fit`].
    pub width: usize,
    pub height: usize,
    /// The image's own size, as the log or file has it (upright): what overlays on the
    /// original image (region boxes in `/camal/annotations`) are scaled to.
    pub source_width: usize,
    pub source_height: usize,
    /// `height x width x 3`, interleaved.
    pub rgb: Vec<u8>,
    /// Milliseconds spent reading and decoding it.
    pub decode_ms: f64,
    /// Something the user should hear about that did not stop the decoding (a JPEG
    /// cut short), naming the file or message.
    pub warning: Option<String>,
}

impl Frame {
    /// The image's own size (upright), `width x height` for a frame made by hand.
    pub fn source_size(&self) -> (usize, usize) {
        if self.source_width == 0 || self.source_height == 0 {
            (self.width, self.height)
        } else {
            (self.source_width, self.source_height)
        }
    }
}

/// What a frame's pixels are, before decoding.
#[derive(Debug, Clone)]
pub enum Payload {
    /// An image file.
    File(PathBuf),
    /// An image message of a log.
    Message { kind: ImageKind, data: Vec<u8>, log: Arc<Path>, log_time: u64, use_header_stamp: bool },
}

/// A frame as a source emits it.
#[derive(Debug, Clone)]
pub struct RawFrame {
    pub index: usize,
    pub stamp_ns: i64,
    /// File name, or topic.
    pub name: Arc<str>,
    pub payload: Payload,
}

/// A traverse: something that streams frames in order.
pub trait FrameSource: Sync {
    /// What to call it in messages (a path).
    fn describe(&self) -> String;
    /// How many frames it will emit, when known up front.
    fn len_hint(&self) -> Option<usize>;
    /// A fingerprint of the content and selection, for cache checks.
    fn fingerprint(&self) -> String;
    /// Emits the frames whose index passes `keep`, in order, until `emit` returns
    /// false. An error after some frames (a damaged log) comes back after them.
    fn stream(&self, keep: &dyn Fn(usize) -> bool, emit: &mut dyn FnMut(RawFrame) -> bool) -> Result<()>;
    /// Parts of the input skipped as damaged so far (a log's chunks that failed their
    /// CRC), one line each.
    fn damage(&self) -> Vec<String> {
        Vec::new()
    }
}

/// Message buffers the decode stage has finished with, for the source to fill again: a
/// camera-size raw frame is megabytes, and a fresh allocation for each frame cost its
/// page faults, more than reading it. Bounded: about the frames a pipeline has in
/// flight.
static PAYLOADS: std::sync::Mutex<Vec<Vec<u8>>> = std::sync::Mutex::new(Vec::new());
const PAYLOADS_KEPT: usize = 16;

/// A copy of a message's bytes, in a recycled buffer where one is free.
fn payload(bytes: &[u8]) -> Vec<u8> {
    let mut v = PAYLOADS.lock().unwrap_or_else(|p| p.into_inner()).pop().unwrap_or_default();
    v.clear();
    v.extend_from_slice(bytes);
    v
}

/// Hands a decoded frame's message buffer back for the source to reuse.
pub fn recycle(raw: RawFrame) {
    if let Payload::Message { data, .. } = raw.payload {
        let mut kept = PAYLOADS.lock().unwrap_or_else(|p| p.into_inner());
        if kept.len() < PAYLOADS_KEPT && data.capacity() > 0 {
            kept.push(data);
        }
    }
}

/// The order in which the CLI reads frames known only by their stamps and names (rows
/// that a distributed reader returned in no particular order): by log time, ties by
/// name, as a log written in time order streams them; an image folder's frames (no
/// clock: every stamp the same) by file name, as [`ImageFolder`] lists them. Returns
/// the positions of the frames in that order.
pub fn frame_order(stamps: &[i64], names: &[&str]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..stamps.len().min(names.len())).collect();
    order.sort_by(|&a, &b| stamps[a].cmp(&stamps[b]).then_with(|| names[a].cmp(names[b])));
    order
}

/// Feeds a file's identity for cache checks into `h`: its canonical path (so the same
/// file named by another relative path matches), size and modification time.
fn hash_file_identity(h: &mut sha2::Sha256, path: &Path) {
    use sha2::Digest;
    let canon = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    h.update(canon.to_string_lossy().as_bytes());
    if let Ok(m) = std::fs::metadata(path) {
        h.update(m.len().to_le_bytes());
        if let Ok(Ok(d)) = m.modified().map(|t| t.duration_since(std::time::UNIX_EPOCH)) {
            h.update(d.as_nanos().to_le_bytes());
        }
    }
}

/// Decodes a raw frame's pixels into `frame` (reusing its buffer), at full size.
pub fn decode(raw: &RawFrame, frame: &mut Frame) -> Result<()> {
    decode_for(raw, frame, None)
}

/// Decodes a raw frame's pixels into `frame` (reusing its buffer), reduced towards `fit`
/// where the image is more than twice it (a DCT-scaled JPEG decode, an area filter): what
/// the pipeline's decode stage does for the CNN's input. Smaller images decode exactly
/// as [`decode`] decodes them.
pub fn decode_for(raw: &RawFrame, frame: &mut Frame, fit: Option<Fit>) -> Result<()> {
    frame.index = raw.index;
    frame.stamp_ns = raw.stamp_ns;
    frame.name.clear();
    frame.name.push_str(&raw.name);
    frame.warning = None;
    match &raw.payload {
        Payload::File(path) => {
            // An unreadable file (a dangling symlink, a symlink loop) is a bad frame like
            // an undecodable one: it stops the run, or is skipped and counted.
            let bytes = std::fs::read(path)
                .map_err(|e| Error::Image { path: path.clone(), reason: format!("cannot read it: {e}") })?;
            images::decode_into_for(&bytes, path, frame, fit)?;
            if let Some(w) = &mut frame.warning {
                *w = format!("{}: {w}", path.display());
            }
            Ok(())
        }
        Payload::Message { kind, data, log, log_time, use_header_stamp } => {
            let stamp = messages::decode_for(*kind, data, frame, fit).map_err(|reason| Error::Message {
                path: log.to_path_buf(),
                topic: raw.name.to_string(),
                log_time: *log_time,
                reason,
            })?;
            if *use_header_stamp {
                if let Some(s) = stamp {
                    frame.stamp_ns = s;
                }
            }
            if let Some(w) = &mut frame.warning {
                *w = format!("{}: {} message at log time {log_time}: {w}", log.display(), raw.name);
            }
            Ok(())
        }
    }
}

/// Opens a traverse: a folder of images (every `selection.every`-th file), or an MCAP
/// log (with `selection`). Image folders have no clock and no topics: a time range or
/// a topic is refused for them rather than ignored.
pub fn open(path: &Path, selection: &Selection) -> Result<Box<dyn FrameSource>> {
    if path.is_dir() {
        if selection.start_s.is_some() || selection.end_s.is_some() {
            return Err(Error::Usage(format!(
                "{}: --start/--end select by log time, but an image folder has no clock (use --every, or an MCAP log)",
                path.display()
            )));
        }
        if !selection.topics.is_empty() {
            return Err(Error::Usage(format!("{}: --topic applies to MCAP logs, not image folders", path.display())));
        }
        let mut folder = ImageFolder::open(path)?;
        folder.keep_every(selection.every);
        Ok(Box::new(folder))
    } else if path.is_file() {
        Ok(Box::new(McapLog::open(path, selection)?))
    } else if path.exists() {
        Err(Error::Input {
            path: path.to_path_buf(),
            reason: "is neither a folder of images nor an MCAP log file (a FIFO, socket or device?): camal reads a \
                     traverse from a folder or a log file"
                .into(),
        })
    } else {
        Err(Error::Input { path: path.to_path_buf(), reason: "does not exist".into() })
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn frames_known_by_stamp_and_name_come_in_log_time_then_name_order() {
        let order = super::frame_order(&[30, 10, 20, 10], &["d", "b", "c", "a"]);
        assert_eq!(order, [3, 1, 2, 0]);
        // A folder: no clock, file names decide.
        assert_eq!(super::frame_order(&[-1, -1, -1], &["f2.png", "f10.png", "f1.png"]), [2, 1, 0]);
    }
}
