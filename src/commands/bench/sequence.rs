//! The sequence stage's cost per query (M_s) at growing map sizes, against what
//! matching one query costs there (M_m x R): the stage must stay a small fraction of it.

use serde::Serialize;

use super::{time_ms, SplitMix, Stat};
use crate::sequence::{Observation, SequenceMatcher, SequenceParams};

/// M_s at one map size.
#[derive(Debug, Serialize)]
pub(crate) struct SequenceBench {
    pub references: usize,
    pub lag: usize,
    /// Per query, full score rows.
    pub m_s: Stat,
    /// M_s / (M_m x R), with the default model's single-query M_m.
    pub share_of_matching: f64,
    /// M_s / M_q (M_q = t_e + M_m x R).
    pub share_of_retrieval: f64,
}

/// Times the default sequence stage on score rows of `references` references: a
/// drive along the route (one place a frame) whose true scores stand out of noise.
pub(super) fn bench_sequence(references: usize, m_m: f64, t_e: f64, quick: bool) -> SequenceBench {
    let params = SequenceParams::default();
    let mut stage = SequenceMatcher::new(&params, references, 10);
    let mut g = SplitMix(7);
    // A few noise rows, reused with the true place moving along them.
    let noise: Vec<Vec<f32>> = (0..8).map(|_| (0..references).map(|_| 0.15 + 0.05 * g.next_f32()).collect()).collect();
    let mut row = vec![0f32; references];
    let mut out = Vec::new();
    let mut frame = 0usize;
    let mut step = |stage: &mut SequenceMatcher| {
        row.copy_from_slice(&noise[frame % noise.len()]);
        row[frame % references] += 0.2;
        stage.push(Observation::Row(&row), &mut out);
        out.clear();
        frame += 1;
    };
    // Warm-up past the lag, so every push also emits a smoothed result.
    for _ in 0..params.lag + 4 {
        step(&mut stage);
    }
    let m_s = time_ms(|| step(&mut stage), 1, if quick { 20 } else { 60 });
    let matching = m_m * references as f64;
    SequenceBench {
        references,
        lag: params.lag,
        share_of_matching: if matching > 0.0 { m_s.median / matching } else { 0.0 },
        share_of_retrieval: m_s.median / (t_e + matching).max(1e-9),
        m_s,
    }
}
