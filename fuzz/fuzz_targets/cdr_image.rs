//! Structure-aware: a well-formed ROS 2 CDR `sensor_msgs/msg/Image` or
//! `sensor_msgs/msg/CompressedImage` (encapsulation header, std_msgs/Header, correct
//! alignment and length prefixes) built from fuzzed fields, so that inputs get past the
//! CDR reader and exercise the size checks and pixel conversion behind it. Raw images get
//! arbitrary width, height, step, encoding and `is_bigendian`, with data sized to fit (or
//! nearly); compressed images get a format string and a payload that is arbitrary bytes,
//! a PNG built from fuzzed IHDR fields and scanlines (valid CRCs and zlib framing, so the
//! PNG decoder reaches its pixels), or a real JPEG with fuzzed SOF dimensions and scan.
#![no_main]

use camal::source::messages::ImageKind;
use libfuzzer_sys::fuzz_target;

#[path = "cdr_input.rs"]
mod cdr_input;
#[path = "common.rs"]
mod common;

use cdr_input::{Body, Input};

fuzz_target!(|input: Input| {
    let message = cdr_input::cdr(&input);
    let kind = match input.body {
        Body::Image(_) => ImageKind::Ros2Image,
        Body::Compressed(_) => ImageKind::Ros2CompressedImage,
    };
    common::decode_and_check(kind, &message);
});
