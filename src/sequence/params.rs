//! The sequence stage's parameters (`[sequence]`), their defaults and ranges.

/// Parameters of the sequence stage (the `[sequence]` section of a pipeline file).
///
/// The defaults were chosen on Nordland (winter vs summer) variants with varying speed,
/// frame rate, detours and jumps, and checked on held-out seeds and the synthetic sample
/// drive; see `validate` for the accepted ranges.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct SequenceParams {
    /// Frames of look-ahead: the result for frame `t` is final when frame `t + lag` arrives
    /// (fixed-lag smoothing). 0 = causal. Default 10.
    pub lag: usize,
    /// Half-width, in reference places, of what counts as the same answer: the confidence
    /// is the posterior mass within `+-window` of the answer. Set it to the ground-truth
    /// tolerance. Default 2.
    pub window: usize,
    /// Weight of one frame's evidence: likelihood ratio `exp(beta * (z - z0))`. Default 0.5.
    pub beta: f32,
    /// Normalised score at which a place is as likely as "off the map". Default 2.0.
    pub z0: f32,
    /// Lower clip of normalised scores (a bad frame can't rule out the true place). Default 0.0.
    pub z_min: f32,
    /// Upper clip of normalised scores (a good frame can't prove a place). Default 5.5.
    pub z_max: f32,
    /// Rate of the running per-reference mean of z that is subtracted (hub removal);
    /// 0 disables it. Default 0.01.
    pub column_rate: f32,
    /// Rows whose correlation with the previous row exceeds this are "still": their
    /// weight is `(1 - corr) / (1 - still)` (0 = no update, the robot did not move);
    /// 0 disables it. Default 0.999.
    pub still: f32,
    /// Speeds the model tracks, in reference places per query frame; fractional speeds
    /// advance by the two neighbouring integers in proportion. Default
    /// `[0, 0.5, 1, 1.5, 2, 3, 4]` (stops, double and half frame rate, up to 4x).
    pub speeds: Vec<f32>,
    /// Probability per frame of moving to a neighbouring speed. Default 0.02.
    pub speed_change: f32,
    /// Probability per frame of switching to any speed (sudden stop or start). Default 0.005.
    pub speed_reset: f32,
    /// Probability per frame of stepping back one place (jitter). Default 0.01.
    pub back: f32,
    /// Probability per frame of jumping anywhere on the map (relocalisation). Default 0.001.
    pub jump: f32,
    /// Probability per frame of leaving the map (a detour starts). Default 0.01.
    pub leave: f32,
    /// Probability per frame of staying off the map once off it. Default 0.98.
    pub lost_stay: f32,
    /// Frames a re-entry from off the map must hold before it is trusted: when one of the
    /// last `settle` answers was lost (off-map mass 0.5 or more), the confidence is
    /// discounted by that mass (a place the belief has just jumped to from "lost" is often
    /// a look-alike). 0 disables it. Default 20.
    pub settle: usize,
    /// The query's odometry (a topic of its log, or a CSV for folders): how far the robot
    /// moved between frames, which, over the reference's spacing (from `[poses]`), is
    /// the number of places it advanced. Only its increments are used. None: off.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub odometry: Option<String>,
}

impl Default for SequenceParams {
    fn default() -> Self {
        SequenceParams {
            lag: 10,
            window: 2,
            beta: 0.5,
            z0: 2.0,
            z_min: 0.0,
            z_max: 5.5,
            column_rate: 0.01,
            still: 0.999,
            speeds: vec![0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0],
            speed_change: 0.02,
            speed_reset: 0.005,
            back: 0.01,
            jump: 0.001,
            leave: 0.01,
            lost_stay: 0.98,
            settle: 20,
            odometry: None,
        }
    }
}

/// Largest accepted `lag` and `window` (memory is `(lag + 1) x references x speeds`).
pub const MAX_LAG: usize = 1000;
/// Most speeds accepted in `speeds` (cost is linear in their number).
pub const MAX_SPEEDS: usize = 32;

impl SequenceParams {
    /// Checks every value's range; the error names the offending key of `[sequence]`.
    pub fn validate(&self) -> Result<(), String> {
        fn prob(key: &str, v: f32) -> Result<(), String> {
            if v.is_finite() && (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(format!("sequence.{key} must be a probability in [0, 1], got {v}"))
            }
        }
        if self.lag > MAX_LAG {
            return Err(format!("sequence.lag must be at most {MAX_LAG}, got {}", self.lag));
        }
        if self.window > MAX_LAG {
            return Err(format!("sequence.window must be at most {MAX_LAG}, got {}", self.window));
        }
        if !(self.beta.is_finite() && self.beta > 0.0 && self.beta <= 100.0) {
            return Err(format!("sequence.beta must be in (0, 100], got {}", self.beta));
        }
        if !(self.z0.is_finite() && self.z0.abs() <= 100.0) {
            return Err(format!("sequence.z0 must be finite and in [-100, 100], got {}", self.z0));
        }
        if !(self.z_min.is_finite() && self.z_max.is_finite() && self.z_min < self.z_max) {
            return Err(format!(
                "sequence.z_min must be below sequence.z_max (both finite), got {} and {}",
                self.z_min, self.z_max
            ));
        }
        if !(self.z_min >= -100.0 && self.z_max <= 100.0) {
            return Err(format!(
                "sequence.z_min and sequence.z_max must lie in [-100, 100], got {} and {}",
                self.z_min, self.z_max
            ));
        }
        prob("column_rate", self.column_rate)?;
        if !(self.still.is_finite() && (0.0..1.0).contains(&self.still)) {
            return Err(format!("sequence.still must be in [0, 1) (0 = off), got {}", self.still));
        }
        if self.speeds.is_empty() || self.speeds.len() > MAX_SPEEDS {
            return Err(format!("sequence.speeds must list 1 to {MAX_SPEEDS} speeds, got {}", self.speeds.len()));
        }
        if let Some(s) = self.speeds.iter().find(|s| !(s.is_finite() && (0.0..=64.0).contains(*s))) {
            return Err(format!("sequence.speeds entries must be in [0, 64] places per frame, got {s}"));
        }
        prob("speed_change", self.speed_change)?;
        prob("speed_reset", self.speed_reset)?;
        if self.speed_change + self.speed_reset > 1.0 {
            return Err(format!(
                "sequence.speed_change + sequence.speed_reset must be at most 1, got {}",
                self.speed_change + self.speed_reset
            ));
        }
        prob("back", self.back)?;
        if self.back >= 1.0 {
            return Err(format!("sequence.back must be below 1, got {}", self.back));
        }
        prob("jump", self.jump)?;
        prob("leave", self.leave)?;
        if self.jump + self.leave >= 1.0 {
            return Err(format!("sequence.jump + sequence.leave must be below 1, got {}", self.jump + self.leave));
        }
        prob("lost_stay", self.lost_stay)?;
        if self.settle > MAX_LAG {
            return Err(format!("sequence.settle must be at most {MAX_LAG}, got {}", self.settle));
        }
        Ok(())
    }

    /// A copy with every value forced into range, so that a matcher never panics or
    /// produces NaN even from parameters that `validate` would reject.
    pub(super) fn sanitised(&self) -> SequenceParams {
        let d = SequenceParams::default();
        let fin = |v: f32, dv: f32| if v.is_finite() { v } else { dv };
        let p = |v: f32, dv: f32| fin(v, dv).clamp(0.0, 1.0);
        let mut s = SequenceParams {
            lag: self.lag.min(MAX_LAG),
            window: self.window.min(MAX_LAG),
            beta: fin(self.beta, d.beta).clamp(1e-6, 100.0),
            z0: fin(self.z0, d.z0).clamp(-100.0, 100.0),
            z_min: fin(self.z_min, d.z_min).clamp(-100.0, 100.0),
            z_max: fin(self.z_max, d.z_max).clamp(-100.0, 100.0),
            column_rate: p(self.column_rate, d.column_rate),
            still: p(self.still, d.still).min(0.999_999),
            speeds: self.speeds.iter().map(|&v| fin(v, 1.0).clamp(0.0, 64.0)).take(MAX_SPEEDS).collect(),
            speed_change: p(self.speed_change, d.speed_change),
            speed_reset: p(self.speed_reset, d.speed_reset),
            back: p(self.back, d.back).min(0.999),
            jump: p(self.jump, d.jump),
            leave: p(self.leave, d.leave),
            lost_stay: p(self.lost_stay, d.lost_stay),
            settle: self.settle.min(MAX_LAG),
            odometry: self.odometry.clone(),
        };
        if s.speeds.is_empty() {
            s.speeds = d.speeds;
        }
        if s.z_min >= s.z_max {
            s.z_min = d.z_min.min(s.z_max - 1.0);
        }
        if s.speed_change + s.speed_reset > 1.0 {
            let t = s.speed_change + s.speed_reset;
            s.speed_change /= t;
            s.speed_reset /= t;
        }
        if s.jump + s.leave >= 0.999 {
            let t = (s.jump + s.leave) / 0.999;
            s.jump /= t;
            s.leave /= t;
        }
        s
    }
}
