//! What positions cost a run: reading both traverses' position topics, giving every
//! reference frame its position, and per query the interpolation, the references within
//! the radius and the error, timed on a pair of logs. Compare with the run's wall time
//! (`summary.json`'s stage times times the frames):
//!
//! ```sh
//! cargo run --release --example positions_cost -- sample_logs/reference.mcap sample_logs/query.mcap /gnss 5.8
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use camal::positions::{PoseInput, PosesSettings, RunPositions, MAX_GAP_S};
use camal::source::{FrameSource, McapLog, Selection, StampSource};

fn stamps(path: &Path) -> anyhow::Result<Vec<i64>> {
    let log = McapLog::open(path, &Selection { every: 1, ..Default::default() })?;
    let mut out = Vec::new();
    log.stream(&|_| true, &mut |f| {
        out.push(f.stamp_ns);
        true
    })?;
    Ok(out)
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(a.len() == 5, "usage: positions_cost REFERENCE.mcap QUERY.mcap TOPIC RADIUS_M");
    let (reference, query) = (PathBuf::from(&a[1]), PathBuf::from(&a[2]));
    let radius: f64 = a[4].parse()?;
    let input = PoseInput::Topic(a[3].clone());
    let settings = PosesSettings { reference: input.clone(), query: input, max_gap_s: MAX_GAP_S, any_frame: false };
    let (r_stamps, q_stamps) = (stamps(&reference)?, stamps(&query)?);
    let runs = 20;
    let mut best = f64::INFINITY;
    for _ in 0..runs {
        let t = Instant::now();
        let mut p = RunPositions::open(&settings, &reference, &query, StampSource::LogTime, &r_stamps, 1, radius)?;
        let mut sum = 0.0;
        for (k, &s) in q_stamps.iter().enumerate() {
            if let Some(q) = p.query_at(k, s) {
                sum += p.within(&q, radius, None).len() as f64;
                if let Some(r) = p.reference(k.min(r_stamps.len() - 1)) {
                    sum += q.distance(&r);
                }
            }
        }
        std::hint::black_box(sum);
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!(
        "positions for {} references and {} queries: {:.2} ms (best of {runs}), {:.1} us per query frame",
        r_stamps.len(),
        q_stamps.len(),
        best * 1e3,
        best * 1e6 / q_stamps.len() as f64
    );
    Ok(())
}
