//! Any bytes as any image message: the first byte picks one of the 8 kinds (6 message
//! types, Foxglove ones in protobuf and JSON), the rest is the message. `decode` must
//! return Ok or Err, never panic, hang or allocate from a size it was not given data for.
#![no_main]

use camal::source::messages::{Encoding, ImageKind};
use libfuzzer_sys::fuzz_target;

#[path = "common.rs"]
mod common;

/// Indexed by the low 3 bits of the first byte (examples/gen_seeds.rs and
/// examples/replay.rs use the same table).
const KINDS: [ImageKind; 8] = [
    ImageKind::Ros2Image,
    ImageKind::Ros2CompressedImage,
    ImageKind::Ros1Image,
    ImageKind::Ros1CompressedImage,
    ImageKind::FoxgloveRawImage(Encoding::Protobuf),
    ImageKind::FoxgloveCompressedImage(Encoding::Protobuf),
    ImageKind::FoxgloveRawImage(Encoding::Json),
    ImageKind::FoxgloveCompressedImage(Encoding::Json),
];

fuzz_target!(|data: &[u8]| {
    let Some((&selector, message)) = data.split_first() else { return };
    common::decode_and_check(KINDS[usize::from(selector & 7)], message);
});
