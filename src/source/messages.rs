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
use std::io::Cursor;

use base64::Engine as _;
use image::{ColorType, ImageDecoder, ImageFormat, ImageReader};
use prost::Message as _;
use serde::Deserialize;

use super::Frame;

/// More pixels than any camera makes: a size beyond this is a corrupt message, and
/// refusing it keeps a bad width or height from asking for gigabytes.
const MAX_PIXELS: usize = 1 << 28;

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
    match kind {
        ImageKind::Ros2Image => {
            let mut r = Reader::cdr(data)?;
            let stamp = r.ros2_header()?;
            let image = r.ros_image()?;
            image.to_rgb8(kind, frame)?;
            Ok(stamp)
        }
        ImageKind::Ros1Image => {
            let mut r = Reader::ros1(data);
            let stamp = r.ros1_header()?;
            let image = r.ros_image()?;
            image.to_rgb8(kind, frame)?;
            Ok(stamp)
        }
        ImageKind::Ros2CompressedImage => {
            let mut r = Reader::cdr(data)?;
            let stamp = r.ros2_header()?;
            let format = r.string("format")?;
            let bytes = r.bytes("data")?;
            decode_compressed(&String::from_utf8_lossy(format), bytes, frame)?;
            Ok(stamp)
        }
        ImageKind::Ros1CompressedImage => {
            let mut r = Reader::ros1(data);
            let stamp = r.ros1_header()?;
            let format = r.string("format")?;
            let bytes = r.bytes("data")?;
            decode_compressed(&String::from_utf8_lossy(format), bytes, frame)?;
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
            image.to_rgb8(kind, frame)?;
            Ok(stamp.flatten())
        }),
        ImageKind::FoxgloveCompressedImage(Encoding::Protobuf) => PROTO_COMPRESSED.with_borrow_mut(|msg| {
            msg.clear();
            msg.merge(data).map_err(|e| format!("cannot decode foxglove.CompressedImage protobuf: {e}"))?;
            let stamp = msg.timestamp.as_ref().map(|t| stamp_ns(t.seconds, i64::from(t.nanos))).transpose()?;
            decode_compressed(&msg.format, &msg.data, frame)?;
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
                image.to_rgb8(kind, frame)
            })?;
            Ok(stamp.flatten())
        }
        ImageKind::FoxgloveCompressedImage(Encoding::Json) => {
            let msg: JsonCompressedImage = serde_json::from_slice(data)
                .map_err(|e| format!("cannot decode foxglove.CompressedImage JSON: {e}"))?;
            let stamp = msg.timestamp.map(JsonTime::stamp_ns).transpose()?;
            BASE64_SCRATCH.with_borrow_mut(|bytes| {
                decode_base64(&msg.data, bytes)?;
                decode_compressed(&msg.format, bytes, frame)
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
}

impl<'a> Reader<'a> {
    fn cdr(message: &'a [u8]) -> Result<Self, String> {
        let Some((header, data)) = message.split_first_chunk::<4>() else {
            return Err("CDR message truncated reading the encapsulation header".into());
        };
        // Plain CDR2 (0x06/0x07) lays out these types exactly as CDR does, since none
        // has a field wider than 4 bytes; the parameter-list and delimited forms differ.
        let big_endian = match (header[0], header[1]) {
            (0, 0x00 | 0x06) => true,
            (0, 0x01 | 0x07) => false,
            (a, b) => return Err(format!("unsupported CDR encapsulation 0x{a:02x}{b:02x}")),
        };
        Ok(Reader { data, pos: 0, big_endian, aligned: true, what: "CDR" })
    }

    fn ros1(data: &'a [u8]) -> Self {
        Reader { data, pos: 0, big_endian: false, aligned: false, what: "ROS 1" }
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
        if self.aligned {
            // `pos` never exceeds the data length, so this cannot overflow.
            let aligned = self.pos.next_multiple_of(4);
            if aligned > self.data.len() {
                return Err(self.truncated(field));
            }
            self.pos = aligned;
        }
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
    fn to_rgb8(&self, kind: ImageKind, frame: &mut Frame) -> Result<(), String> {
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
        frame.rgb.resize(pixels * 3, 0);
        let hi = if self.big_endian { 0 } else { 1 };
        for (src, out) in self.data.chunks(step).zip(frame.rgb.chunks_exact_mut(width * 3)) {
            convert_row(pixel, hi, &src[..row], out);
        }
        frame.width = width;
        frame.height = height;
        Ok(())
    }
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

/// Picks the decoder for a compressed image. The format string is free-form: "jpeg",
/// "png", or image_transport's "bgr8; jpeg compressed bgr8", "rgb8; compressed bgr8".
/// image_transport's "jpeg compressed bgr8" payloads are ordinary JPEGs (decoders output
/// RGB), so no channel swap is needed whatever the string says about bgr.
fn compressed_format(format: &str, data: &[u8]) -> Result<ImageFormat, String> {
    if format.to_ascii_lowercase().contains("compresseddepth") {
        return Err(format!("compressed depth images ({format:?}) are not supported"));
    }
    // The magic bytes are what the decoder will see, so they win over a mislabelled string.
    if let Ok(f @ (ImageFormat::Jpeg | ImageFormat::Png)) = image::guess_format(data) {
        return Ok(f);
    }
    // Unrecognised bytes in a named format: let that decoder say what is wrong with them.
    for token in format.split(|c: char| !c.is_ascii_alphanumeric()) {
        if token.eq_ignore_ascii_case("jpeg") || token.eq_ignore_ascii_case("jpg") {
            return Ok(ImageFormat::Jpeg);
        }
        if token.eq_ignore_ascii_case("png") {
            return Ok(ImageFormat::Png);
        }
    }
    Err(format!("unsupported compressed image format {format:?} (camal reads JPEG and PNG), and the data is neither"))
}

/// Decodes JPEG or PNG bytes into `frame` as RGB8, decoding straight into its buffer.
pub(crate) fn decode_compressed(format: &str, data: &[u8], frame: &mut Frame) -> Result<(), String> {
    let image_format = compressed_format(format, data)?;
    let label = if image_format == ImageFormat::Png { "png" } else { "jpeg" };
    let fail = |e: image::ImageError| format!("cannot decode {label}: {e}");
    if image_format == ImageFormat::Png {
        check_png_palette(data)?;
    }
    let mut decoder = ImageReader::with_format(Cursor::new(data), image_format).into_decoder().map_err(fail)?;
    // As image viewers do: a phone or camera JPEG stored sideways is shown upright.
    let orientation = decoder.orientation().unwrap_or(image::metadata::Orientation::NoTransforms);
    let (w, h) = decoder.dimensions();
    let (width, height) = (w as usize, h as usize);
    let pixels = pixel_count(width, height, || format!("{label} image"))?;
    // Each byte holds a bounded number of pixels: deflate expands at most 1032-fold and a
    // PNG pixel takes at least 1 bit; a JPEG codes each 8x8 block with at least 1 bit. A
    // header claiming more is corrupt: refusing it keeps a few bytes from allocating a
    // 2^28-pixel frame (the JPEG decoder pads missing scan data, so it would "decode").
    let per_byte = if image_format == ImageFormat::Png { 8 * 1032 } else { 64 * 8 };
    if pixels > data.len().saturating_mul(per_byte) {
        return Err(format!("{label} image is {width}x{height}, more pixels than its {} bytes can hold", data.len()));
    }
    let color = decoder.color_type();
    let total = usize::try_from(decoder.total_bytes()).map_err(|_| format!("{label} image is too large"))?;
    if total != pixels * usize::from(color.bytes_per_pixel()) {
        return Err(format!("{label} decoder reports an inconsistent size"));
    }
    // Decoding into the frame's own buffer and converting there avoids a second image.
    frame.rgb.resize(total.max(pixels * 3), 0);
    decoder.read_image(&mut frame.rgb[..total]).map_err(fail)?;
    to_rgb8_in_place(&mut frame.rgb, pixels, color)?;
    frame.rgb.truncate(pixels * 3);
    frame.width = width;
    frame.height = height;
    if orientation != image::metadata::Orientation::NoTransforms {
        let pixels = std::mem::take(&mut frame.rgb);
        let img = image::RgbImage::from_raw(w, h, pixels).ok_or("decoded size does not match the image")?;
        let mut img = image::DynamicImage::ImageRgb8(img);
        img.apply_orientation(orientation);
        let img = img.into_rgb8();
        (frame.width, frame.height) = (img.width() as usize, img.height() as usize);
        frame.rgb = img.into_raw();
    }
    // The JPEG decoder fills what is missing with grey rather than failing: a file cut
    // short would silently become a different image.
    if image_format == ImageFormat::Jpeg && !data[data.len().saturating_sub(32)..].windows(2).any(|w| w == [0xFF, 0xD9])
    {
        frame.warning =
            Some("JPEG data is cut short (no end-of-image marker): the missing part decodes as grey".into());
    }
    Ok(())
}

/// png 0.18.1 panics expanding an indexed image whose PLTE chunk length is not a multiple
/// of 3 (image-rs/image-png#694, fixed upstream after that release). Such a palette is
/// invalid anyway, so it is refused here, before the decoder sees it.
fn check_png_palette(data: &[u8]) -> Result<(), String> {
    // After the 8-byte signature, chunks of length (4), type (4), data, CRC (4).
    let mut rest = data.get(8..).unwrap_or_default();
    while let Some((&[a, b, c, d], tail)) = rest.split_first_chunk::<4>() {
        let len = u32::from_be_bytes([a, b, c, d]) as usize;
        if tail.starts_with(b"PLTE") && len % 3 != 0 {
            return Err(format!("cannot decode png: PLTE chunk of {len} bytes is not a list of RGB triples"));
        }
        // A truncated chunk ends the walk; the decoder reports it.
        let Some(next) = len.checked_add(8).and_then(|n| tail.get(n..)) else { break };
        rest = next;
    }
    Ok(())
}

/// Rewrites `pixels` pixels of `color` at the start of `buf` as RGB8, in place.
/// `buf` holds at least `pixels * max(3, bytes per pixel)` bytes. Layouts narrower than
/// RGB8 expand from the end backwards and wider ones shrink from the front, so each
/// pixel is read before anything overwrites it. 16-bit samples are native-endian.
fn to_rgb8_in_place(buf: &mut [u8], pixels: usize, color: ColorType) -> Result<(), String> {
    let hi16 = |b: &[u8], i: usize| (u16::from_ne_bytes([b[i], b[i + 1]]) >> 8) as u8;
    let f32_8 = |b: &[u8], i: usize| {
        let v = f32::from_ne_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        // NaN becomes 0 through the saturating cast.
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    match color {
        ColorType::Rgb8 => {}
        ColorType::L8 => {
            for i in (0..pixels).rev() {
                let v = buf[i];
                buf[3 * i..3 * i + 3].fill(v);
            }
        }
        ColorType::La8 => {
            for i in (0..pixels).rev() {
                let v = buf[2 * i];
                buf[3 * i..3 * i + 3].fill(v);
            }
        }
        ColorType::L16 => {
            for i in (0..pixels).rev() {
                let v = hi16(buf, 2 * i);
                buf[3 * i..3 * i + 3].fill(v);
            }
        }
        ColorType::Rgba8 => {
            for i in 0..pixels {
                buf.copy_within(4 * i..4 * i + 3, 3 * i);
            }
        }
        ColorType::La16 => {
            for i in 0..pixels {
                let v = hi16(buf, 4 * i);
                buf[3 * i..3 * i + 3].fill(v);
            }
        }
        ColorType::Rgb16 | ColorType::Rgba16 => {
            let bpp = usize::from(color.bytes_per_pixel());
            for i in 0..pixels {
                let rgb = [hi16(buf, bpp * i), hi16(buf, bpp * i + 2), hi16(buf, bpp * i + 4)];
                buf[3 * i..3 * i + 3].copy_from_slice(&rgb);
            }
        }
        ColorType::Rgb32F | ColorType::Rgba32F => {
            let bpp = usize::from(color.bytes_per_pixel());
            for i in 0..pixels {
                let rgb = [f32_8(buf, bpp * i), f32_8(buf, bpp * i + 4), f32_8(buf, bpp * i + 8)];
                buf[3 * i..3 * i + 3].copy_from_slice(&rgb);
            }
        }
        other => return Err(format!("unsupported decoded colour type {other:?}")),
    }
    Ok(())
}

/// Foxglove's protobuf schemas (foxglove-sdk `schemas/proto/foxglove/*.proto`), as prost
/// structs. Field numbers are the schema's, not in declaration order.
pub mod foxglove {
    /// `google.protobuf.Timestamp`.
    #[derive(Clone, Copy, PartialEq, prost::Message)]
    pub struct Timestamp {
        /// Seconds since the Unix epoch.
        #[prost(int64, tag = "1")]
        pub seconds: i64,
        /// Nanoseconds within the second.
        #[prost(int32, tag = "2")]
        pub nanos: i32,
    }

    /// `foxglove.RawImage`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct RawImage {
        /// Timestamp of the image.
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        /// Camera frame of reference.
        #[prost(string, tag = "7")]
        pub frame_id: String,
        /// Width in pixels.
        #[prost(fixed32, tag = "2")]
        pub width: u32,
        /// Height in pixels.
        #[prost(fixed32, tag = "3")]
        pub height: u32,
        /// Pixel encoding, e.g. `rgb8`, `mono16` (16-bit encodings are little-endian).
        #[prost(string, tag = "4")]
        pub encoding: String,
        /// Bytes per row, padding included.
        #[prost(fixed32, tag = "5")]
        pub step: u32,
        /// The pixels.
        #[prost(bytes = "vec", tag = "6")]
        pub data: Vec<u8>,
    }

    /// `foxglove.CompressedImage` (its lineage fields 100 and 101 are skipped as unknown).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct CompressedImage {
        /// Timestamp of the image.
        #[prost(message, optional, tag = "1")]
        pub timestamp: Option<Timestamp>,
        /// Camera frame of reference.
        #[prost(string, tag = "4")]
        pub frame_id: String,
        /// The compressed image file.
        #[prost(bytes = "vec", tag = "2")]
        pub data: Vec<u8>,
        /// Image format, e.g. `jpeg`, `png`.
        #[prost(string, tag = "3")]
        pub format: String,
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
mod tests {
    use super::*;

    #[test]
    fn every_encoding_name_parses_to_its_layout() {
        for &(name, pixel) in ENCODINGS {
            assert_eq!(Pixel::parse(name.as_bytes()), Some(pixel));
            assert_eq!(Pixel::parse(name.to_ascii_uppercase().as_bytes()), Some(pixel));
        }
        assert_eq!(Pixel::parse(b"bayer_rggb8"), None);
        assert_eq!(Pixel::parse(b""), None);
    }

    #[test]
    fn in_place_conversion_matches_per_pixel_expectation() {
        // Two pixels of every colour type, checked against the obvious conversion.
        let pixels = 2;
        let cases: Vec<(ColorType, Vec<u8>, [u8; 6])> = vec![
            (ColorType::L8, vec![10, 200], [10, 10, 10, 200, 200, 200]),
            (ColorType::La8, vec![10, 1, 200, 2], [10, 10, 10, 200, 200, 200]),
            (ColorType::Rgba8, vec![1, 2, 3, 9, 4, 5, 6, 9], [1, 2, 3, 4, 5, 6]),
            (
                ColorType::L16,
                [0x1234u16, 0xff00].iter().flat_map(|v| v.to_ne_bytes()).collect(),
                [0x12, 0x12, 0x12, 0xff, 0xff, 0xff],
            ),
            (
                ColorType::Rgb16,
                [0x0100u16, 0x0200, 0x0300, 0x0400, 0x0500, 0x0600].iter().flat_map(|v| v.to_ne_bytes()).collect(),
                [1, 2, 3, 4, 5, 6],
            ),
            (
                ColorType::Rgba32F,
                [0.0f32, 1.0, 0.5, 1.0, 2.0, -1.0, f32::NAN, 1.0].iter().flat_map(|v| v.to_ne_bytes()).collect(),
                [0, 255, 128, 255, 0, 0],
            ),
        ];
        for (color, src, want) in cases {
            let mut buf = src.clone();
            buf.resize(buf.len().max(pixels * 3), 0);
            to_rgb8_in_place(&mut buf, pixels, color).unwrap();
            assert_eq!(&buf[..6], &want, "{color:?}");
        }
    }

    #[test]
    fn yuv_reference_colours() {
        let mut out = [0u8; 6];
        yuv_pair(235, 16, 128, 128, &mut out);
        assert_eq!(out, [255, 255, 255, 0, 0, 0]);
        // BT.601 studio-range red is Y 81, Cb 90, Cr 240.
        yuv_pair(81, 81, 90, 240, &mut out);
        for (o, w) in out.iter().zip([255u8, 0, 0, 255, 0, 0]) {
            assert!(o.abs_diff(w) <= 2, "{out:?}");
        }
    }
}
