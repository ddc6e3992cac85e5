//! The sequence stage's cost per frame on index candidates at a given map size, without
//! an index or a map: a drive along the route (one place a frame), its true place among
//! 256 candidates of random rows (missing one frame in ten), the rest noise.
//!
//! `cargo run --release --example sequence_cost -- [REFERENCES] [FRAMES]`

use std::time::Instant;

use camal::sequence::{Observation, SequenceMatcher, SequenceParams};

fn main() {
    let mut args = std::env::args().skip(1);
    let r: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(1_000_000);
    let frames: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(400);
    let mut m = SequenceMatcher::new(&SequenceParams::default(), r, 10);
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut out = Vec::new();
    let mut cands: Vec<(usize, f32)> = Vec::with_capacity(256);
    let (mut total, mut support, mut right) = (0.0f64, 0usize, 0usize);
    let start = r / 3;
    for f in 0..frames {
        cands.clear();
        for _ in 0..255 {
            let j = (next() % r as u64) as usize;
            cands.push((j, 0.30 + 0.05 * (next() % 1000) as f32 / 1000.0));
        }
        if f % 10 != 3 {
            cands.push((start + f, 0.38 + 0.04 * (next() % 1000) as f32 / 1000.0));
        }
        let t = Instant::now();
        m.push(Observation::Candidates(&cands), &mut out);
        total += t.elapsed().as_secs_f64() * 1e3;
        support += m.support();
    }
    m.finish(&mut out);
    for res in &out[20..] {
        right += usize::from(res.reference.abs_diff(start + res.frame) <= 2);
    }
    println!(
        "R = {r}: {:.3} ms a frame, {:.0} places held on average, {:.3} of frames answered within 2 places",
        total / frames as f64,
        support as f64 / frames as f64,
        right as f64 / (out.len() - 20) as f64
    );
}
