//! Writes the seed corpus: `cargo run --example gen_seeds` in fuzz/ (a plain build, no
//! sanitizers). Every seed decodes successfully, so fuzzing starts from inputs that go all
//! the way through. Output is deterministic; seeds are named `seed-*` (kept in git).
//!
//! - corpus/decode_message/: one small valid message of every kind and encoding, each
//!   prefixed with its selector byte (the index into decode_message.rs's KINDS).
//! - corpus/cdr_image/: inputs for the structured target, found by decoding
//!   pseudo-random byte strings as `cdr_input::Input` and keeping the first that decodes
//!   for each of several pixel encodings and payload kinds.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use base64::Engine as _;
use camal::source::messages::{decode, foxglove, Encoding, ImageKind};
use camal::source::Frame;
use prost::Message as _;

#[path = "../fuzz_targets/cdr_input.rs"]
#[allow(dead_code)]
mod cdr_input;

use cdr_input::Cdr;

const SEC: u32 = 1_700_000_000;
const NSEC: u32 = 123_456_789;

fn ros2_image(big: bool, w: u32, h: u32, encoding: &str, big_pixels: bool, step: u32, data: &[u8]) -> Vec<u8> {
    let mut c = Cdr { buf: vec![0, if big { 0 } else { 1 }, 0, 0], big };
    c.u32(SEC);
    c.u32(NSEC);
    c.string(b"cam", true);
    c.u32(h);
    c.u32(w);
    c.string(encoding.as_bytes(), true);
    c.buf.push(big_pixels as u8);
    c.u32(step);
    c.bytes(data);
    c.buf
}

fn ros2_compressed(format: &str, data: &[u8]) -> Vec<u8> {
    let mut c = Cdr { buf: vec![0, 1, 0, 0], big: false };
    c.u32(SEC);
    c.u32(NSEC);
    c.string(b"cam", true);
    c.string(format.as_bytes(), true);
    c.bytes(data);
    c.buf
}

/// ROS 1: little-endian, packed, strings without NUL.
fn ros1(fields: &[&[u8]], tail: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut out = Vec::new();
    for v in [42, SEC, NSEC] {
        out.extend(v.to_le_bytes());
    }
    for f in fields {
        out.extend((f.len() as u32).to_le_bytes());
        out.extend(*f);
    }
    tail(&mut out);
    out
}

fn png(img: image::DynamicImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn jpeg8x8() -> Vec<u8> {
    let rgb: Vec<u8> = (0..8 * 8 * 3).map(|i| (i * 5 % 256) as u8).collect();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 50)
        .encode_image(&image::RgbImage::from_raw(8, 8, rgb).unwrap())
        .unwrap();
    out
}

fn b64(data: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(data)
}

fn timestamp() -> Option<foxglove::Timestamp> {
    Some(foxglove::Timestamp { seconds: SEC.into(), nanos: NSEC as i32 })
}

/// The selector byte of decode_message.rs for `kind`.
fn selector(kind: ImageKind) -> u8 {
    match kind {
        ImageKind::Ros2Image => 0,
        ImageKind::Ros2CompressedImage => 1,
        ImageKind::Ros1Image => 2,
        ImageKind::Ros1CompressedImage => 3,
        ImageKind::FoxgloveRawImage(Encoding::Protobuf) => 4,
        ImageKind::FoxgloveCompressedImage(Encoding::Protobuf) => 5,
        ImageKind::FoxgloveRawImage(Encoding::Json) => 6,
        ImageKind::FoxgloveCompressedImage(Encoding::Json) => 7,
    }
}

fn decode_message_seeds() -> Vec<(&'static str, ImageKind, Vec<u8>)> {
    let rgb8: Vec<u8> = (0..2 * 2 * 3).map(|i| i * 20).collect();
    let png_rgb = png(image::DynamicImage::ImageRgb8(image::RgbImage::from_raw(2, 2, rgb8.clone()).unwrap()));
    let png_l16 = png(image::DynamicImage::ImageLuma16(
        image::ImageBuffer::from_raw(2, 2, vec![0x0102u16, 0x8000, 0xFFFF, 0x1234]).unwrap(),
    ));
    let png_la8 =
        png(image::DynamicImage::ImageLumaA8(image::ImageBuffer::from_raw(2, 1, vec![10u8, 255, 200, 128]).unwrap()));
    let mono16_be = [0x12u8, 0x34, 0xAB, 0xCD, 0x00, 0xFF, 0xFF, 0x00];
    let yuyv = [16u8, 128, 235, 128, 81, 90, 81, 240];
    let bgra8: Vec<u8> = (0..2 * 2 * 4).map(|i| i * 15).collect();
    let rgb16: Vec<u8> = (0..2 * 6).map(|i| i * 21).collect();
    vec![
        (
            "ros2-rgb8-le-padded",
            ImageKind::Ros2Image,
            ros2_image(
                false,
                2,
                2,
                "rgb8",
                false,
                8,
                &[rgb8[..6].to_vec(), vec![0xEE, 0xEE], rgb8[6..].to_vec()].concat(),
            ),
        ),
        ("ros2-mono16-be", ImageKind::Ros2Image, ros2_image(true, 2, 2, "mono16", true, 4, &mono16_be)),
        ("ros2-compressed-png", ImageKind::Ros2CompressedImage, ros2_compressed("png", &png_rgb)),
        (
            "ros1-yuyv",
            ImageKind::Ros1Image,
            ros1(&[b"cam"], |o| {
                o.extend(1u32.to_le_bytes());
                o.extend(4u32.to_le_bytes());
                o.extend(4u32.to_le_bytes());
                o.extend(b"yuyv");
                o.push(0);
                o.extend(8u32.to_le_bytes());
                o.extend(8u32.to_le_bytes());
                o.extend(yuyv);
            }),
        ),
        (
            "ros1-compressed-jpeg",
            ImageKind::Ros1CompressedImage,
            ros1(&[b"cam", b"bgr8; jpeg compressed bgr8", &jpeg8x8()], |_| {}),
        ),
        (
            "foxglove-raw-proto-bgra8",
            ImageKind::FoxgloveRawImage(Encoding::Protobuf),
            foxglove::RawImage {
                timestamp: timestamp(),
                frame_id: "cam".into(),
                width: 2,
                height: 2,
                encoding: "bgra8".into(),
                step: 8,
                data: bgra8,
            }
            .encode_to_vec(),
        ),
        (
            "foxglove-compressed-proto-png16",
            ImageKind::FoxgloveCompressedImage(Encoding::Protobuf),
            foxglove::CompressedImage {
                timestamp: timestamp(),
                frame_id: "cam".into(),
                data: png_l16,
                format: "png".into(),
            }
            .encode_to_vec(),
        ),
        (
            "foxglove-raw-json-rgb16",
            ImageKind::FoxgloveRawImage(Encoding::Json),
            serde_json::to_vec(&serde_json::json!({
                "timestamp": {"sec": SEC, "nsec": NSEC},
                "frame_id": "cam", "width": 2, "height": 1, "encoding": "rgb16", "step": 12, "data": b64(&rgb16),
            }))
            .unwrap(),
        ),
        (
            "foxglove-compressed-json-png-la8",
            ImageKind::FoxgloveCompressedImage(Encoding::Json),
            serde_json::to_vec(&serde_json::json!({
                "timestamp": {"seconds": SEC, "nanos": NSEC}, "frame_id": "cam", "format": "png", "data": b64(&png_la8),
            }))
            .unwrap(),
        ),
    ]
}

/// Pseudo-random inputs for cdr_image, the first that decodes for each class.
fn cdr_image_seeds() -> BTreeMap<String, Vec<u8>> {
    const WANTED: [&str; 10] = ["rgb8", "bgr8", "mono8", "mono16", "bgra8", "rgb16", "rgba16", "uyvy", "yuyv", "png"];
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut found = BTreeMap::new();
    let mut frame = Frame::default();
    for _ in 0..2_000_000 {
        if found.len() == WANTED.len() {
            break;
        }
        let len = 16 + (next() % 112) as usize;
        let bytes: Vec<u8> = (0..len).map(|_| next() as u8).collect();
        let Ok(input) = arbitrary::Unstructured::new(&bytes).arbitrary::<cdr_input::Input>() else { continue };
        let class = input.class();
        if !WANTED.contains(&class.as_str()) || found.contains_key(&class) {
            continue;
        }
        let kind = match input.body {
            cdr_input::Body::Image(_) => ImageKind::Ros2Image,
            cdr_input::Body::Compressed(_) => ImageKind::Ros2CompressedImage,
        };
        let message = cdr_input::cdr(&input);
        if message.len() <= 4096 && decode(kind, &message, &mut frame).is_ok() {
            found.insert(class, bytes);
        }
    }
    found
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");
    let write = |target: &str, name: &str, bytes: &[u8]| {
        let dir = root.join(target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!("seed-{name}")), bytes).unwrap();
        println!("{target}/seed-{name}: {} bytes", bytes.len());
    };
    let mut frame = Frame::default();
    for (name, kind, message) in decode_message_seeds() {
        decode(kind, &message, &mut frame).unwrap_or_else(|e| panic!("seed {name}: {e}"));
        write("decode_message", name, &[&[selector(kind)], &message[..]].concat());
    }
    let cdr = cdr_image_seeds();
    for (class, bytes) in &cdr {
        write("cdr_image", class, bytes);
    }
    println!("cdr_image: {} of 10 classes found", cdr.len());
}
