//! What reading a log costs before any decoding: the source alone (chunks decompressed
//! and checked, messages copied out), then the source and the decode stage on one
//! thread, per frame: `cargo run --release --example stream_cost -- LOG...`.
use std::time::Instant;

use camal::source::{self, Fit, Frame, Selection};

fn main() {
    for log in std::env::args().skip(1) {
        let drive = source::open(log.as_ref(), &Selection { every: 1, ..Default::default() }).unwrap();
        for pass in ["read", "read + decode for 224x224"] {
            let mut best = f64::INFINITY;
            let mut n = 0;
            for _ in 0..3 {
                let (t, mut frame) = (Instant::now(), Frame::default());
                n = 0;
                drive
                    .stream(&|_| true, &mut |raw| {
                        if pass != "read" {
                            source::decode_for(&raw, &mut frame, Some(Fit { width: 224, height: 224 })).unwrap();
                        }
                        n += 1;
                        source::recycle(raw);
                        true
                    })
                    .unwrap();
                best = best.min(t.elapsed().as_secs_f64() * 1e3 / n as f64);
            }
            println!("{log}: {pass}: {best:.2} ms a frame ({n} frames, best of 3)");
        }
    }
}
