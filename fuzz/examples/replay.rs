//! Replays fuzz inputs without libFuzzer or sanitizers, printing what each is and what
//! `decode` made of it, with the time taken: `cargo run --release --example replay --
//! <decode_message|cdr_image> FILE...`.

use std::time::Instant;

use camal::source::messages::{decode, Encoding, ImageKind};
use camal::source::Frame;

#[path = "../fuzz_targets/cdr_input.rs"]
#[allow(dead_code)]
mod cdr_input;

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

fn main() {
    let mut args = std::env::args().skip(1);
    let target = args.next().expect("usage: replay <decode_message|cdr_image> FILE...");
    let mut frame = Frame::default();
    for path in args {
        let bytes = std::fs::read(&path).unwrap();
        let (kind, message) = match target.as_str() {
            "decode_message" => {
                let Some((&selector, message)) = bytes.split_first() else { continue };
                (KINDS[usize::from(selector & 7)], message.to_vec())
            }
            "cdr_image" => {
                let input: cdr_input::Input =
                    arbitrary::Arbitrary::arbitrary_take_rest(arbitrary::Unstructured::new(&bytes)).unwrap();
                let mut text = format!("{input:?}");
                text.truncate(600);
                println!("{path}: {text}");
                let kind = match input.body {
                    cdr_input::Body::Image(_) => ImageKind::Ros2Image,
                    cdr_input::Body::Compressed(_) => ImageKind::Ros2CompressedImage,
                };
                (kind, cdr_input::cdr(&input))
            }
            t => panic!("unknown target {t}"),
        };
        let start = Instant::now();
        let result = decode(kind, &message, &mut frame);
        let ms = start.elapsed().as_secs_f64() * 1e3;
        let result = result.map(|stamp| format!("{}x{}, stamp {stamp:?}", frame.width, frame.height));
        println!(
            "{path}: {kind:?}, {} message bytes, {ms:.1} ms, buffer capacity {} MB: {result:?}",
            message.len(),
            frame.rgb.capacity() >> 20
        );
    }
}
