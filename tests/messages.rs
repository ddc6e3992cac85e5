//! Image messages of drive logs: every kind and encoding built by hand, decoded and
//! compared pixel for pixel; and bad messages, which must fail with a reason, never panic.

use std::io::Cursor;

use base64::Engine as _;
use camal::source::messages::*;
use camal::source::Frame;
use prost::Message as _;

const SEC: u32 = 1_700_000_000;
const NSEC: u32 = 123_456_789;
const STAMP: i64 = 1_700_000_000_123_456_789;
const PAD: u8 = 0xEE;

/// Writes CDR the way a ROS 2 publisher does, with alignment padding made of `PAD` so a
/// reader that skips too little or too much reads garbage.
struct Cdr {
    buf: Vec<u8>,
    big: bool,
}

impl Cdr {
    fn new(big: bool) -> Cdr {
        Cdr { buf: vec![0, if big { 0 } else { 1 }, 0, 0], big }
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        while (self.buf.len() - 4) % 4 != 0 {
            self.buf.push(PAD);
        }
        self.buf.extend(if self.big { v.to_be_bytes() } else { v.to_le_bytes() });
        self
    }
    fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }
    fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend(s.as_bytes());
        self.buf.push(0);
        self
    }
    fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.buf.extend(b);
        self
    }
    fn header(&mut self, sec: u32, nsec: u32, frame_id: &str) -> &mut Self {
        self.u32(sec).u32(nsec).string(frame_id)
    }
}

/// Writes ROS 1 serialization: little-endian, packed, strings without NUL.
#[derive(Default)]
struct Ros1 {
    buf: Vec<u8>,
}

impl Ros1 {
    fn u32(&mut self, v: u32) -> &mut Self {
        self.buf.extend(v.to_le_bytes());
        self
    }
    fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }
    fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.buf.extend(b);
        self
    }
    fn header(&mut self, sec: u32, nsec: u32, frame_id: &str) -> &mut Self {
        self.u32(42).u32(sec).u32(nsec).bytes(frame_id.as_bytes())
    }
}

/// An uncompressed image as a message carries it.
#[derive(Clone)]
struct Raw {
    width: u32,
    height: u32,
    encoding: String,
    big_endian: bool,
    step: u32,
    data: Vec<u8>,
}

fn ros2_image(cdr_big: bool, frame_id: &str, r: &Raw) -> Vec<u8> {
    let mut w = Cdr::new(cdr_big);
    w.header(SEC, NSEC, frame_id).u32(r.height).u32(r.width).string(&r.encoding);
    w.u8(r.big_endian as u8).u32(r.step).bytes(&r.data);
    w.buf
}

fn ros2_compressed(cdr_big: bool, frame_id: &str, format: &str, data: &[u8]) -> Vec<u8> {
    let mut w = Cdr::new(cdr_big);
    w.header(SEC, NSEC, frame_id).string(format).bytes(data);
    w.buf
}

fn ros1_image(frame_id: &str, r: &Raw) -> Vec<u8> {
    let mut w = Ros1::default();
    w.header(SEC, NSEC, frame_id).u32(r.height).u32(r.width).bytes(r.encoding.as_bytes());
    w.u8(r.big_endian as u8).u32(r.step).bytes(&r.data);
    w.buf
}

fn ros1_compressed(frame_id: &str, format: &str, data: &[u8]) -> Vec<u8> {
    let mut w = Ros1::default();
    w.header(SEC, NSEC, frame_id).bytes(format.as_bytes()).bytes(data);
    w.buf
}

fn timestamp() -> Option<foxglove::Timestamp> {
    Some(foxglove::Timestamp { seconds: SEC.into(), nanos: NSEC as i32 })
}

fn foxglove_raw_proto(r: &Raw) -> Vec<u8> {
    foxglove::RawImage {
        timestamp: timestamp(),
        frame_id: "camera".into(),
        width: r.width,
        height: r.height,
        encoding: r.encoding.clone(),
        step: r.step,
        data: r.data.clone(),
    }
    .encode_to_vec()
}

fn foxglove_compressed_proto(format: &str, data: &[u8]) -> Vec<u8> {
    foxglove::CompressedImage {
        timestamp: timestamp(),
        frame_id: "camera".into(),
        data: data.to_vec(),
        format: format.into(),
    }
    .encode_to_vec()
}

fn b64(data: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(data)
}

fn foxglove_raw_json(r: &Raw) -> Vec<u8> {
    serde_json::to_vec(&serde_json::json!({
        "timestamp": {"sec": SEC, "nsec": NSEC},
        "frame_id": "camera",
        "width": r.width,
        "height": r.height,
        "encoding": r.encoding,
        "step": r.step,
        "data": b64(&r.data),
    }))
    .unwrap()
}

fn foxglove_compressed_json(format: &str, data: &[u8]) -> Vec<u8> {
    serde_json::to_vec(&serde_json::json!({
        "timestamp": {"sec": SEC, "nsec": NSEC},
        "frame_id": "camera",
        "data": b64(data),
        "format": format,
    }))
    .unwrap()
}

const PROTO: Encoding = Encoding::Protobuf;
const JSON: Encoding = Encoding::Json;

/// The raw image in every message kind that can carry it: Foxglove's 16-bit samples are
/// little-endian by definition, so big-endian pixels go only in ROS messages.
fn raw_in_every_kind(r: &Raw) -> Vec<(ImageKind, Vec<u8>)> {
    let mut out = vec![
        (ImageKind::Ros2Image, ros2_image(false, "camera", r)),
        (ImageKind::Ros2Image, ros2_image(true, "camera", r)),
        (ImageKind::Ros1Image, ros1_image("camera", r)),
    ];
    if !r.big_endian {
        out.push((ImageKind::FoxgloveRawImage(PROTO), foxglove_raw_proto(r)));
        out.push((ImageKind::FoxgloveRawImage(JSON), foxglove_raw_json(r)));
    }
    out
}

fn compressed_in_every_kind(format: &str, data: &[u8]) -> Vec<(ImageKind, Vec<u8>)> {
    vec![
        (ImageKind::Ros2CompressedImage, ros2_compressed(false, "camera", format, data)),
        (ImageKind::Ros2CompressedImage, ros2_compressed(true, "camera", format, data)),
        (ImageKind::Ros1CompressedImage, ros1_compressed("camera", format, data)),
        (ImageKind::FoxgloveCompressedImage(PROTO), foxglove_compressed_proto(format, data)),
        (ImageKind::FoxgloveCompressedImage(JSON), foxglove_compressed_json(format, data)),
    ]
}

/// Every pixel-packed encoding (all but YUV 4:2:2), as `pack` writes them.
const PACKED_ENCODINGS: [&str; 14] = [
    "rgb8", "bgr8", "8UC3", "rgba8", "bgra8", "8UC4", "mono8", "8UC1", "mono16", "16UC1", "rgb16", "bgr16", "rgba16",
    "bgra16",
];

/// A test pattern where neighbouring pixels and channels all differ.
fn pattern(w: usize, h: usize) -> Vec<u8> {
    let mut rgb = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            rgb.extend([(x * 37 + y * 11) as u8, (x * 5 + y * 71 + 3) as u8, (x * x + 7 * y + 200) as u8]);
        }
    }
    rgb
}

/// A smooth image, which JPEG keeps close.
fn smooth(w: usize, h: usize) -> Vec<u8> {
    let mut rgb = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            rgb.extend([(x * 255 / w) as u8, (y * 255 / h) as u8, 128]);
        }
    }
    rgb
}

fn is_mono(encoding: &str) -> bool {
    matches!(encoding, "mono8" | "8UC1" | "mono16" | "16UC1")
}

fn bytes_per_pixel(encoding: &str) -> usize {
    match encoding {
        "mono8" | "8UC1" => 1,
        "mono16" | "16UC1" => 2,
        "rgb8" | "bgr8" | "8UC3" => 3,
        "rgba8" | "bgra8" | "8UC4" => 4,
        "rgb16" | "bgr16" => 6,
        "rgba16" | "bgra16" => 8,
        e => panic!("{e}"),
    }
}

/// Packs `rgb` into `encoding` rows of `step` bytes (padding 0x5A), the last row
/// unpadded when `trim_last`. 16-bit samples get a low byte of 0x7F, which a correct
/// 8-bit conversion drops; mono takes the red channel.
fn pack(encoding: &str, rgb: &[u8], w: usize, h: usize, big: bool, step: usize, trim_last: bool) -> Vec<u8> {
    let mut out = Vec::new();
    let s16 = |v: u8| {
        let v = (u16::from(v) << 8) | 0x7F;
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    for y in 0..h {
        let start = out.len();
        for p in rgb[y * w * 3..(y + 1) * w * 3].chunks_exact(3) {
            let (r, g, b) = (p[0], p[1], p[2]);
            match encoding {
                "rgb8" => out.extend([r, g, b]),
                "bgr8" | "8UC3" => out.extend([b, g, r]),
                "rgba8" => out.extend([r, g, b, 0x33]),
                "bgra8" | "8UC4" => out.extend([b, g, r, 0x33]),
                "mono8" | "8UC1" => out.push(r),
                "mono16" | "16UC1" => out.extend(s16(r)),
                "rgb16" => [r, g, b].iter().for_each(|&c| out.extend(s16(c))),
                "bgr16" => [b, g, r].iter().for_each(|&c| out.extend(s16(c))),
                "rgba16" => [r, g, b, 0x33].iter().for_each(|&c| out.extend(s16(c))),
                "bgra16" => [b, g, r, 0x33].iter().for_each(|&c| out.extend(s16(c))),
                e => panic!("{e}"),
            }
        }
        if !(trim_last && y == h - 1) {
            out.resize(start + step, 0x5A);
        }
    }
    out
}

fn expected(encoding: &str, rgb: &[u8]) -> Vec<u8> {
    if is_mono(encoding) {
        rgb.chunks_exact(3).flat_map(|p| [p[0]; 3]).collect()
    } else {
        rgb.to_vec()
    }
}

fn decoded(kind: ImageKind, data: &[u8]) -> (Frame, Option<i64>) {
    let mut frame = Frame::default();
    let stamp = decode(kind, data, &mut frame).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    (frame, stamp)
}

fn encode_png(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn encode_jpeg(rgb: &[u8], w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_raw(w, h, rgb.to_vec()).unwrap();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95).encode_image(&img).unwrap();
    out
}

fn rgb_png(rgb: &[u8], w: u32, h: u32) -> Vec<u8> {
    encode_png(&image::DynamicImage::ImageRgb8(image::RgbImage::from_raw(w, h, rgb.to_vec()).unwrap()))
}

#[test]
fn classify_accepts_image_channels_and_rejects_the_rest() {
    let accepted = [
        (("sensor_msgs/msg/Image", "ros2msg", "cdr"), ImageKind::Ros2Image),
        (("sensor_msgs/Image", "ros2msg", "cdr"), ImageKind::Ros2Image),
        (("sensor_msgs/msg/CompressedImage", "ros2msg", "cdr"), ImageKind::Ros2CompressedImage),
        (("sensor_msgs/CompressedImage", "ros2msg", "cdr"), ImageKind::Ros2CompressedImage),
        (("sensor_msgs/Image", "ros1msg", "ros1"), ImageKind::Ros1Image),
        (("sensor_msgs/CompressedImage", "ros1msg", "ros1"), ImageKind::Ros1CompressedImage),
        (("foxglove.RawImage", "protobuf", "protobuf"), ImageKind::FoxgloveRawImage(PROTO)),
        (("foxglove.CompressedImage", "protobuf", "protobuf"), ImageKind::FoxgloveCompressedImage(PROTO)),
        (("foxglove.RawImage", "jsonschema", "json"), ImageKind::FoxgloveRawImage(JSON)),
        (("foxglove.CompressedImage", "jsonschema", "json"), ImageKind::FoxgloveCompressedImage(JSON)),
    ];
    for ((name, schema_encoding, message_encoding), kind) in accepted {
        assert_eq!(classify(name, schema_encoding, message_encoding), Some(kind), "{name} {schema_encoding}");
    }
    let rejected = [
        ("sensor_msgs/msg/Image", "ros2idl", "cdr"),
        ("sensor_msgs/msg/Image", "ros2msg", "json"),
        ("sensor_msgs/msg/Image", "ros1msg", "ros1"),
        ("sensor_msgs/msg/Image", "ros1msg", "cdr"),
        ("sensor_msgs/Image", "ros1msg", "cdr"),
        ("sensor_msgs/msg/CameraInfo", "ros2msg", "cdr"),
        ("sensor_msgs/msg/PointCloud2", "ros2msg", "cdr"),
        ("sensor_msgs/CameraInfo", "ros1msg", "ros1"),
        ("foxglove_msgs/msg/RawImage", "ros2msg", "cdr"),
        ("foxglove.RawImage", "protobuf", "json"),
        ("foxglove.RawImage", "jsonschema", "protobuf"),
        ("foxglove.RawImage", "jsonschema", "cdr"),
        ("foxglove.CompressedVideo", "protobuf", "protobuf"),
        ("foxglove.ImageAnnotations", "jsonschema", "json"),
        ("foxglove.rawimage", "protobuf", "protobuf"),
        ("Image", "", ""),
        ("", "", ""),
    ];
    for (name, schema_encoding, message_encoding) in rejected {
        assert_eq!(
            classify(name, schema_encoding, message_encoding),
            None,
            "{name} {schema_encoding} {message_encoding}"
        );
    }
}

#[test]
fn kind_names_are_the_schema_names() {
    assert_eq!(ImageKind::Ros2Image.name(), "sensor_msgs/msg/Image");
    assert_eq!(ImageKind::Ros1CompressedImage.name(), "sensor_msgs/CompressedImage");
    assert_eq!(ImageKind::FoxgloveRawImage(JSON).name(), "foxglove.RawImage");
}

/// The layout written out byte by byte from the CDR rules, independent of the test writer.
#[test]
fn ros2_image_from_literal_bytes_both_byte_orders() {
    #[rustfmt::skip]
    let little = [
        0, 1, 0, 0,                     // encapsulation: CDR little-endian
        1, 0, 0, 0,  2, 0, 0, 0,        // stamp 1 s 2 ns
        3, 0, 0, 0,  b'a', b'b', 0,     // frame_id "ab" with its NUL
        9,                              // padding to 4
        1, 0, 0, 0,  2, 0, 0, 0,        // height 1, width 2
        5, 0, 0, 0,  b'r', b'g', b'b', b'8', 0,
        0,                              // is_bigendian
        9, 9,                           // padding to 4
        6, 0, 0, 0,                     // step
        6, 0, 0, 0,  10, 20, 30, 40, 50, 60,
    ];
    #[rustfmt::skip]
    let big = [
        0, 0, 0, 0,
        0, 0, 0, 1,  0, 0, 0, 2,
        0, 0, 0, 3,  b'a', b'b', 0,
        9,
        0, 0, 0, 1,  0, 0, 0, 2,
        0, 0, 0, 5,  b'r', b'g', b'b', b'8', 0,
        0,
        9, 9,
        0, 0, 0, 6,
        0, 0, 0, 6,  10, 20, 30, 40, 50, 60,
    ];
    for bytes in [&little[..], &big[..]] {
        let (frame, stamp) = decoded(ImageKind::Ros2Image, bytes);
        assert_eq!(stamp, Some(1_000_000_002));
        assert_eq!((frame.width, frame.height), (2, 1));
        assert_eq!(frame.rgb, [10, 20, 30, 40, 50, 60]);
    }
}

#[test]
fn ros1_image_from_literal_bytes() {
    #[rustfmt::skip]
    let bytes = [
        7, 0, 0, 0,                      // seq
        1, 0, 0, 0,  2, 0, 0, 0,         // stamp 1 s 2 ns
        2, 0, 0, 0,  b'a', b'b',         // frame_id "ab", no NUL, no padding
        1, 0, 0, 0,  2, 0, 0, 0,         // height 1, width 2
        4, 0, 0, 0,  b'b', b'g', b'r', b'8',
        0,                               // is_bigendian
        6, 0, 0, 0,                      // step
        6, 0, 0, 0,  10, 20, 30, 40, 50, 60,
    ];
    let (frame, stamp) = decoded(ImageKind::Ros1Image, &bytes);
    assert_eq!(stamp, Some(1_000_000_002));
    assert_eq!((frame.width, frame.height), (2, 1));
    assert_eq!(frame.rgb, [30, 20, 10, 60, 50, 40]);
}

/// frame_id lengths 0..8 move every later field through all four alignment phases.
#[test]
fn ros2_image_every_alignment_phase_both_byte_orders() {
    let (w, h) = (5, 3);
    let rgb = pattern(w, h);
    for encoding in ["rgb8", "mono8", "mono16", "bgra16"] {
        let step = w * bytes_per_pixel(encoding) + 3;
        let raw = Raw {
            width: w as u32,
            height: h as u32,
            encoding: encoding.into(),
            big_endian: false,
            step: step as u32,
            data: pack(encoding, &rgb, w, h, false, step, false),
        };
        for frame_id_len in 0..8 {
            let frame_id = "abcdefgh"[..frame_id_len].to_string();
            for cdr_big in [false, true] {
                let (frame, stamp) = decoded(ImageKind::Ros2Image, &ros2_image(cdr_big, &frame_id, &raw));
                assert_eq!(stamp, Some(STAMP));
                assert_eq!((frame.width, frame.height), (w, h));
                assert_eq!(frame.rgb, expected(encoding, &rgb), "{encoding} frame_id {frame_id_len} big {cdr_big}");
            }
            let (frame, _) = decoded(ImageKind::Ros1Image, &ros1_image(&frame_id, &raw));
            assert_eq!(frame.rgb, expected(encoding, &rgb));
        }
    }
}

/// Every pixel encoding, both 16-bit byte orders, padded and unpadded rows, in every
/// message kind that carries raw images.
#[test]
fn raw_encodings_decode_exactly_in_every_kind() {
    let (w, h) = (7, 4);
    let rgb = pattern(w, h);
    let encodings = PACKED_ENCODINGS;
    for encoding in encodings {
        let row = w * bytes_per_pixel(encoding);
        for big in [false, true] {
            for (padding, trim_last) in [(0, false), (5, false), (5, true), (64, false)] {
                let step = row + padding;
                let raw = Raw {
                    width: w as u32,
                    height: h as u32,
                    encoding: encoding.into(),
                    big_endian: big,
                    step: step as u32,
                    data: pack(encoding, &rgb, w, h, big, step, trim_last),
                };
                for (kind, message) in raw_in_every_kind(&raw) {
                    let (frame, stamp) = decoded(kind, &message);
                    assert_eq!(stamp, Some(STAMP), "{kind:?}");
                    assert_eq!((frame.width, frame.height), (w, h));
                    assert_eq!(frame.rgb, expected(encoding, &rgb), "{kind:?} {encoding} big {big} step {step}");
                }
            }
        }
    }
}

#[test]
fn yuv422_both_orders() {
    // Two pixel pairs: studio-range white and black sharing grey chroma, then two BT.601 reds.
    let pairs = [(235u8, 16u8, 128u8, 128u8), (81, 81, 90, 240)];
    let want = [255, 255, 255, 0, 0, 0, 255, 0, 0, 255, 0, 0];
    for encoding in ["uyvy", "yuv422", "yuyv", "yuv422_yuy2"] {
        let mut row = Vec::new();
        for (y0, y1, u, v) in pairs {
            row.extend(if matches!(encoding, "yuyv" | "yuv422_yuy2") { [y0, u, y1, v] } else { [u, y0, v, y1] });
        }
        // Two rows of step 11, the last one unpadded.
        let data = [&row[..], &[0xAB; 3], &row[..]].concat();
        let raw = Raw { width: 4, height: 2, encoding: encoding.into(), big_endian: false, step: 11, data };
        for (kind, message) in raw_in_every_kind(&raw) {
            let (frame, _) = decoded(kind, &message);
            assert_eq!((frame.width, frame.height), (4, 2));
            for (i, (&got, &want)) in frame.rgb.iter().zip(want.iter().cycle()).enumerate() {
                assert!(got.abs_diff(want) <= 2, "{kind:?} {encoding} byte {i}: {:?}", frame.rgb);
            }
        }
    }
}

#[test]
fn png_payloads_decode_exactly_in_every_kind_and_format_string() {
    let (w, h) = (9, 6);
    let rgb = pattern(w, h);
    let grey: Vec<u8> = rgb.chunks_exact(3).map(|p| p[1]).collect();
    let rgba: Vec<u8> = rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 77]).collect();
    let rgb16: Vec<u16> = rgb.iter().map(|&c| (u16::from(c) << 8) | 0xC3).collect();
    let cases = [
        (rgb_png(&rgb, w as u32, h as u32), rgb.clone()),
        (
            encode_png(&image::DynamicImage::ImageLuma8(
                image::GrayImage::from_raw(w as u32, h as u32, grey.clone()).unwrap(),
            )),
            grey.iter().flat_map(|&g| [g; 3]).collect(),
        ),
        (
            encode_png(&image::DynamicImage::ImageRgba8(image::RgbaImage::from_raw(w as u32, h as u32, rgba).unwrap())),
            rgb.clone(),
        ),
        (
            encode_png(&image::DynamicImage::ImageRgb16(
                image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(w as u32, h as u32, rgb16).unwrap(),
            )),
            rgb.clone(),
        ),
    ];
    // A wrong name ("jpeg") loses to the PNG signature; an empty or unknown one is guessed.
    let formats = ["png", "PNG", "mono8; png compressed mono8", "bgr8; compressed bgr8", "", "jpeg", "raw?"];
    for (png, want) in &cases {
        for format in formats {
            for (kind, message) in compressed_in_every_kind(format, png) {
                let (frame, stamp) = decoded(kind, &message);
                assert_eq!(stamp, Some(STAMP));
                assert_eq!((frame.width, frame.height), (w, h));
                assert_eq!(&frame.rgb, want, "{kind:?} {format:?}");
            }
        }
    }
}

#[test]
fn jpeg_payloads_decode_approximately_in_every_kind_and_format_string() {
    let (w, h) = (64, 48);
    let rgb = smooth(w, h);
    let jpeg = encode_jpeg(&rgb, w as u32, h as u32);
    let formats = ["jpeg", "jpg", "JPEG", "rgb8; jpeg compressed bgr8", "bgr8; compressed bgr8", "", "png"];
    for format in formats {
        for (kind, message) in compressed_in_every_kind(format, &jpeg) {
            let (frame, stamp) = decoded(kind, &message);
            assert_eq!(stamp, Some(STAMP));
            assert_eq!((frame.width, frame.height), (w, h));
            assert_eq!(frame.rgb.len(), rgb.len());
            let diffs: Vec<u8> = frame.rgb.iter().zip(&rgb).map(|(a, b)| a.abs_diff(*b)).collect();
            let mean = diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / diffs.len() as f64;
            let max = diffs.iter().copied().max().unwrap();
            // Channel order survives: a red/blue swap would differ by ~100 on average here.
            assert!(mean < 3.0 && max < 40, "{kind:?} {format:?}: mean {mean} max {max}");
        }
    }
}

#[test]
fn foxglove_stamps_missing_zero_and_both_json_spellings() {
    let raw = Raw { width: 1, height: 1, encoding: "rgb8".into(), big_endian: false, step: 3, data: vec![1, 2, 3] };
    let kind = ImageKind::FoxgloveRawImage(PROTO);
    let mut msg = foxglove::RawImage {
        timestamp: None,
        frame_id: String::new(),
        width: 1,
        height: 1,
        encoding: "rgb8".into(),
        step: 3,
        data: vec![1, 2, 3],
    };
    assert_eq!(decoded(kind, &msg.encode_to_vec()).1, None);
    msg.timestamp = Some(foxglove::Timestamp { seconds: 0, nanos: 0 });
    assert_eq!(decoded(kind, &msg.encode_to_vec()).1, None);
    msg.timestamp = Some(foxglove::Timestamp { seconds: 3, nanos: 4 });
    assert_eq!(decoded(kind, &msg.encode_to_vec()).1, Some(3_000_000_004));
    msg.timestamp = Some(foxglove::Timestamp { seconds: i64::MAX, nanos: 0 });
    let err = decode(kind, &msg.encode_to_vec(), &mut Frame::default()).unwrap_err();
    assert!(err.contains("out of range"), "{err}");

    let json = ImageKind::FoxgloveRawImage(JSON);
    let body = |timestamp: serde_json::Value| {
        let v = serde_json::json!({
            "timestamp": timestamp, "width": 1, "height": 1, "encoding": "rgb8", "step": 3, "data": b64(&raw.data)
        });
        serde_json::to_vec(&v).unwrap()
    };
    assert_eq!(decoded(json, &body(serde_json::json!({"sec": 5, "nsec": 6}))).1, Some(5_000_000_006));
    assert_eq!(decoded(json, &body(serde_json::json!({"seconds": 5, "nanos": 6}))).1, Some(5_000_000_006));
    assert_eq!(decoded(json, &body(serde_json::json!(null))).1, None);
    let no_timestamp = serde_json::json!({"width": 1, "height": 1, "encoding": "rgb8", "step": 3, "data": "AQID"});
    let (frame, stamp) = decoded(json, &serde_json::to_vec(&no_timestamp).unwrap());
    assert_eq!((stamp, frame.rgb), (None, vec![1, 2, 3]));
    // Unpadded base64 and extra fields are accepted.
    let loose = br#"{"width":1,"height":2,"encoding":"mono8","step":1,"data":"Bwg","message_id":"x","extra":[1]}"#;
    assert_eq!(decoded(json, loose).0.rgb, [7, 7, 7, 8, 8, 8]);
}

#[test]
fn foxglove_compressed_protobuf_skips_newer_fields() {
    let png = rgb_png(&pattern(3, 2), 3, 2);
    let mut message = foxglove_compressed_proto("png", &png);
    // message_id = 100 (a string), as newer foxglove-sdk schemas add.
    message.extend([0xA2, 0x06, 2, b'i', b'd']);
    let (frame, stamp) = decoded(ImageKind::FoxgloveCompressedImage(PROTO), &message);
    assert_eq!(stamp, Some(STAMP));
    assert_eq!(frame.rgb, pattern(3, 2));
}

/// Every proper prefix of a ROS or JSON message is an error; a prefix of a protobuf
/// message is an error unless it ends on a field boundary after the pixels, where protobuf
/// itself cannot tell it from a message without its last fields.
#[test]
fn every_truncation_fails_without_panicking() {
    let (w, h) = (3, 2);
    let rgb = pattern(w, h);
    let raw = Raw {
        width: w as u32,
        height: h as u32,
        encoding: "bgr16".into(),
        big_endian: false,
        step: 20,
        data: pack("bgr16", &rgb, w, h, false, 20, false),
    };
    let png = rgb_png(&rgb, w as u32, h as u32);
    let jpeg = encode_jpeg(&smooth(16, 16), 16, 16);
    let mut messages = Vec::new();
    for frame_id_len in 0..4 {
        let frame_id = &"wxyz"[..frame_id_len];
        for big in [false, true] {
            messages.push((ImageKind::Ros2Image, ros2_image(big, frame_id, &raw)));
            messages.push((ImageKind::Ros2CompressedImage, ros2_compressed(big, frame_id, "png", &png)));
            messages.push((ImageKind::Ros2CompressedImage, ros2_compressed(big, frame_id, "jpeg", &jpeg)));
        }
        messages.push((ImageKind::Ros1Image, ros1_image(frame_id, &raw)));
        messages.push((ImageKind::Ros1CompressedImage, ros1_compressed(frame_id, "png", &png)));
    }
    messages.push((ImageKind::FoxgloveRawImage(JSON), foxglove_raw_json(&raw)));
    messages.push((ImageKind::FoxgloveCompressedImage(JSON), foxglove_compressed_json("jpeg", &jpeg)));
    let mut frame = Frame::default();
    for (kind, message) in &messages {
        assert!(decode(*kind, message, &mut frame).is_ok(), "{kind:?} whole message");
        for cut in 0..message.len() {
            assert!(decode(*kind, &message[..cut], &mut frame).is_err(), "{kind:?} cut at {cut} of {}", message.len());
        }
    }

    // Protobuf writes fields in tag order: RawImage ends with frame_id (7), after data (6).
    let full = foxglove_raw_proto(&raw);
    let without_frame_id = foxglove::RawImage::decode(&full[..]).map(|mut m| {
        m.frame_id.clear();
        m.encode_to_vec()
    });
    let boundaries = [without_frame_id.unwrap().len()];
    check_protobuf_prefixes(ImageKind::FoxgloveRawImage(PROTO), &full, &boundaries);
    // CompressedImage: timestamp 1, data 2, format 3, frame_id 4.
    for payload in [&png, &jpeg] {
        let full = foxglove_compressed_proto("", payload);
        let m = foxglove::CompressedImage::decode(&full[..]).unwrap();
        let data_end = foxglove::CompressedImage { format: String::new(), frame_id: String::new(), ..m.clone() };
        check_protobuf_prefixes(ImageKind::FoxgloveCompressedImage(PROTO), &full, &[data_end.encode_to_vec().len()]);
    }
}

fn check_protobuf_prefixes(kind: ImageKind, message: &[u8], ok_at: &[usize]) {
    let mut frame = Frame::default();
    assert!(decode(kind, message, &mut frame).is_ok());
    for cut in 0..message.len() {
        let result = decode(kind, &message[..cut], &mut frame);
        assert_eq!(result.is_ok(), ok_at.contains(&cut), "{kind:?} cut at {cut} of {}: {result:?}", message.len());
    }
}

#[test]
fn errors_name_the_reason() {
    let mut frame = Frame::default();
    let mut err = |kind: ImageKind, message: &[u8]| decode(kind, message, &mut frame).unwrap_err();
    let rgb8 = |w: u32, h: u32, step: u32, data: Vec<u8>| Raw {
        width: w,
        height: h,
        encoding: "rgb8".into(),
        big_endian: false,
        step,
        data,
    };

    let short = rgb8(640, 480, 1920, vec![0; 1000]);
    assert_eq!(
        err(ImageKind::Ros2Image, &ros2_image(false, "camera", &short)),
        "sensor_msgs/msg/Image 640x480 rgb8 with step 1920 needs 921600 bytes of data, message has 1000"
    );
    assert_eq!(
        err(ImageKind::FoxgloveRawImage(PROTO), &foxglove_raw_proto(&short)),
        "foxglove.RawImage 640x480 rgb8 with step 1920 needs 921600 bytes of data, message has 1000"
    );
    // One byte short of the last row.
    let e = err(ImageKind::Ros1Image, &ros1_image("", &rgb8(4, 3, 16, vec![0; 16 * 2 + 11])));
    assert!(e.contains("needs 44 bytes of data, message has 43"), "{e}");

    let narrow = rgb8(640, 480, 1000, vec![0; 640 * 480 * 3]);
    let e = err(ImageKind::Ros2Image, &ros2_image(true, "", &narrow));
    assert!(e.contains("step 1000") && e.contains("1920"), "{e}");

    let bayer = Raw { encoding: "bayer_rggb8".into(), ..rgb8(2, 2, 2, vec![0; 4]) };
    assert_eq!(err(ImageKind::Ros2Image, &ros2_image(false, "", &bayer)), "unsupported pixel encoding \"bayer_rggb8\"");
    assert_eq!(
        err(ImageKind::FoxgloveRawImage(JSON), &foxglove_raw_json(&bayer)),
        "unsupported pixel encoding \"bayer_rggb8\""
    );
    let empty_encoding = Raw { encoding: String::new(), ..rgb8(2, 2, 6, vec![0; 12]) };
    assert_eq!(err(ImageKind::Ros1Image, &ros1_image("", &empty_encoding)), "unsupported pixel encoding \"\"");

    // Overflowing and absurd sizes are refused before any arithmetic can wrap.
    for (w, h) in [(u32::MAX, u32::MAX), (1 << 16, 1 << 13), (u32::MAX, 1)] {
        let huge = rgb8(w, h, u32::MAX, vec![0; 12]);
        let e = err(ImageKind::Ros2Image, &ros2_image(false, "", &huge));
        assert!(e.contains("more than 2^28 pixels"), "{e}");
    }
    // Exactly 2^28 pixels is allowed by size but not by this message's data.
    let e = err(ImageKind::Ros2Image, &ros2_image(false, "", &rgb8(1 << 14, 1 << 14, u32::MAX, vec![0; 12])));
    assert!(e.contains("needs") && e.contains("message has 12"), "{e}");
    for (w, h) in [(0, 5), (5, 0), (0, 0)] {
        let e = err(ImageKind::Ros1Image, &ros1_image("", &rgb8(w, h, 15, vec![0; 100])));
        assert!(e.contains("no pixels"), "{e}");
    }
    let odd = Raw { encoding: "uyvy".into(), ..rgb8(3, 1, 6, vec![128; 6]) };
    assert!(err(ImageKind::Ros2Image, &ros2_image(false, "", &odd)).contains("even width"));

    let cut = ros2_image(false, "", &rgb8(2, 1, 6, vec![0; 6]));
    // frame_id "" is 4 + 1 bytes; padding; height, width; then the encoding's length at 28..32.
    assert_eq!(err(ImageKind::Ros2Image, &cut[..34]), "CDR message truncated reading field `encoding`");
    assert_eq!(err(ImageKind::Ros2Image, &cut[..2]), "CDR message truncated reading the encapsulation header");
    let mut parameter_list = cut.clone();
    parameter_list[1] = 0x03;
    assert_eq!(err(ImageKind::Ros2Image, &parameter_list), "unsupported CDR encapsulation 0x0003");
    let ros1 = ros1_image("", &rgb8(2, 1, 6, vec![0; 6]));
    assert_eq!(err(ImageKind::Ros1Image, &ros1[..ros1.len() - 7]), "ROS 1 message truncated reading field `data`");

    let jpeg = encode_jpeg(&smooth(32, 32), 32, 32);
    let mut corrupt = jpeg[..20].to_vec();
    corrupt.extend([0x5A; 200]);
    let e = err(ImageKind::Ros2CompressedImage, &ros2_compressed(false, "", "jpeg", &corrupt));
    assert!(e.starts_with("cannot decode jpeg: "), "{e}");
    let e = err(ImageKind::Ros1CompressedImage, &ros1_compressed("", "png", b"definitely not an image"));
    assert!(e.starts_with("cannot decode png: "), "{e}");
    let e = err(ImageKind::FoxgloveCompressedImage(PROTO), &foxglove_compressed_proto("webp", b"RIFF....WEBPVP8 "));
    assert!(e.contains("unsupported compressed image format \"webp\""), "{e}");
    let e = err(ImageKind::Ros2CompressedImage, &ros2_compressed(false, "", "", &[]));
    assert!(e.contains("unsupported compressed image format"), "{e}");
    let depth = ros2_compressed(false, "", "16UC1; compressedDepth png", &[0; 64]);
    assert!(err(ImageKind::Ros2CompressedImage, &depth).contains("compressed depth"));

    let e = err(ImageKind::FoxgloveRawImage(JSON), br#"{"width":1,"height":1,"encoding":"rgb8","step":3,"data":"!!"}"#);
    assert!(e.contains("base64"), "{e}");
    let e = err(ImageKind::FoxgloveRawImage(JSON), br#"{"width":-1,"height":1,"encoding":"rgb8","step":3,"data":""}"#);
    assert!(e.starts_with("cannot decode foxglove.RawImage JSON"), "{e}");
    let e = err(ImageKind::FoxgloveRawImage(PROTO), &[0xFF; 9]);
    assert!(e.starts_with("cannot decode foxglove.RawImage protobuf"), "{e}");
}

/// Random byte changes and cuts of valid messages: anything may come back, but no panic.
#[test]
fn mutated_messages_never_panic() {
    let (w, h) = (6, 4);
    let rgb = pattern(w, h);
    let raw = Raw {
        width: w as u32,
        height: h as u32,
        encoding: "rgba16".into(),
        big_endian: true,
        step: 50,
        data: pack("rgba16", &rgb, w, h, true, 50, false),
    };
    let png = rgb_png(&rgb, w as u32, h as u32);
    let jpeg = encode_jpeg(&smooth(16, 16), 16, 16);
    let mut messages = raw_in_every_kind(&raw);
    messages.extend(raw_in_every_kind(&Raw { big_endian: false, encoding: "yuyv".into(), ..raw.clone() }));
    messages.extend(compressed_in_every_kind("png", &png));
    messages.extend(compressed_in_every_kind("jpeg", &jpeg));
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut frame = Frame::default();
    for (kind, message) in &messages {
        for _ in 0..400 {
            let mut m = message.clone();
            for _ in 0..1 + next() % 4 {
                let i = (next() % m.len() as u64) as usize;
                m[i] = next() as u8;
            }
            if next() % 4 == 0 {
                m.truncate((next() % m.len() as u64) as usize);
            }
            let _ = decode(*kind, &m, &mut frame);
        }
    }
}

/// Repeated frames of one size reuse the frame's buffer.
#[test]
fn decoding_reuses_the_frame_buffer() {
    let (w, h) = (32, 24);
    let rgb = pattern(w, h);
    let raw = Raw {
        width: w as u32,
        height: h as u32,
        encoding: "bgr8".into(),
        big_endian: false,
        step: (w * 3) as u32,
        data: pack("bgr8", &rgb, w, h, false, w * 3, false),
    };
    let png = rgb_png(&rgb, w as u32, h as u32);
    let png16 = encode_png(&image::DynamicImage::ImageRgba16(
        image::ImageBuffer::<image::Rgba<u16>, _>::from_raw(
            w as u32,
            h as u32,
            rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).map(|c| u16::from(c) << 8).collect(),
        )
        .unwrap(),
    ));
    let mut messages = raw_in_every_kind(&raw);
    messages.extend(compressed_in_every_kind("png", &png));
    messages.extend(compressed_in_every_kind("png", &png16));
    let mut frame = Frame::default();
    decode(messages[0].0, &messages[0].1, &mut frame).unwrap();
    // A 16-bit RGBA decode needs 8 bytes per pixel of room; after it, nothing grows.
    decode(messages.last().unwrap().0, &messages.last().unwrap().1, &mut frame).unwrap();
    let (ptr, capacity) = (frame.rgb.as_ptr(), frame.rgb.capacity());
    for (kind, message) in messages.iter().cycle().take(3 * messages.len()) {
        decode(*kind, message, &mut frame).unwrap();
        assert_eq!(frame.rgb, rgb, "{kind:?}");
        assert_eq!((frame.rgb.as_ptr(), frame.rgb.capacity()), (ptr, capacity), "{kind:?}");
    }
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// `png` with its IHDR width and height replaced (and the chunk's CRC fixed).
fn png_claiming(png: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut out = png.to_vec();
    // Signature (8), IHDR length (4) and type (4), then width, height, 5 bytes, CRC.
    assert_eq!(&out[12..16], b"IHDR");
    out[16..20].copy_from_slice(&w.to_be_bytes());
    out[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32(&out[12..29]);
    out[29..33].copy_from_slice(&crc.to_be_bytes());
    out
}

/// A PNG chunk: length, type, data, CRC.
fn png_chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let mut out = (data.len() as u32).to_be_bytes().to_vec();
    out.extend(kind);
    out.extend(data);
    let crc = crc32(&out[4..]);
    out.extend(crc.to_be_bytes());
    out
}

/// `jpeg` with its SOF0 height and width replaced and its scan data removed.
fn jpeg_claiming(jpeg: &[u8], w: u16, h: u16) -> Vec<u8> {
    let sof = jpeg.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
    let sos = jpeg.windows(2).position(|m| m == [0xFF, 0xDA]).unwrap();
    let mut out = jpeg[..sos + 2 + usize::from(u16::from_be_bytes([jpeg[sos + 2], jpeg[sos + 3]]))].to_vec();
    out[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    out[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    out.extend([0xFF, 0xD9]);
    out
}

/// Found by fuzz/ (decode_message and cdr_image): a compressed image of a few hundred
/// bytes whose header claims up to 2^28 pixels made the frame buffer grow to that size
/// (0.4 to 2 GB) before decoding; a JPEG with no scan data at all even "decoded", since
/// the decoder pads missing data. Headers are now checked against what the data can hold.
#[test]
fn compressed_headers_claiming_more_pixels_than_the_data_holds_are_refused() {
    let small_png = encode_png(&image::DynamicImage::ImageLuma16(
        image::ImageBuffer::from_raw(2, 2, vec![0x0102u16, 0x8000, 0xFFFF, 0x1234]).unwrap(),
    ));
    let jpeg = encode_jpeg(&smooth(16, 16), 16, 16);
    let cases = [
        // The fuzzer's PNG: 2 x 67108866 16-bit grey, a 400 MB buffer from 120 bytes.
        ("png", png_claiming(&small_png, 2, 0x0400_0002)),
        ("png", png_claiming(&rgb_png(&pattern(3, 2), 3, 2), 1 << 14, 1 << 14)),
        // The fuzzer's JPEG: 22440x11535 with an empty scan, which decoded Ok into 740 MB.
        ("jpeg", jpeg_claiming(&jpeg, 22440, 11535)),
        ("jpeg", jpeg_claiming(&jpeg, 48911, 3090)),
    ];
    for (format, payload) in &cases {
        for (kind, message) in compressed_in_every_kind(format, payload) {
            let mut frame = Frame::default();
            let e = decode(kind, &message, &mut frame).unwrap_err();
            assert!(e.contains("more pixels than its"), "{kind:?}: {e}");
            assert!(frame.rgb.capacity() < 1 << 20, "{kind:?} allocated {} bytes", frame.rgb.capacity());
        }
    }
}

/// The bound leaves room for the most compressible real images.
#[test]
fn uniform_compressed_images_still_decode() {
    let (w, h) = (1024u32, 1024u32);
    let grey = encode_png(&image::DynamicImage::ImageLuma8(image::GrayImage::new(w, h)));
    let jpeg = encode_jpeg(&vec![77; (w * h * 3) as usize], w, h);
    for (format, payload) in [("png", &grey), ("jpeg", &jpeg)] {
        let (frame, _) = decoded(ImageKind::Ros2CompressedImage, &ros2_compressed(false, "", format, payload));
        assert_eq!((frame.width, frame.height), (w as usize, h as usize), "{format}");
        assert!(frame.rgb.iter().all(|&v| v.abs_diff(if format == "png" { 0 } else { 77 }) <= 2), "{format}");
    }
}

/// Found by fuzz/cdr_image: an indexed PNG (7x251, 4-bit) whose PLTE chunk had 5 bytes
/// panicked inside png 0.18.1 (image-rs/image-png#694). Such palettes are now refused.
#[test]
fn png_palettes_not_made_of_rgb_triples_are_refused() {
    let grey = encode_png(&image::DynamicImage::ImageLuma8(image::GrayImage::from_raw(2, 1, vec![0, 1]).unwrap()));
    // The same scanlines as 8-bit indices into `palette`, PLTE right after IHDR.
    let indexed = |palette: &[u8]| {
        let mut out = grey[..33].to_vec();
        out[25] = 3;
        let crc = crc32(&out[12..29]);
        out[29..33].copy_from_slice(&crc.to_be_bytes());
        out.extend(png_chunk(b"PLTE", palette));
        out.extend(&grey[33..]);
        out
    };
    let (frame, _) = decoded(
        ImageKind::Ros2CompressedImage,
        &ros2_compressed(false, "", "png", &indexed(&[10, 20, 30, 40, 50, 60])),
    );
    assert_eq!(frame.rgb, [10, 20, 30, 40, 50, 60]);
    let mut frame = Frame::default();
    for len in [4, 5, 7, 8, 767] {
        for (kind, message) in compressed_in_every_kind("png", &indexed(&vec![9; len])) {
            let e = decode(kind, &message, &mut frame).unwrap_err();
            assert!(e.contains(&format!("PLTE chunk of {len} bytes")), "{kind:?}: {e}");
        }
    }
}

// Camera-size frames (issue 31): decoded for the CNN's input, against a full decode and
// an exact area resize written here.

const FIT: camal::source::Fit = camal::source::Fit { width: 224, height: 224 };

fn decoded_for(kind: ImageKind, data: &[u8]) -> Frame {
    let mut frame = Frame::default();
    decode_for(kind, data, &mut frame, Some(FIT)).unwrap_or_else(|e| panic!("{kind:?}: {e}"));
    frame
}

/// The exact area resize (OpenCV's INTER_AREA), written apart from the filters it
/// measures.
use camal::source::fit::area_exact as area_reference;

/// Mean and largest absolute difference, in 8-bit levels.
fn difference(got: &[u8], want: &[f64]) -> (f64, f64) {
    assert_eq!(got.len(), want.len());
    let d: Vec<f64> = got.iter().zip(want).map(|(&g, &w)| (f64::from(g) - w).abs()).collect();
    (d.iter().sum::<f64>() / d.len() as f64, d.iter().cloned().fold(0.0, f64::max))
}

/// A camera-like picture: gradients, texture at several scales, edges and a little noise.
fn scene(w: usize, h: usize) -> Vec<u8> {
    let mut rgb = Vec::with_capacity(w * h * 3);
    let mut state = 0x2545F491u32;
    for y in 0..h {
        for x in 0..w {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let noise = f64::from(state % 9) - 4.0;
            let (fx, fy) = (x as f64, y as f64);
            let texture = 40.0 * (fx / 23.0).sin() * (fy / 31.0).cos() + 20.0 * (fx / 5.3 + fy / 7.1).sin();
            let edge = if (x / 97 + y / 61) % 2 == 0 { 30.0 } else { -30.0 };
            let base = 120.0 + 60.0 * fx / w as f64 - 40.0 * fy / h as f64;
            let v = |k: f64| (base + k * texture + edge + noise).clamp(0.0, 255.0) as u8;
            rgb.extend([v(1.0), v(0.6), v(-0.8)]);
        }
    }
    rgb
}

fn jpeg_q(rgb: &[u8], w: usize, h: usize, quality: u8) -> Vec<u8> {
    let img = image::RgbImage::from_raw(w as u32, h as u32, rgb.to_vec()).unwrap();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality).encode_image(&img).unwrap();
    out
}

#[test]
fn large_raw_images_in_every_encoding_are_reduced_as_an_exact_area_resize_of_their_pixels() {
    let (w, h) = (1280, 720);
    let rgb = scene(w, h);
    let target = FIT.target(w, h);
    assert_eq!(target, (398, 224));
    let encodings = PACKED_ENCODINGS;
    for encoding in encodings {
        let row = w * bytes_per_pixel(encoding);
        for (step, big) in [(row, false), (row + 8, true)] {
            let raw = Raw {
                width: w as u32,
                height: h as u32,
                encoding: encoding.into(),
                big_endian: big,
                step: step as u32,
                data: pack(encoding, &rgb, w, h, big, step, false),
            };
            let message = ros2_image(big, "camera", &raw);
            let (full, _) = decoded(ImageKind::Ros2Image, &message);
            let frame = decoded_for(ImageKind::Ros2Image, &message);
            assert_eq!((frame.width, frame.height), target, "{encoding}");
            assert_eq!((frame.source_width, frame.source_height), (w, h), "{encoding}");
            let (mean, max) = difference(&frame.rgb, &area_reference(&full.rgb, (w, h), target));
            // A tent filter is not an exact area resize: up to 20 levels apart at the hard
            // edges of this scene, under 1 on average.
            assert!(mean < 1.0 && max <= 20.0, "{encoding} step {step}: mean {mean:.3}, max {max}");
        }
    }
    // YUV 4:2:2, filtered as pixel pairs before the conversion: against the converted
    // image's exact area resize, the rounding of the mean of two Ys and the clamping.
    for encoding in ["uyvy", "yuyv"] {
        let mut data = Vec::with_capacity(w * h * 2);
        for p in rgb.chunks_exact(6) {
            let y =
                |q: &[u8]| (16.0 + 0.257 * f64::from(q[0]) + 0.504 * f64::from(q[1]) + 0.098 * f64::from(q[2])) as u8;
            let (y0, y1) = (y(&p[..3]), y(&p[3..]));
            let (u, v) = (128u8.wrapping_add((p[2] / 8) % 16), 128u8.wrapping_sub((p[0] / 8) % 16));
            data.extend(if encoding == "uyvy" { [u, y0, v, y1] } else { [y0, u, y1, v] });
        }
        let raw = Raw {
            width: w as u32,
            height: h as u32,
            encoding: encoding.into(),
            big_endian: false,
            step: 2 * w as u32,
            data,
        };
        let message = ros2_image(false, "camera", &raw);
        let (full, _) = decoded(ImageKind::Ros2Image, &message);
        let frame = decoded_for(ImageKind::Ros2Image, &message);
        assert_eq!((frame.width, frame.height), target, "{encoding}");
        let (mean, max) = difference(&frame.rgb, &area_reference(&full.rgb, (w, h), target));
        assert!(mean < 2.0 && max <= 32.0, "{encoding}: mean {mean:.3}, max {max}");
    }
}

#[test]
fn a_large_jpeg_decoded_at_a_dct_scale_is_close_to_a_full_decode_and_an_exact_area_resize() {
    // 1080p, and odd sizes: 1921x1081, one direction below the input (no DCT scale, the
    // long side filtered), large enough for 1/8.
    for (w, h, target) in [
        (1920, 1080, (398, 224)),
        (1921, 1081, (398, 224)),
        (3000, 200, (448, 200)),
        (1800, 1800, (224, 224)),
        (1799, 1797, (224, 224)),
        (700, 500, (314, 224)),
    ] {
        let rgb = scene(w, h);
        let jpeg = jpeg_q(&rgb, w, h, 90);
        for (kind, message) in compressed_in_every_kind("jpeg", &jpeg).into_iter().take(1) {
            let (full, _) = decoded(kind, &message);
            let frame = decoded_for(kind, &message);
            assert_eq!((frame.width, frame.height), target, "{w}x{h}");
            assert_eq!((frame.source_width, frame.source_height), (w, h));
            let (mean, max) = difference(&frame.rgb, &area_reference(&full.rgb, (w, h), target));
            // Against the original pixels too: the scaled decode is no further from them
            // than the full decode is.
            let (mean_orig, _) = difference(&frame.rgb, &area_reference(&rgb, (w, h), target));
            let (mean_full, _) = difference(&full.rgb, &rgb.iter().map(|&v| f64::from(v)).collect::<Vec<_>>());
            eprintln!("{w}x{h}: scaled vs full+area mean {mean:.3} max {max}; vs original+area {mean_orig:.3}; full decode vs original {mean_full:.3}");
            // The scaled IDCT keeps the lowest frequencies of each block, the tent filter
            // spreads wider than a box: measured 1.7 levels on average at 1/4, 1.0 at full
            // decode (the wide case); the full decode itself is 1.9 from the original.
            assert!(mean < 2.5 && max <= 28.0, "{w}x{h}: mean {mean:.3}, max {max}");
            assert!(mean_orig < 2.5, "{w}x{h}: {mean_orig:.3}");
        }
    }
}

#[test]
fn frames_at_most_twice_the_input_decode_bit_for_bit_as_before_and_tiny_ones_too() {
    for (w, h) in [(1, 1), (192, 144), (64, 32), (448, 448), (448, 100)] {
        let rgb = scene(w, h);
        let jpeg = jpeg_q(&rgb, w, h, 90);
        let png = rgb_png(&rgb, w as u32, h as u32);
        let raw = Raw {
            width: w as u32,
            height: h as u32,
            encoding: "bgr8".into(),
            big_endian: false,
            step: 3 * w as u32,
            data: pack("bgr8", &rgb, w, h, false, 3 * w, false),
        };
        let messages = [
            (ImageKind::Ros2CompressedImage, ros2_compressed(false, "c", "jpeg", &jpeg)),
            (ImageKind::Ros2CompressedImage, ros2_compressed(false, "c", "png", &png)),
            (ImageKind::Ros2Image, ros2_image(false, "c", &raw)),
        ];
        for (kind, message) in messages {
            let (full, _) = decoded(kind, &message);
            let frame = decoded_for(kind, &message);
            assert_eq!(
                (frame.width, frame.height, &frame.rgb),
                (full.width, full.height, &full.rgb),
                "{w}x{h} {kind:?}"
            );
        }
    }
}

/// Every EXIF orientation on a JPEG of odd size (the DCT-scaled decode's partial last
/// column and row land on another side once turned): the scaled decode is turned upright
/// before the filter, as the full decode is.
#[test]
fn exif_orientation_is_applied_to_a_dct_scaled_decode() {
    let (w, h) = (1921, 1081);
    let rgb = scene(w, h);
    let jpeg = jpeg_q(&rgb, w, h, 90);
    for orientation in 1u8..=8 {
        let mut exif = b"Exif\0\0II*\0\x08\0\0\0\x01\0\x12\x01\x03\0\x01\0\0\0\x06\0\0\0\0\0\0\0".to_vec();
        exif[24] = orientation;
        let mut rotated = jpeg[..2].to_vec();
        rotated.extend([0xFF, 0xE1]);
        rotated.extend(((exif.len() + 2) as u16).to_be_bytes());
        rotated.append(&mut exif);
        rotated.extend_from_slice(&jpeg[2..]);
        let message = ros2_compressed(false, "c", "jpeg", &rotated);
        let (full, _) = decoded(ImageKind::Ros2CompressedImage, &message);
        let upright = if orientation >= 5 { (h, w) } else { (w, h) };
        assert_eq!((full.width, full.height), upright, "orientation {orientation}");
        let frame = decoded_for(ImageKind::Ros2CompressedImage, &message);
        let target = FIT.target(upright.0, upright.1);
        assert_eq!((frame.width, frame.height), target);
        assert_eq!((frame.source_width, frame.source_height), upright);
        let (mean, max) = difference(&frame.rgb, &area_reference(&full.rgb, upright, target));
        assert!(mean < 2.5 && max <= 28.0, "orientation {orientation}: mean {mean:.3}, max {max}");
    }
}

/// A JPEG cut short or corrupted, at every DCT scale (sizes that decode at 1, 1/2 and 1/4,
/// and one reduced by the area filter alone): the same warning, or the same error, as
/// the full decode gives.
#[test]
fn damaged_jpegs_get_the_same_warning_or_error_at_every_scale() {
    for (w, h) in [(300, 300), (700, 600), (1000, 1000), (3000, 200)] {
        let jpeg = jpeg_q(&scene(w, h), w, h, 90);
        let cut = &jpeg[..jpeg.len() / 2];
        let message = ros2_compressed(false, "c", "jpeg", cut);
        let (full, _) = decoded(ImageKind::Ros2CompressedImage, &message);
        let frame = decoded_for(ImageKind::Ros2CompressedImage, &message);
        assert!(full.warning.as_deref().is_some_and(|w| w.contains("cut short")), "{w}x{h}: {:?}", full.warning);
        assert_eq!(frame.warning, full.warning, "{w}x{h}");
        assert_eq!((frame.width, frame.height), FIT.target(w, h));
        // The header cut inside the frame header, and garbage in place of the scan.
        let sof = jpeg.windows(2).position(|p| p == [0xFF, 0xC0]).unwrap();
        let sos = jpeg.windows(2).position(|p| p == [0xFF, 0xDA]).unwrap();
        let mut garbage = jpeg.clone();
        for (i, b) in garbage[sos + 20..].iter_mut().enumerate() {
            *b = if i % 7 == 0 { 0xFF } else { (i * 131) as u8 };
        }
        for bad in [&jpeg[..sof + 6], &garbage[..]] {
            let message = ros2_compressed(false, "c", "jpeg", bad);
            let mut a = Frame::default();
            let mut b = Frame::default();
            let full = decode(ImageKind::Ros2CompressedImage, &message, &mut a).map(|_| a.warning.clone());
            let fitted =
                decode_for(ImageKind::Ros2CompressedImage, &message, &mut b, Some(FIT)).map(|_| b.warning.clone());
            assert_eq!(fitted, full, "{w}x{h}");
        }
    }
}
