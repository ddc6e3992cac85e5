//! Image messages as robot drive logs (MCAP) carry them: ROS 2 and ROS 1
//! `sensor_msgs` Image / CompressedImage and Foxglove RawImage / CompressedImage (protobuf
//! or JSON), decoded into RGB8 frames.
//!
//! This module knows message layouts and pixel encodings only; finding the messages in a
//! log is the MCAP reader's job, and it adds the file, topic and log time to our errors.
//! Log files come from anywhere, so every length and offset is checked: a bad message is
//! an `Err` with the reason, never a panic.

use std::borrow::Cow;
use std::cell::RefCell;

use base64::Engine as _;
use prost::Message as _;
use serde::Deserialize;

use fast_image_resize::PixelType;

use super::fit::{self, Fit};
use super::Frame;

mod compressed;
pub mod foxglove;
pub mod poses;

pub(crate) use compressed::decode_compressed;
#[cfg(test)]
use compressed::to_rgb8_in_place;

/// More pixels than any camera makes: a size beyond this is a corrupt message, and
/// refusing it keeps a bad width or height from asking for gigabytes.
const MAX_PIXELS: usize = 1 << 28;

/// The schema names of the image messages camal reads (as MCAP logs name them), in
/// every encoding [`classify`] takes for them.
pub const IMAGE_SCHEMAS: [&str; 6] = [
    "sensor_msgs/msg/Image",
    "sensor_msgs/Image",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/CompressedImage",
    "foxglove.RawImage",
    "foxglove.CompressedImage",
];

/// The image message kinds camal reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    /// `sensor_msgs/msg/Image`, CDR-encoded.
    Ros2Image,
    /// `sensor_msgs/msg/CompressedImage`, CDR-encoded.
    Ros2CompressedImage,
    /// `sensor_msgs/Image`, ROS 1 serialization.
    Ros1Image,
    /// `sensor_msgs/CompressedImage`, ROS 1 serialization.
    Ros1CompressedImage,
    /// `foxglove.CompressedImage` in the given encoding.
    FoxgloveCompressedImage(Encoding),
    /// `foxglove.RawImage` in the given encoding.
    FoxgloveRawImage(Encoding),
}

/// How a Foxglove message is serialized.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// Protobuf, schema encoding `protobuf`, message encoding `protobuf`.
    Protobuf,
    /// JSON, schema encoding `jsonschema`, message encoding `json`; `data` is base64.
    Json,
}

impl ImageKind {
    /// The message type's name as logs spell it, to say which layout an error is about.
    pub fn name(self) -> &'static str {
        match self {
            ImageKind::Ros2Image => "sensor_msgs/msg/Image",
            ImageKind::Ros2CompressedImage => "sensor_msgs/msg/CompressedImage",
            ImageKind::Ros1Image => "sensor_msgs/Image",
            ImageKind::Ros1CompressedImage => "sensor_msgs/CompressedImage",
            ImageKind::FoxgloveCompressedImage(_) => "foxglove.CompressedImage",
            ImageKind::FoxgloveRawImage(_) => "foxglove.RawImage",
        }
    }
}

/// Classifies a channel from its schema name, schema encoding and message encoding; None
/// if it is not an image channel camal can read.
pub fn classify(schema_name: &str, schema_encoding: &str, message_encoding: &str) -> Option<ImageKind> {
    match (schema_encoding, message_encoding) {
        // Some ROS 2 writers drop the `msg/` of the type name; the layout is the same.
        ("ros2msg", "cdr") => match schema_name {
            "sensor_msgs/msg/Image" | "sensor_msgs/Image" => Some(ImageKind::Ros2Image),
            "sensor_msgs/msg/CompressedImage" | "sensor_msgs/CompressedImage" => Some(ImageKind::Ros2CompressedImage),
            _ => None,
        },
        ("ros1msg", "ros1") => match schema_name {
            "sensor_msgs/Image" => Some(ImageKind::Ros1Image),
            "sensor_msgs/CompressedImage" => Some(ImageKind::Ros1CompressedImage),
            _ => None,
        },
        ("protobuf", "protobuf") => foxglove_kind(schema_name, Encoding::Protobuf),
        ("jsonschema", "json") => foxglove_kind(schema_name, Encoding::Json),
        _ => None,
    }
}

fn foxglove_kind(schema_name: &str, encoding: Encoding) -> Option<ImageKind> {
    match schema_name {
        "foxglove.CompressedImage" => Some(ImageKind::FoxgloveCompressedImage(encoding)),
        "foxglove.RawImage" => Some(ImageKind::FoxgloveRawImage(encoding)),
        _ => None,
    }
}

/// Decodes one message's bytes into `frame` (its `width`, `height` and `rgb`; the other
/// fields are the caller's), returning the header stamp in nanoseconds: None if the
/// message has no header time or it is zero (never set), so the caller falls back to the
/// log time.
///
/// `frame.rgb` keeps its capacity: when sizes repeat, decoding allocates nothing beyond
/// what the image crate's JPEG/PNG decoders do (and, for JSON, serde_json). On `Err`
/// the frame's pixels are unspecified.
pub fn decode(kind: ImageKind, data: &[u8], frame: &mut Frame) -> Result<Option<i64>, String> {
    decode_for(kind, data, frame, None)
}

/// [`decode`], with the image reduced towards `fit` where it is more than twice it (see
/// [`crate::source::fit`]).
pub fn decode_for(kind: ImageKind, data: &[u8], frame: &mut Frame, fit: Option<Fit>) -> Result<Option<i64>, String> {
    match kind {
        ImageKind::Ros2Image => {
            let mut r = Reader::cdr(data)?;
            let stamp = r.ros2_header()?;
            let image = r.ros_image()?;
            image.to_rgb8(kind, frame, fit)?;
            Ok(stamp)
        }
        ImageKind::Ros1Image => {
            let mut r = Reader::ros1(data);
            let stamp = r.ros1_header()?;
            let image = r.ros_image()?;
            image.to_rgb8(kind, frame, fit)?;
            Ok(stamp)
        }
        ImageKind::Ros2CompressedImage => {
            let mut r = Reader::cdr(data)?;
            let stamp = r.ros2_header()?;
            let format = r.string("format")?;
            let bytes = r.bytes("data")?;
            decode_compressed(&String::from_utf8_lossy(format), bytes, frame, fit)?;
            Ok(stamp)
        }
        ImageKind::Ros1CompressedImage => {
            let mut r = Reader::ros1(data);
            let stamp = r.ros1_header()?;
            let format = r.string("format")?;
            let bytes = r.bytes("data")?;
            decode_compressed(&String::from_utf8_lossy(format), bytes, frame, fit)?;
            Ok(stamp)
        }
        ImageKind::FoxgloveRawImage(Encoding::Protobuf) => PROTO_RAW.with_borrow_mut(|msg| {
            // Merging into a kept message reuses its buffers: no allocation per frame.
            msg.clear();
            msg.merge(data).map_err(|e| format!("cannot decode foxglove.RawImage protobuf: {e}"))?;
            let stamp = msg.timestamp.as_ref().map(|t| stamp_ns(t.seconds, i64::from(t.nanos))).transpose()?;
            let image = RawImage {
                width: msg.width,
                height: msg.height,
                encoding: msg.encoding.as_bytes(),
                big_endian: false,
                step: msg.step,
                data: &msg.data,
            };
            image.to_rgb8(kind, frame, fit)?;
            Ok(stamp.flatten())
        }),
        ImageKind::FoxgloveCompressedImage(Encoding::Protobuf) => PROTO_COMPRESSED.with_borrow_mut(|msg| {
            msg.clear();
            msg.merge(data).map_err(|e| format!("cannot decode foxglove.CompressedImage protobuf: {e}"))?;
            let stamp = msg.timestamp.as_ref().map(|t| stamp_ns(t.seconds, i64::from(t.nanos))).transpose()?;
            decode_compressed(&msg.format, &msg.data, frame, fit)?;
            Ok(stamp.flatten())
        }),
        ImageKind::FoxgloveRawImage(Encoding::Json) => {
            let msg: JsonRawImage =
                serde_json::from_slice(data).map_err(|e| format!("cannot decode foxglove.RawImage JSON: {e}"))?;
            let stamp = msg.timestamp.map(JsonTime::stamp_ns).transpose()?;
            BASE64_SCRATCH.with_borrow_mut(|bytes| {
                decode_base64(&msg.data, bytes)?;
                let image = RawImage {
                    width: msg.width,
                    height: msg.height,
                    encoding: msg.encoding.as_bytes(),
                    // The Foxglove schema defines its 16-bit encodings as little-endian.
                    big_endian: false,
                    step: msg.step,
                    data: bytes,
                };
                image.to_rgb8(kind, frame, fit)
            })?;
            Ok(stamp.flatten())
        }
        ImageKind::FoxgloveCompressedImage(Encoding::Json) => {
            let msg: JsonCompressedImage = serde_json::from_slice(data)
                .map_err(|e| format!("cannot decode foxglove.CompressedImage JSON: {e}"))?;
            let stamp = msg.timestamp.map(JsonTime::stamp_ns).transpose()?;
            BASE64_SCRATCH.with_borrow_mut(|bytes| {
                decode_base64(&msg.data, bytes)?;
                decode_compressed(&msg.format, bytes, frame, fit)
            })?;
            Ok(stamp.flatten())
        }
    }
}

/// Seconds and nanoseconds to nanoseconds; Ok(None) for the zero stamp that writers leave
/// when they never set the time.
fn stamp_ns(sec: i64, nsec: i64) -> Result<Option<i64>, String> {
    if sec == 0 && nsec == 0 {
        return Ok(None);
    }
    sec.checked_mul(1_000_000_000)
        .and_then(|s| s.checked_add(nsec))
        .map(Some)
        .ok_or_else(|| format!("header stamp {sec} s {nsec} ns is out of range"))
}

/// Reads ROS 2 CDR (aligned, either byte order) or ROS 1 (packed, little-endian) fields.
struct Reader<'a> {
    /// The message after any encapsulation header; CDR alignment counts from its start.
    data: &'a [u8],
    pos: usize,
    big_endian: bool,
    /// CDR aligns primitives to their size; ROS 1 packs them.
    aligned: bool,
    /// "CDR" or "ROS 1", for truncation messages.
    what: &'static str,
    /// Where CDR aligns 8-byte primitives: 8, but 4 in CDR2.
    align8: usize,
}

impl<'a> Reader<'a> {
    fn cdr(message: &'a [u8]) -> Result<Self, String> {
        let Some((header, data)) = message.split_first_chunk::<4>() else {
            return Err("CDR message truncated reading the encapsulation header".into());
        };
        // Plain CDR2 (0x06/0x07) lays out these types exactly as CDR does, since none
        // has a field wider than 4 bytes; the parameter-list and delimited forms differ.
        let (big_endian, align8) = match (header[0], header[1]) {
            (0, 0x00) => (true, 8),
            (0, 0x01) => (false, 8),
            (0, 0x06) => (true, 4),
            (0, 0x07) => (false, 4),
            (a, b) => return Err(format!("unsupported CDR encapsulation 0x{a:02x}{b:02x}")),
        };
        Ok(Reader { data, pos: 0, big_endian, aligned: true, what: "CDR", align8 })
    }

    fn ros1(data: &'a [u8]) -> Self {
        Reader { data, pos: 0, big_endian: false, aligned: false, what: "ROS 1", align8: 1 }
    }

    /// Moves to the next multiple of `n` (CDR only; ROS 1 packs its fields).
    fn align(&mut self, n: usize, field: &str) -> Result<(), String> {
        if self.aligned {
            let aligned = self.pos.next_multiple_of(n);
            if aligned > self.data.len() {
                return Err(self.truncated(field));
            }
            self.pos = aligned;
        }
        Ok(())
    }

    fn i8(&mut self, field: &str) -> Result<i8, String> {
        Ok(self.u8(field)? as i8)
    }

    fn u16(&mut self, field: &str) -> Result<u16, String> {
        self.align(2, field)?;
        let b: [u8; 2] = self.take(2, field)?.try_into().map_err(|_| self.truncated(field))?;
        Ok(if self.big_endian { u16::from_be_bytes(b) } else { u16::from_le_bytes(b) })
    }

    fn f64(&mut self, field: &str) -> Result<f64, String> {
        self.align(self.align8, field)?;
        let b: [u8; 8] = self.take(8, field)?.try_into().map_err(|_| self.truncated(field))?;
        Ok(if self.big_endian { f64::from_be_bytes(b) } else { f64::from_le_bytes(b) })
    }

    fn truncated(&self, field: &str) -> String {
        format!("{} message truncated reading field `{field}`", self.what)
    }

    fn take(&mut self, n: usize, field: &str) -> Result<&'a [u8], String> {
        let end = self.pos.checked_add(n).filter(|&end| end <= self.data.len()).ok_or_else(|| self.truncated(field))?;
        let bytes = &self.data[self.pos..end];
        self.pos = end;
        Ok(bytes)
    }

    fn u8(&mut self, field: &str) -> Result<u8, String> {
        Ok(self.take(1, field)?[0])
    }

    fn u32(&mut self, field: &str) -> Result<u32, String> {
        self.align(4, field)?;
        let b: [u8; 4] = self.take(4, field)?.try_into().map_err(|_| self.truncated(field))?;
        Ok(if self.big_endian { u32::from_be_bytes(b) } else { u32::from_le_bytes(b) })
    }

    /// A length-prefixed byte sequence (`sequence<uint8>` / `uint8[]`), borrowed.
    fn bytes(&mut self, field: &str) -> Result<&'a [u8], String> {
        let n = self.u32(field)? as usize;
        self.take(n, field)
    }

    /// A string's bytes; CDR counts and stores a terminating NUL, which is dropped.
    fn string(&mut self, field: &str) -> Result<&'a [u8], String> {
        let s = self.bytes(field)?;
        Ok(if self.aligned { s.strip_suffix(&[0]).unwrap_or(s) } else { s })
    }

    /// std_msgs/Header of ROS 2: stamp {int32 sec, uint32 nanosec}, frame_id.
    fn ros2_header(&mut self) -> Result<Option<i64>, String> {
        let sec = self.u32("header.stamp.sec")? as i32;
        let nanosec = self.u32("header.stamp.nanosec")?;
        self.string("header.frame_id")?;
        stamp_ns(i64::from(sec), i64::from(nanosec))
    }

    /// std_msgs/Header of ROS 1: seq, stamp {uint32 secs, uint32 nsecs}, frame_id.
    fn ros1_header(&mut self) -> Result<Option<i64>, String> {
        self.u32("header.seq")?;
        let secs = self.u32("header.stamp.secs")?;
        let nsecs = self.u32("header.stamp.nsecs")?;
        self.string("header.frame_id")?;
        stamp_ns(i64::from(secs), i64::from(nsecs))
    }

    /// The body of sensor_msgs/Image after its header (same fields in ROS 1 and 2).
    fn ros_image(&mut self) -> Result<RawImage<'a>, String> {
        let height = self.u32("height")?;
        let width = self.u32("width")?;
        let encoding = self.string("encoding")?;
        let big_endian = self.u8("is_bigendian")? != 0;
        let step = self.u32("step")?;
        let data = self.bytes("data")?;
        Ok(RawImage { width, height, encoding, big_endian, step, data })
    }
}

/// An uncompressed image as the messages describe it, pixels borrowed from the message.
struct RawImage<'a> {
    width: u32,
    height: u32,
    encoding: &'a [u8],
    /// Byte order of 16-bit samples.
    big_endian: bool,
    step: u32,
    data: &'a [u8],
}

/// Pixel layouts of raw images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pixel {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    Mono8,
    Mono16,
    Rgb16,
    Bgr16,
    Rgba16,
    Bgra16,
    /// YUV 4:2:2 as [U, Y0, V, Y1].
    Uyvy,
    /// YUV 4:2:2 as [Y0, U, Y1, V].
    Yuyv,
}

/// Encoding names (compared ignoring ASCII case). The OpenCV-style `nUCc` names mean
/// what cv_bridge takes them to mean: 3 and 4 channels are BGR(A).
const ENCODINGS: &[(&str, Pixel)] = &[
    ("rgb8", Pixel::Rgb8),
    ("bgr8", Pixel::Bgr8),
    ("8UC3", Pixel::Bgr8),
    ("rgba8", Pixel::Rgba8),
    ("bgra8", Pixel::Bgra8),
    ("8UC4", Pixel::Bgra8),
    ("mono8", Pixel::Mono8),
    ("8UC1", Pixel::Mono8),
    ("mono16", Pixel::Mono16),
    ("16UC1", Pixel::Mono16),
    ("rgb16", Pixel::Rgb16),
    ("bgr16", Pixel::Bgr16),
    ("16UC3", Pixel::Bgr16),
    ("rgba16", Pixel::Rgba16),
    ("bgra16", Pixel::Bgra16),
    ("16UC4", Pixel::Bgra16),
    ("uyvy", Pixel::Uyvy),
    ("yuv422", Pixel::Uyvy),
    ("yuyv", Pixel::Yuyv),
    ("yuv422_yuy2", Pixel::Yuyv),
];

impl Pixel {
    fn parse(encoding: &[u8]) -> Option<Pixel> {
        ENCODINGS.iter().find(|(name, _)| name.as_bytes().eq_ignore_ascii_case(encoding)).map(|&(_, p)| p)
    }

    fn bytes_per_pixel(self) -> usize {
        match self {
            Pixel::Mono8 => 1,
            Pixel::Mono16 | Pixel::Uyvy | Pixel::Yuyv => 2,
            Pixel::Rgb8 | Pixel::Bgr8 => 3,
            Pixel::Rgba8 | Pixel::Bgra8 => 4,
            Pixel::Rgb16 | Pixel::Bgr16 => 6,
            Pixel::Rgba16 | Pixel::Bgra16 => 8,
        }
    }
}

/// Checks a decoder's or a message's dimensions; returns the pixel count. `what` names
/// the image for the error, built only on failure so that good frames allocate nothing.
fn pixel_count(width: usize, height: usize, what: impl FnOnce() -> String) -> Result<usize, String> {
    if width == 0 || height == 0 {
        return Err(format!("{} is {width}x{height}: it has no pixels", what()));
    }
    width
        .checked_mul(height)
        .filter(|&n| n <= MAX_PIXELS)
        .ok_or_else(|| format!("{} is {width}x{height}: more than 2^28 pixels, not a camera image", what()))
}

impl RawImage<'_> {
    fn to_rgb8(&self, kind: ImageKind, frame: &mut Frame, fit: Option<Fit>) -> Result<(), String> {
        let name = kind.name();
        let encoding = String::from_utf8_lossy(self.encoding);
        let pixel = Pixel::parse(self.encoding).ok_or_else(|| format!("unsupported pixel encoding {encoding:?}"))?;
        let (width, height) = (self.width as usize, self.height as usize);
        let pixels = pixel_count(width, height, || format!("{name} {encoding}"))?;
        if matches!(pixel, Pixel::Uyvy | Pixel::Yuyv) && width % 2 != 0 {
            // Two pixels share one U and V: an odd width leaves the last one without its V.
            return Err(format!("{name} {width}x{height} {encoding} needs an even width"));
        }
        let row = width.checked_mul(pixel.bytes_per_pixel()).ok_or("row size overflows")?;
        let step = self.step as usize;
        if step < row {
            return Err(format!(
                "{name} {width}x{height} {encoding} has step {step}, less than the {row} bytes of a row"
            ));
        }
        // The last row's padding may be missing: only the bytes the pixels use are required.
        let needed = step.checked_mul(height - 1).and_then(|n| n.checked_add(row)).ok_or("image size overflows")?;
        if self.data.len() < needed {
            return Err(format!(
                "{name} {width}x{height} {encoding} with step {step} needs {needed} bytes of data, message has {}",
                self.data.len()
            ));
        }
        (frame.source_width, frame.source_height) = (width, height);
        let hi = if self.big_endian { 0 } else { 1 };
        if let Some(fit) = fit.filter(|f| f.reduces(width, height)) {
            if self.reduce_fused(pixel, step == row, fit, frame)? {
                return Ok(());
            }
            // Conversion first, into the thread's scratch image, then the area filter.
            fit::with_scratch(|rgb| {
                rgb.resize(pixels * 3, 0);
                for (src, out) in self.data.chunks(step).zip(rgb.chunks_exact_mut(width * 3)) {
                    convert_row(pixel, hi, &src[..row], out);
                }
                let target = fit.target(width, height);
                fit::area(&rgb[..pixels * 3], (width, height), PixelType::U8x3, target, &mut frame.rgb)?;
                (frame.width, frame.height) = target;
                Ok::<(), String>(())
            })?;
            return Ok(());
        }
        frame.rgb.resize(pixels * 3, 0);
        for (src, out) in self.data.chunks(step).zip(frame.rgb.chunks_exact_mut(width * 3)) {
            convert_row(pixel, hi, &src[..row], out);
        }
        frame.width = width;
        frame.height = height;
        Ok(())
    }

    /// The area filter run on the message's own pixels, 8-bit layouts whose rows are
    /// contiguous, then the conversion of the small result only (colour conversion is
    /// per pixel and YUV's is affine, so filtering first changes nothing but rounding).
    /// YUV 4:2:2 is filtered as pairs of pixels (Y0 U Y1 V), each pair becoming one pixel
    /// of the mean of its two Ys. False where it does not apply.
    fn reduce_fused(&self, pixel: Pixel, contiguous: bool, fit: Fit, frame: &mut Frame) -> Result<bool, String> {
        let (width, height) = (self.width as usize, self.height as usize);
        let (tw, th) = fit.target(width, height);
        let (layout, src_w) = match pixel {
            Pixel::Rgb8 | Pixel::Bgr8 => (PixelType::U8x3, width),
            Pixel::Rgba8 | Pixel::Bgra8 => (PixelType::U8x4, width),
            Pixel::Mono8 => (PixelType::U8, width),
            // A pair per output pixel: only where pairs still outnumber output columns.
            Pixel::Uyvy | Pixel::Yuyv if width / 2 >= tw => (PixelType::U8x4, width / 2),
            _ => return Ok(false),
        };
        if !contiguous {
            return Ok(false);
        }
        let bytes = src_w * height * layout.size();
        let reduced = fit::with_scratch(|small| -> Result<(), String> {
            fit::area(&self.data[..bytes], (src_w, height), layout, (tw, th), small)?;
            frame.rgb.resize(tw * th * 3, 0);
            let row = tw * layout.size();
            for (src, out) in small.chunks_exact(row).zip(frame.rgb.chunks_exact_mut(tw * 3)) {
                match pixel {
                    Pixel::Uyvy => {
                        for (s, o) in src.chunks_exact(4).zip(out.chunks_exact_mut(3)) {
                            yuv_one(mean(s[1], s[3]), s[0], s[2], o);
                        }
                    }
                    Pixel::Yuyv => {
                        for (s, o) in src.chunks_exact(4).zip(out.chunks_exact_mut(3)) {
                            yuv_one(mean(s[0], s[2]), s[1], s[3], o);
                        }
                    }
                    _ => convert_row(pixel, 0, src, out),
                }
            }
            Ok(())
        });
        reduced?;
        (frame.width, frame.height) = (tw, th);
        Ok(true)
    }
}

/// The rounded mean of two samples.
fn mean(a: u8, b: u8) -> u8 {
    (u16::from(a) + u16::from(b)).div_ceil(2) as u8
}

/// One pixel of Y, U, V to RGB, as [`yuv_pair`] converts each of its two.
fn yuv_one(y: u8, u: u8, v: u8, out: &mut [u8]) {
    let mut pair = [0u8; 6];
    yuv_pair(y, y, u, v, &mut pair);
    out.copy_from_slice(&pair[..3]);
}

/// Converts one row to RGB8. `hi` is the index of the high byte in a 16-bit sample;
/// 16-bit values become 8-bit by keeping that byte.
fn convert_row(pixel: Pixel, hi: usize, src: &[u8], out: &mut [u8]) {
    match pixel {
        Pixel::Rgb8 => out.copy_from_slice(src),
        Pixel::Bgr8 => {
            for (s, o) in src.chunks_exact(3).zip(out.chunks_exact_mut(3)) {
                o.copy_from_slice(&[s[2], s[1], s[0]]);
            }
        }
        Pixel::Rgba8 => {
            for (s, o) in src.chunks_exact(4).zip(out.chunks_exact_mut(3)) {
                o.copy_from_slice(&s[..3]);
            }
        }
        Pixel::Bgra8 => {
            for (s, o) in src.chunks_exact(4).zip(out.chunks_exact_mut(3)) {
                o.copy_from_slice(&[s[2], s[1], s[0]]);
            }
        }
        Pixel::Mono8 => {
            for (&s, o) in src.iter().zip(out.chunks_exact_mut(3)) {
                o.fill(s);
            }
        }
        Pixel::Mono16 => {
            for (s, o) in src.chunks_exact(2).zip(out.chunks_exact_mut(3)) {
                o.fill(s[hi]);
            }
        }
        Pixel::Rgb16 => {
            for (s, o) in src.chunks_exact(6).zip(out.chunks_exact_mut(3)) {
                o.copy_from_slice(&[s[hi], s[2 + hi], s[4 + hi]]);
            }
        }
        Pixel::Bgr16 => {
            for (s, o) in src.chunks_exact(6).zip(out.chunks_exact_mut(3)) {
                o.copy_from_slice(&[s[4 + hi], s[2 + hi], s[hi]]);
            }
        }
        Pixel::Rgba16 => {
            for (s, o) in src.chunks_exact(8).zip(out.chunks_exact_mut(3)) {
                o.copy_from_slice(&[s[hi], s[2 + hi], s[4 + hi]]);
            }
        }
        Pixel::Bgra16 => {
            for (s, o) in src.chunks_exact(8).zip(out.chunks_exact_mut(3)) {
                o.copy_from_slice(&[s[4 + hi], s[2 + hi], s[hi]]);
            }
        }
        Pixel::Uyvy => {
            for (s, o) in src.chunks_exact(4).zip(out.chunks_exact_mut(6)) {
                yuv_pair(s[1], s[3], s[0], s[2], o);
            }
        }
        Pixel::Yuyv => {
            for (s, o) in src.chunks_exact(4).zip(out.chunks_exact_mut(6)) {
                yuv_pair(s[0], s[2], s[1], s[3], o);
            }
        }
    }
}

/// Two pixels sharing U and V, to RGB by BT.601 with studio-range Y'CbCr (Y 16..235),
/// as OpenCV, and so cv_bridge, converts YUV 4:2:2. Fixed point, 8 fraction bits.
fn yuv_pair(y0: u8, y1: u8, u: u8, v: u8, out: &mut [u8]) {
    let d = i32::from(u) - 128;
    let e = i32::from(v) - 128;
    let (r, g, b) = (409 * e, -100 * d - 208 * e, 516 * d);
    for (y, o) in [y0, y1].into_iter().zip(out.chunks_exact_mut(3)) {
        let c = 298 * (i32::from(y) - 16) + 128;
        let clamp = |x: i32| (x >> 8).clamp(0, 255) as u8;
        o.copy_from_slice(&[clamp(c + r), clamp(c + g), clamp(c + b)]);
    }
}

thread_local! {
    // Decode workers are long-lived threads: a message kept per thread lets prost and
    // base64 reuse the previous frame's buffers instead of allocating each frame.
    static PROTO_RAW: RefCell<foxglove::RawImage> = RefCell::new(foxglove::RawImage::default());
    static PROTO_COMPRESSED: RefCell<foxglove::CompressedImage> = RefCell::new(foxglove::CompressedImage::default());
    static BASE64_SCRATCH: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

/// Foxglove JSON time: the jsonschema says `{sec, nsec}`; protobuf-style JSON writers
/// use `{seconds, nanos}`.
#[derive(Deserialize)]
struct JsonTime {
    #[serde(default, alias = "seconds")]
    sec: i64,
    #[serde(default, alias = "nanos", alias = "nanosec")]
    nsec: i64,
}

impl JsonTime {
    fn stamp_ns(self) -> Result<Option<i64>, String> {
        stamp_ns(self.sec, self.nsec)
    }
}

#[derive(Deserialize)]
struct JsonRawImage<'a> {
    #[serde(default)]
    timestamp: Option<JsonTime>,
    width: u32,
    height: u32,
    #[serde(borrow)]
    encoding: Cow<'a, str>,
    step: u32,
    #[serde(borrow)]
    data: Cow<'a, str>,
}

#[derive(Deserialize)]
struct JsonCompressedImage<'a> {
    #[serde(default)]
    timestamp: Option<JsonTime>,
    #[serde(borrow)]
    data: Cow<'a, str>,
    #[serde(default, borrow)]
    format: Cow<'a, str>,
}

/// Standard-alphabet base64, padded or not.
const BASE64: base64::engine::GeneralPurpose = base64::engine::GeneralPurpose::new(
    &base64::alphabet::STANDARD,
    base64::engine::GeneralPurposeConfig::new()
        .with_decode_padding_mode(base64::engine::DecodePaddingMode::Indifferent),
);

fn decode_base64(text: &str, out: &mut Vec<u8>) -> Result<(), String> {
    out.clear();
    BASE64.decode_vec(text.as_bytes(), out).map_err(|e| format!("field `data` is not valid base64: {e}"))
}

#[cfg(test)]
mod tests;
