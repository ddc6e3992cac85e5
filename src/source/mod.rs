//! Where frames come from. Each source lists its frames up front (cheap: paths or
//! message offsets) and loads one frame's pixels on demand, in a decode worker.

pub mod images;

pub use images::ImageFolder;

/// One decoded frame: RGB8 pixels plus where it came from.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    /// Position in the traverse (0-based, after any selection).
    pub index: usize,
    pub stamp_ns: i64,
    /// File name or topic.
    pub name: String,
    pub width: usize,
    pub height: usize,
    /// `height x width x 3`, interleaved.
    pub rgb: Vec<u8>,
    /// Milliseconds spent reading and decoding it.
    pub decode_ms: f64,
}
