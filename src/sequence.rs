//! Sequence matching: turns one score row per query frame into a place estimate that
//! uses the frames before it (and, with a lag, a few after it).
//!
//! Method: a hidden Markov model over (place on the reference route, speed) plus one
//! "off the map" state, run as a forward filter with fixed-lag smoothing. Single images
//! under seasonal change are right only about half the time, but the true place moves
//! smoothly along the route while false matches jump around, so accumulating evidence
//! along plausible motions (SeqSLAM's idea) recovers most frames. The HMM form was chosen
//! over SeqSLAM's fixed-length straight lines because it keeps speed as a persistent but
//! changeable belief (stops, 0..4 places per frame, other frame rates), costs
//! O(places x speeds) per frame, needs no warm-up window, and yields a posterior: the
//! confidence is the posterior mass within `window` places of the answer, with the
//! off-map state absorbing frames that match nothing (detours), so it reads as a
//! probability and drops below 0.5 while lost.
//!
//! Observation model: each row is standardised (z-scores; sparse candidates get a normal
//! Q-Q estimate of the row's mean and spread), a running per-reference mean of z is
//! subtracted (references that resemble everything, "hubs", would otherwise attract the
//! belief), z is clipped to `[z_min, z_max]` (one frame can neither prove a place nor rule
//! out the true one) and becomes the likelihood ratio `exp(beta * (z - z0))` against the
//! off-map state. A row nearly identical to the previous one (a stopped robot, a
//! duplicated frame) carries no new evidence and no motion, so it is down-weighted.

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
        }
    }
}

/// Log-likelihood penalty of the speed-0 states on a frame with novelty weight `w`: their
/// likelihood is multiplied by `exp(-STOP_PENALTY * w)`. A stop shows up as repeated rows
/// (w near 0, no penalty); a changing image while "stopped" means the belief is parked on
/// a place that merely looks like several consecutive frames (a detour past a look-alike,
/// a near-duplicate stretch), which this makes the model doubt.
const STOP_PENALTY: f32 = 1.0;

/// Weight of a place's own mass in the ranking key (see `SequenceMatcher::win`).
const CENTRE_SHARE: f64 = 1e-3;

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
    fn sanitised(&self) -> SequenceParams {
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

/// One frame's input: a full score row, or sparse candidates.
#[derive(Debug, Clone, Copy)]
pub enum Observation<'a> {
    /// Scores against every reference, in reference order (higher = more similar).
    /// Non-finite entries, and missing ones if the row is short, count as the row's lowest
    /// score; entries past the number of references are ignored.
    Row(&'a [f32]),
    /// `(reference, score)` pairs from an approximate index (e.g. its top 50-200); the
    /// other references are treated as unremarkable. Out-of-range indices and non-finite
    /// scores are ignored; a repeated index keeps its best score.
    Candidates(&'a [(usize, f32)]),
}

/// One frame's sequence answer.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceResult {
    /// 0-based position of the frame in push order.
    pub frame: usize,
    /// Best reference index (the centre of the most probable `+-window` stretch); 0 when
    /// the map is empty.
    pub reference: usize,
    /// Probability that the answer is right (the true place within `+-window` of
    /// `reference`), in [0, 1]; >= 0.5 means "confident". Low while lost or off the map.
    pub confidence: f32,
    /// Up to `top_k` candidates, best first: `(reference, mass)` where mass is the posterior
    /// mass within `+-window` of it (so `top[0] == (reference, confidence)`); entries are
    /// local maxima, more than `window` apart.
    pub top: Vec<(usize, f32)>,
}

/// The streaming sequence matcher: push one observation per query frame, in order.
///
/// Memory: `(lag + 1) x references x speeds` beliefs plus a few rows; per frame
/// `O(references x speeds)` for the filter and `lag` times that for the smoothing. No
/// allocation per frame in steady state except each result's `top` vector.
pub struct SequenceMatcher {
    p: SequenceParams,
    /// Number of references (places).
    r: usize,
    /// Number of speeds.
    nv: usize,
    top_k: usize,
    /// Per speed: integer part, fractional part, 1 / number of neighbouring speeds.
    lo: Vec<usize>,
    fr: Vec<f32>,
    inv_n: Vec<f32>,
    /// Probability of keeping the speed (1 - change - reset, or 1 - reset with one speed).
    keep: f32,
    change: f32,
    /// Ring of the last `lag + 1` filtered beliefs (speed-major: `[v * r + j]`), their
    /// off-map masses, likelihood rows, off-map likelihoods and novelty weights.
    alpha: Vec<f32>,
    alpha_off: Vec<f32>,
    lik: Vec<f32>,
    lik_off: Vec<f32>,
    weight: Vec<f32>,
    pushed: usize,
    emitted: usize,
    /// Scratch (speed-major) and per-place buffers, reused every frame.
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    buf_c: Vec<f32>,
    place: Vec<f32>,
    total: Vec<f32>,
    /// Ranking key per place: windowed mass plus a small share of the place's own mass,
    /// so that a posterior narrower than the window is answered at its centre, not at the
    /// first of several windows that all hold (almost) all of it.
    win: Vec<f64>,
    z: Vec<f32>,
    prev_z: Vec<f32>,
    has_prev: bool,
    col: Vec<f32>,
    sorted: Vec<f32>,
    top_buf: Vec<(usize, f64)>,
    /// Off-map mass of the last `settle` answers (a ring).
    recent_off: Vec<f32>,
}

impl SequenceMatcher {
    /// A matcher over `references` places that reports up to `top_k` candidates per frame.
    /// Parameters out of range are forced into range (run `validate` first to reject them).
    pub fn new(params: &SequenceParams, references: usize, top_k: usize) -> SequenceMatcher {
        let p = params.sanitised();
        let r = references;
        let nv = p.speeds.len();
        let slots = p.lag + 1;
        let lo: Vec<usize> = p.speeds.iter().map(|&s| s.floor() as usize).collect();
        let fr: Vec<f32> = p.speeds.iter().map(|&s| s - s.floor()).collect();
        let inv_n: Vec<f32> = (0..nv)
            .map(|v| {
                let n = usize::from(v > 0) + usize::from(v + 1 < nv);
                if n == 0 {
                    0.0
                } else {
                    1.0 / n as f32
                }
            })
            .collect();
        // With a single speed there is no neighbour to change to: keep that mass.
        let change = if nv > 1 { p.speed_change } else { 0.0 };
        let keep = 1.0 - change - p.speed_reset;
        SequenceMatcher {
            r,
            nv,
            top_k,
            lo,
            fr,
            inv_n,
            keep,
            change,
            alpha: vec![0.0; slots * nv * r],
            alpha_off: vec![0.0; slots],
            lik: vec![0.0; slots * r],
            lik_off: vec![0.0; slots],
            weight: vec![1.0; slots],
            pushed: 0,
            emitted: 0,
            buf_a: vec![0.0; nv * r],
            buf_b: vec![0.0; nv * r],
            buf_c: vec![0.0; nv * r],
            place: vec![0.0; r],
            total: vec![0.0; r],
            win: vec![0.0; r],
            z: vec![0.0; r],
            prev_z: vec![0.0; r],
            has_prev: false,
            col: vec![0.0; r],
            sorted: Vec::new(),
            top_buf: Vec::with_capacity(top_k.min(4096)),
            recent_off: Vec::with_capacity(p.settle),
            p,
        }
    }

    /// The parameters in use (after range forcing).
    pub fn params(&self) -> &SequenceParams {
        &self.p
    }

    /// Feeds the next query frame; appends to `out` the result that became final (frame
    /// `t - lag`), if any.
    pub fn push(&mut self, obs: Observation<'_>, out: &mut Vec<SequenceResult>) {
        let t = self.pushed;
        self.pushed += 1;
        if self.r == 0 {
            if t >= self.p.lag {
                out.push(self.empty_result(t - self.p.lag));
                self.emitted += 1;
            }
            return;
        }
        let slots = self.p.lag + 1;
        let s = t % slots;
        let (lik_off, w) = self.observe(obs, s);
        self.lik_off[s] = lik_off;
        self.weight[s] = w;
        let n = self.nv * self.r;
        // Forward step into slot s, from slot s - 1 (already filtered).
        if t == 0 {
            let a0 = 0.5 / (self.r as f32 * self.nv as f32);
            let (lik, alpha) = (&self.lik[s * self.r..(s + 1) * self.r], &mut self.alpha[s * n..(s + 1) * n]);
            for v in 0..self.nv {
                for (a, &l) in alpha[v * self.r..(v + 1) * self.r].iter_mut().zip(lik) {
                    *a = a0 * l;
                }
            }
            self.alpha_off[s] = 0.5 * lik_off;
        } else {
            let ps = (t - 1) % slots;
            let prev_off = self.alpha_off[ps];
            let mut pred = std::mem::take(&mut self.buf_a);
            let mut tmp = std::mem::take(&mut self.buf_b);
            let mut total = std::mem::take(&mut self.total);
            let prev = &self.alpha[ps * n..(ps + 1) * n];
            let mut off = self.predict(prev, prev_off, &mut pred, &mut tmp, &mut total);
            if w < 1.0 {
                for (q, &a) in pred.iter_mut().zip(prev) {
                    *q = w * *q + (1.0 - w) * a;
                }
                off = w * off + (1.0 - w) * prev_off;
            }
            let lik = &self.lik[s * self.r..(s + 1) * self.r];
            let alpha = &mut self.alpha[s * n..(s + 1) * n];
            for v in 0..self.nv {
                let dst = &mut alpha[v * self.r..(v + 1) * self.r];
                for ((a, &q), &l) in dst.iter_mut().zip(&pred[v * self.r..(v + 1) * self.r]).zip(lik) {
                    *a = q * l;
                }
            }
            self.alpha_off[s] = off * lik_off;
            self.penalise_stops(s, w);
            self.buf_a = pred;
            self.buf_b = tmp;
            self.total = total;
        }
        self.normalise_slot(s);
        if t >= self.p.lag {
            let frame = t - self.p.lag;
            let res = self.smoothed(frame, t);
            out.push(res);
            self.emitted += 1;
        }
    }

    /// Flushes the last `lag` frames (each smoothed with all the frames that arrived).
    pub fn finish(&mut self, out: &mut Vec<SequenceResult>) {
        if self.emitted >= self.pushed {
            return;
        }
        if self.r == 0 {
            while self.emitted < self.pushed {
                out.push(self.empty_result(self.emitted));
                self.emitted += 1;
            }
            return;
        }
        // One backward pass from the newest frame gives every pending frame its posterior;
        // results come out newest first, so reverse them afterwards.
        let first = self.emitted;
        let last = self.pushed - 1;
        let start = out.len();
        let slots = self.p.lag + 1;
        let n = self.nv * self.r;
        let mut b = std::mem::take(&mut self.buf_c);
        b.iter_mut().for_each(|x| *x = 1.0);
        let mut bo = 1.0f32;
        let mut k = last;
        loop {
            let res = self.posterior_result(k, &b, bo);
            out.push(res);
            if k == first {
                break;
            }
            bo = self.back_through(k % slots, &mut b, bo);
            k -= 1;
        }
        debug_assert_eq!(b.len(), n);
        self.buf_c = b;
        out[start..].reverse();
        self.emitted = self.pushed;
    }

    /// The current filtered belief's best reference and its mass within `+-window` (for
    /// live display), if any frame was pushed.
    pub fn current(&self) -> Option<(usize, f32)> {
        if self.pushed == 0 {
            return None;
        }
        if self.r == 0 {
            return Some((0, 0.0));
        }
        let n = self.nv * self.r;
        let s = (self.pushed - 1) % (self.p.lag + 1);
        let a = &self.alpha[s * n..(s + 1) * n];
        let r = self.r;
        let marg = |j: usize| -> f64 { (0..self.nv).map(|v| a[v * r + j] as f64).sum() };
        let w = self.p.window;
        let mut sum: f64 = (0..r.min(w + 1)).map(marg).sum();
        let (mut best, mut best_m) = (0usize, f64::NEG_INFINITY);
        for j in 0..r {
            if j > 0 {
                if j + w < r {
                    sum += marg(j + w);
                }
                if j > w {
                    sum -= marg(j - w - 1);
                }
            }
            if sum > best_m {
                best_m = sum;
                best = j;
            }
        }
        Some((best, (best_m as f32).clamp(0.0, 1.0)))
    }

    fn empty_result(&self, frame: usize) -> SequenceResult {
        SequenceResult { frame, reference: 0, confidence: 0.0, top: Vec::new() }
    }

    /// Writes the likelihood row of slot `s`; returns (off-map likelihood, novelty weight).
    fn observe(&mut self, obs: Observation<'_>, s: usize) -> (f32, f32) {
        let r = self.r;
        let informative = match obs {
            Observation::Row(row) => self.z_from_row(row),
            Observation::Candidates(c) => self.z_from_candidates(c),
        };
        let lik = &mut self.lik[s * r..(s + 1) * r];
        if !informative {
            // Time passes (the filter still moves) but the frame says nothing.
            lik.iter_mut().for_each(|l| *l = 1.0);
            return (1.0, 1.0);
        }
        let p = &self.p;
        let mut w = 1.0f32;
        if p.still > 0.0 && self.has_prev {
            let (mut zz, mut pp, mut zp) = (0.0f64, 0.0f64, 0.0f64);
            for (&a, &b) in self.z.iter().zip(&self.prev_z) {
                zz += a as f64 * a as f64;
                pp += b as f64 * b as f64;
                zp += a as f64 * b as f64;
            }
            let den = (zz * pp).sqrt();
            let rho = if den > 0.0 { zp / den } else { 0.0 };
            w = (((1.0 - rho) / (1.0 - p.still as f64)).clamp(0.0, 1.0)) as f32;
        }
        std::mem::swap(&mut self.z, &mut self.prev_z);
        self.has_prev = true;
        // prev_z now holds this frame's z.
        let rate = w * p.column_rate;
        let bw = w * p.beta;
        let mut mx = 0.0f32;
        for ((l, &z), c) in lik.iter_mut().zip(&self.prev_z).zip(self.col.iter_mut()) {
            let zc = (z - *c).clamp(p.z_min, p.z_max);
            let zc = if zc.is_nan() { p.z_min } else { zc };
            *c += rate * (z - *c);
            let ll = bw * (zc - p.z0);
            *l = ll;
            if ll > mx {
                mx = ll;
            }
        }
        for l in lik.iter_mut() {
            *l = (*l - mx).exp();
        }
        ((-mx).exp(), w)
    }

    /// z-scores of a full row into `self.z`; false when the row carries no information.
    fn z_from_row(&mut self, row: &[f32]) -> bool {
        let row = &row[..row.len().min(self.r)];
        let floor = row.iter().copied().filter(|x| x.is_finite()).fold(f32::INFINITY, f32::min);
        if !floor.is_finite() {
            return false;
        }
        for (z, &x) in self.z.iter_mut().zip(row.iter().chain(std::iter::repeat(&floor))) {
            *z = if x.is_finite() { x } else { floor };
        }
        let n = self.r as f64;
        let mean = self.z.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = self.z.iter().map(|&x| (x as f64 - mean) * (x as f64 - mean)).sum::<f64>() / n;
        let sd = var.sqrt();
        // Also catches a NaN spread.
        if sd.is_nan() || sd <= 1e-12 * mean.abs().max(1.0) {
            return false;
        }
        let (m, inv) = (mean, 1.0 / sd);
        self.z.iter_mut().for_each(|z| *z = ((*z as f64 - m) * inv) as f32);
        true
    }

    /// z-scores from sparse candidates into `self.z`: the row's mean and spread come from
    /// a least-squares fit of the candidates' order statistics to normal quantiles (the
    /// top quarter is left out, it may hold the match); non-candidates get z = 0.
    fn z_from_candidates(&mut self, cands: &[(usize, f32)]) -> bool {
        let r = self.r;
        self.sorted.clear();
        self.sorted.extend(cands.iter().filter(|(j, s)| *j < r && s.is_finite()).map(|&(_, s)| s));
        let k = self.sorted.len();
        if k == 0 {
            return false;
        }
        self.sorted.sort_unstable_by(|a, b| b.total_cmp(a));
        let o = &self.sorted;
        let (mut m, mut sd);
        if k >= 4 && k < r {
            let ks = k / 4..k;
            let cnt = ks.len() as f64;
            let q = |i: usize| probit(1.0 - (i as f64 + 0.5) / r as f64);
            let qm = ks.clone().map(q).sum::<f64>() / cnt;
            let ym = ks.clone().map(|i| o[i] as f64).sum::<f64>() / cnt;
            let (mut sxy, mut sxx) = (0.0, 0.0);
            for i in ks {
                let dq = q(i) - qm;
                sxy += dq * (o[i] as f64 - ym);
                sxx += dq * dq;
            }
            sd = sxy / sxx.max(1e-12);
            m = ym - sd * qm;
            if sd.is_nan() || sd <= 1e-9 {
                sd = ((o[0] - o[k - 1]) as f64).max(1e-6);
                m = o[k - 1] as f64;
            }
        } else {
            let mean = o.iter().map(|&x| x as f64).sum::<f64>() / k as f64;
            let var = o.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / k as f64;
            m = if k < r { o[k - 1] as f64 } else { mean };
            sd = var.sqrt().max(1e-6);
        }
        if !(m.is_finite() && sd.is_finite()) {
            return false;
        }
        self.z.iter_mut().for_each(|z| *z = f32::NEG_INFINITY);
        for &(j, s) in cands {
            if j < r && s.is_finite() {
                let z = ((s as f64 - m) / sd) as f32;
                if z > self.z[j] {
                    self.z[j] = z;
                }
            }
        }
        for z in self.z.iter_mut() {
            if *z == f32::NEG_INFINITY {
                *z = 0.0;
            }
        }
        true
    }

    /// Multiplies the speed-0 part of slot `s` by the stop penalty for novelty weight `w`
    /// (see `STOP_PENALTY`).
    fn penalise_stops(&mut self, s: usize, w: f32) {
        let (r, n) = (self.r, self.nv * self.r);
        let f = (-STOP_PENALTY * w).exp();
        let a = &mut self.alpha[s * n..(s + 1) * n];
        for v in (0..self.nv).filter(|&v| self.p.speeds[v] == 0.0) {
            a[v * r..(v + 1) * r].iter_mut().for_each(|x| *x *= f);
        }
    }

    /// Normalises slot `s` of the filtered belief to total mass 1 (restarting from the
    /// prior if it ever degenerates).
    fn normalise_slot(&mut self, s: usize) {
        let n = self.nv * self.r;
        let a = &mut self.alpha[s * n..(s + 1) * n];
        let total = sum_f64(a) + self.alpha_off[s] as f64;
        if total.is_finite() && total > 1e-300 {
            let inv = (1.0 / total) as f32;
            a.iter_mut().for_each(|x| *x *= inv);
            self.alpha_off[s] = (self.alpha_off[s] as f64 / total) as f32;
        } else {
            let u = 0.5 / n as f32;
            a.iter_mut().for_each(|x| *x = u);
            self.alpha_off[s] = 0.5;
        }
    }

    /// One transition: `pred = T prev` (speed change, move, jump / leave the map); returns
    /// the predicted off-map mass. `tmp` and `total` are scratch.
    fn predict(&self, prev: &[f32], prev_off: f32, pred: &mut [f32], tmp: &mut [f32], total: &mut [f32]) -> f32 {
        let (r, nv, p) = (self.r, self.nv, &self.p);
        // Speed change: tmp[v'] = sum_v M[v, v'] prev[v].
        let reset = p.speed_reset / nv as f32;
        sum_speeds(prev, total);
        for v in 0..nv {
            let left = (v > 0).then(|| (&prev[(v - 1) * r..v * r], self.change * self.inv_n[v - 1]));
            let right = (v + 1 < nv).then(|| (&prev[(v + 1) * r..(v + 2) * r], self.change * self.inv_n[v + 1]));
            let own = &prev[v * r..(v + 1) * r];
            mix(&mut tmp[v * r..(v + 1) * r], own, total, left, right, self.keep, reset, 1.0, 0.0);
        }
        // Move by the speed (fractional: split between floor and floor + 1), or step back;
        // then jump / re-enter from off the map.
        let mass_on = sum_f64(total);
        let stay = 1.0 - p.jump - p.leave;
        let entry = ((p.jump as f64 * mass_on + (1.0 - p.lost_stay as f64) * prev_off as f64) / r as f64) as f32;
        let e = entry / nv as f32;
        for v in 0..nv {
            move_forward(
                &mut pred[v * r..(v + 1) * r],
                &tmp[v * r..(v + 1) * r],
                self.lo[v],
                self.fr[v],
                p.back,
                stay,
                e,
            );
        }
        (p.leave as f64 * mass_on + p.lost_stay as f64 * prev_off as f64) as f32
    }

    /// The transposed transition: `b = T^T y`; returns the off-map entry. `tmp` and
    /// `total` are scratch.
    fn back_step(&self, y: &[f32], yo: f32, b: &mut [f32], tmp: &mut [f32], total: &mut [f32]) -> f32 {
        let (r, nv, p) = (self.r, self.nv, &self.p);
        for v in 0..nv {
            move_backward(&mut tmp[v * r..(v + 1) * r], &y[v * r..(v + 1) * r], self.lo[v], self.fr[v], p.back);
        }
        let ym = (sum_f64(y) / nv as f64 / r as f64) as f32;
        let stay = 1.0 - p.jump - p.leave;
        let add = p.jump * ym + p.leave * yo;
        let reset = p.speed_reset / nv as f32;
        sum_speeds(tmp, total);
        for v in 0..nv {
            let c = self.change * self.inv_n[v];
            let left = (v > 0).then(|| (&tmp[(v - 1) * r..v * r], c));
            let right = (v + 1 < nv).then(|| (&tmp[(v + 1) * r..(v + 2) * r], c));
            mix(&mut b[v * r..(v + 1) * r], &tmp[v * r..(v + 1) * r], total, left, right, self.keep, reset, stay, add);
        }
        p.lost_stay * yo + (1.0 - p.lost_stay) * ym
    }

    /// Replaces the backward message `b` (at frame k, of slot `sk`) by the one at frame
    /// k - 1; returns the new off-map entry. Uses buf_a / buf_b as scratch.
    fn back_through(&mut self, sk: usize, b: &mut [f32], bo: f32) -> f32 {
        let (r, n) = (self.r, self.nv * self.r);
        let mut y = std::mem::take(&mut self.buf_a);
        let mut tmp = std::mem::take(&mut self.buf_b);
        let mut total = std::mem::take(&mut self.total);
        let lik = &self.lik[sk * r..(sk + 1) * r];
        for v in 0..self.nv {
            for ((d, &x), &l) in y[v * r..(v + 1) * r].iter_mut().zip(&b[v * r..(v + 1) * r]).zip(lik) {
                *d = x * l;
            }
        }
        let f = (-STOP_PENALTY * self.weight[sk]).exp();
        for v in (0..self.nv).filter(|&v| self.p.speeds[v] == 0.0) {
            y[v * r..(v + 1) * r].iter_mut().for_each(|a| *a *= f);
        }
        let yo = bo * self.lik_off[sk];
        let mut nbo = self.back_step(&y, yo, b, &mut tmp, &mut total);
        let w = self.weight[sk];
        if w < 1.0 {
            // A still frame is mostly "no transition": the message passes through.
            for (d, &x) in b.iter_mut().zip(&y) {
                *d = w * *d + (1.0 - w) * x;
            }
            nbo = w * nbo + (1.0 - w) * yo;
        }
        // Rescale (messages only matter up to a constant) to stay inside f32's range.
        let mx = b.iter().fold(nbo, |m, &x| m.max(x));
        if mx.is_finite() && mx > 0.0 {
            let inv = 1.0 / mx;
            b.iter_mut().for_each(|x| *x *= inv);
            nbo *= inv;
        } else {
            b.iter_mut().for_each(|x| *x = 1.0);
            nbo = 1.0;
        }
        debug_assert_eq!(y.len(), n);
        self.buf_a = y;
        self.buf_b = tmp;
        self.total = total;
        nbo
    }

    /// The smoothed result of `frame` given frames up to `newest` (at most `lag` later).
    fn smoothed(&mut self, frame: usize, newest: usize) -> SequenceResult {
        let slots = self.p.lag + 1;
        let mut b = std::mem::take(&mut self.buf_c);
        b.iter_mut().for_each(|x| *x = 1.0);
        let mut bo = 1.0f32;
        let mut k = newest;
        while k > frame {
            bo = self.back_through(k % slots, &mut b, bo);
            k -= 1;
        }
        let res = self.posterior_result(frame, &b, bo);
        self.buf_c = b;
        res
    }

    /// Decision from `alpha(frame) * b`: the answer, its confidence and the top list.
    fn posterior_result(&mut self, frame: usize, b: &[f32], bo: f32) -> SequenceResult {
        let (r, n) = (self.r, self.nv * self.r);
        let s = frame % (self.p.lag + 1);
        let a = &self.alpha[s * n..(s + 1) * n];
        self.place.iter_mut().for_each(|x| *x = 0.0);
        for v in 0..self.nv {
            for ((pl, &x), &y) in self.place.iter_mut().zip(&a[v * r..(v + 1) * r]).zip(&b[v * r..(v + 1) * r]) {
                *pl += x * y;
            }
        }
        let off = self.alpha_off[s] as f64 * bo as f64;
        let total = sum_f64(&self.place) + off;
        let off_share = if total.is_finite() && total > 0.0 { (off / total) as f32 } else { 1.0 };
        if total.is_finite() && total > 0.0 {
            let inv = (1.0 / total) as f32;
            self.place.iter_mut().for_each(|x| *x *= inv);
        } else {
            let u = 1.0 / r as f32;
            self.place.iter_mut().for_each(|x| *x = u);
        }
        // Windowed mass: sum of place[j - w ..= j + w] (running sum in f64).
        let w = self.p.window;
        let mut sum: f64 = self.place[..r.min(w + 1)].iter().map(|&x| x as f64).sum();
        for j in 0..r {
            if j > 0 {
                if j + w < r {
                    sum += self.place[j + w] as f64;
                }
                if j > w {
                    sum -= self.place[j - w - 1] as f64;
                }
            }
            self.win[j] = sum.max(0.0) + CENTRE_SHARE * self.place[j] as f64;
        }
        let place = &self.place;
        let mass = |j: usize| -> f32 {
            let m: f64 = place[j.saturating_sub(w)..(j + w + 1).min(r)].iter().map(|&x| x as f64).sum();
            (m as f32).clamp(0.0, 1.0)
        };
        let mut best = 0usize;
        for j in 1..r {
            if self.win[j] > self.win[best] {
                best = j;
            }
        }
        let mut top = std::mem::take(&mut self.top_buf);
        top.clear();
        if self.top_k > 0 {
            for j in 0..r {
                let x = self.win[j];
                if top.len() == self.top_k && x <= top[top.len() - 1].1 {
                    continue;
                }
                // A local maximum: above every window within w on the left, not below any
                // on the right, so that two reported places are always more than w apart.
                let left = (j.saturating_sub(w)..j).all(|i| self.win[i] < x);
                let right = (j + 1..(j + w + 1).min(r)).all(|i| self.win[i] <= x);
                if left && right {
                    let pos = top.iter().position(|&(_, y)| x > y).unwrap_or(top.len());
                    if pos < self.top_k {
                        if top.len() == self.top_k {
                            top.pop();
                        }
                        top.insert(pos, (j, x));
                    }
                }
            }
        }
        // Answers are emitted in frame order, so the ring holds the frames just before.
        let settle = self.p.settle;
        if settle > 0 {
            if self.recent_off.len() == settle {
                self.recent_off.remove(0);
            }
            self.recent_off.push(off_share.clamp(0.0, 1.0));
        }
        // Only a belief that was lost (mostly off the map) in that span is discounted: a
        // drive that stays on the route keeps its confidence.
        let lost = self.recent_off.iter().fold(0f32, |m, &x| m.max(x));
        let trust = if lost >= 0.5 { 1.0 - lost } else { 1.0 };
        let mut list = Vec::with_capacity(top.len());
        list.extend(top.iter().map(|&(j, _)| (j, mass(j) * trust)));
        let confidence = mass(best) * trust;
        self.top_buf = top;
        SequenceResult { frame, reference: best, confidence, top: list }
    }
}

/// Sum of `x` in f64 precision where it matters (between blocks) and vectorisable f32
/// lanes inside each block.
fn sum_f64(x: &[f32]) -> f64 {
    let mut total = 0.0f64;
    for block in x.chunks(1024) {
        let mut lanes = [0.0f32; 8];
        let mut it = block.chunks_exact(8);
        for c in &mut it {
            for (l, &v) in lanes.iter_mut().zip(c) {
                *l += v;
            }
        }
        total += lanes.iter().map(|&l| l as f64).sum::<f64>() + it.remainder().iter().map(|&v| v as f64).sum::<f64>();
    }
    total
}

/// `total[j] = sum over speeds of a[v * r + j]`.
fn sum_speeds(a: &[f32], total: &mut [f32]) {
    let r = total.len();
    total.iter_mut().for_each(|x| *x = 0.0);
    if r == 0 {
        return;
    }
    for chunk in a.chunks_exact(r) {
        total.iter_mut().zip(chunk).for_each(|(t, &x)| *t += x);
    }
}

/// `dst = scale * (k_own * own + k_tot * total + cl * left + cr * right) + add`, the
/// speed-change step (neighbouring speeds optional), in one pass.
#[allow(clippy::too_many_arguments)]
fn mix(
    dst: &mut [f32],
    own: &[f32],
    total: &[f32],
    left: Option<(&[f32], f32)>,
    right: Option<(&[f32], f32)>,
    k_own: f32,
    k_tot: f32,
    scale: f32,
    add: f32,
) {
    let (ko, kt) = (scale * k_own, scale * k_tot);
    let base = dst.iter_mut().zip(own).zip(total);
    match (left, right) {
        (Some((l, cl)), Some((q, cr))) => {
            let (cl, cr) = (scale * cl, scale * cr);
            for (((d, &o), &t), (&a, &b)) in base.zip(l.iter().zip(q)) {
                *d = ko * o + kt * t + cl * a + cr * b + add;
            }
        }
        (Some((l, c)), None) | (None, Some((l, c))) => {
            let c = scale * c;
            for (((d, &o), &t), &a) in base.zip(l) {
                *d = ko * o + kt * t + c * a + add;
            }
        }
        (None, None) => {
            for ((d, &o), &t) in base {
                *d = ko * o + kt * t + add;
            }
        }
    }
}

/// Mass at place `j` after shifting `src` forward by `d`; mass pushed past the last place
/// stays at the last place (the route ends, the robot doesn't vanish).
fn shifted_at(src: &[f32], d: usize, j: usize) -> f32 {
    let r = src.len();
    if d >= r {
        return if j + 1 == r { src.iter().sum() } else { 0.0 };
    }
    let mut x = if j >= d { src[j - d] } else { 0.0 };
    if j + 1 == r && d > 0 {
        x += src[r - d..].iter().sum::<f32>();
    }
    x
}

/// Mass at place `j` after stepping `src` back by one; the first place can't step back.
fn stepped_back_at(src: &[f32], j: usize) -> f32 {
    let mut x = if j + 1 < src.len() { src[j + 1] } else { 0.0 };
    if j == 0 {
        x += src[0];
    }
    x
}

/// Forward move of one speed's belief: advance by `lo` (share `1 - f`) or `lo + 1` (share
/// `f`), or step back (share `back`), all scaled by `stay`, plus the entry mass `e`.
fn move_forward(dst: &mut [f32], src: &[f32], lo: usize, f: f32, back: f32, stay: f32, e: f32) {
    let r = dst.len();
    let (c0, c1, cb) = (stay * (1.0 - back) * (1.0 - f), stay * (1.0 - back) * f, stay * back);
    let at =
        |j: usize| c0 * shifted_at(src, lo, j) + c1 * shifted_at(src, lo + 1, j) + cb * stepped_back_at(src, j) + e;
    // Interior places [lo + 1, r - 2] read src[j - lo], src[j - lo - 1], src[j + 1].
    let a = lo + 1;
    if r >= 2 && a <= r - 2 {
        let n = r - 1 - a;
        let (s0, s1, sb) = (&src[a - lo..a - lo + n], &src[a - lo - 1..a - lo - 1 + n], &src[a + 1..a + 1 + n]);
        for (((d, &x0), &x1), &xb) in dst[a..a + n].iter_mut().zip(s0).zip(s1).zip(sb) {
            *d = c0 * x0 + c1 * x1 + cb * xb + e;
        }
        for j in (0..a).chain(r - 1..r) {
            dst[j] = at(j);
        }
    } else {
        for (j, d) in dst.iter_mut().enumerate() {
            *d = at(j);
        }
    }
}

/// Transpose of `move_forward` without the `stay` and entry terms:
/// `dst[j] = c0 * y[min(j + lo, r - 1)] + c1 * y[min(j + lo + 1, r - 1)] + cb * y[max(j, 1) - 1]`.
fn move_backward(dst: &mut [f32], y: &[f32], lo: usize, f: f32, back: f32) {
    let r = dst.len();
    let (c0, c1, cb) = ((1.0 - back) * (1.0 - f), (1.0 - back) * f, back);
    let at = |j: usize| {
        let last = r - 1;
        c0 * y[(j + lo).min(last)] + c1 * y[(j + lo + 1).min(last)] + cb * y[j.max(1) - 1]
    };
    // Interior places [1, r - lo - 2] read y[j + lo], y[j + lo + 1], y[j - 1].
    if r >= lo + 3 {
        let n = r - lo - 2;
        let (y0, y1, yb) = (&y[1 + lo..1 + lo + n], &y[2 + lo..2 + lo + n], &y[..n]);
        for (((d, &x0), &x1), &xb) in dst[1..1 + n].iter_mut().zip(y0).zip(y1).zip(yb) {
            *d = c0 * x0 + c1 * x1 + cb * xb;
        }
        for j in (0..1).chain(1 + n..r) {
            dst[j] = at(j);
        }
    } else {
        for (j, d) in dst.iter_mut().enumerate() {
            *d = at(j);
        }
    }
}

/// Inverse of the standard normal CDF (Acklam's rational approximation, relative error
/// below 1.2e-9), for the candidates' Q-Q fit. The coefficients are Acklam's, digit for
/// digit.
#[allow(clippy::excessive_precision)]
fn probit(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e+01,
        2.209460984245205e+02,
        -2.759285104469687e+02,
        1.383577518672690e+02,
        -3.066479806614716e+01,
        2.506628277459239e+00,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e+01,
        1.615858368580409e+02,
        -1.556989798598866e+02,
        6.680131188771972e+01,
        -1.328068155288572e+01,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e+00,
        -2.549732539343734e+00,
        4.374664141464968e+00,
        2.938163982698783e+00,
    ];
    const D: [f64; 4] = [7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e+00, 3.754408661907416e+00];
    let p = if p.is_finite() { p.clamp(1e-12, 1.0 - 1e-12) } else { 0.5 };
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SplitMix64: a small deterministic generator, so the tests need no crates.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        }
        fn uniform(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let u = self.uniform().max(1e-300);
            let v = self.uniform();
            (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
        }
        fn below(&mut self, n: usize) -> usize {
            (self.uniform() * n as f64) as usize % n.max(1)
        }
    }

    /// Score rows for a query whose frame k is at reference `path[k]` (None: a place not
    /// in the map). Background noise, a peak of random height at the true place (sometimes
    /// missing, as under seasonal change), and distractor peaks elsewhere.
    fn rows(path: &[Option<usize>], r: usize, seed: u64, peak: f64) -> Vec<Vec<f32>> {
        let mut rng = Rng(seed);
        let mut prev: Option<(Option<usize>, Vec<f32>)> = None;
        let mut out = Vec::new();
        for &p in path {
            // The same place twice in a row (a stop) gives the same image, the same row.
            if let Some((pp, row)) = &prev {
                if *pp == p && p.is_some() {
                    out.push(row.clone());
                    continue;
                }
            }
            let mut row: Vec<f64> = (0..r).map(|_| 0.2 + 0.03 * rng.normal()).collect();
            let bump = |row: &mut Vec<f64>, c: usize, a: f64| {
                for (j, x) in row.iter_mut().enumerate() {
                    let d = (j as f64 - c as f64) / 1.5;
                    *x += a * (-0.5 * d * d).exp();
                }
            };
            if let Some(c) = p {
                let a = if rng.uniform() < 0.15 { 0.0 } else { peak * (0.3 + 1.2 * rng.uniform()) };
                bump(&mut row, c, a);
            }
            if rng.uniform() < 0.5 {
                let c = rng.below(r);
                bump(&mut row, c, peak * (0.5 + 0.7 * rng.uniform()));
            }
            let row: Vec<f32> = row.into_iter().map(|x| x as f32).collect();
            prev = Some((p, row.clone()));
            out.push(row);
        }
        out
    }

    /// Peak height (background noise sd is 0.03): single images are right about 60% of
    /// the time, as on the Nordland dev set.
    const PEAK: f64 = 0.10;

    fn run(params: &SequenceParams, r: usize, rows: &[Vec<f32>]) -> Vec<SequenceResult> {
        let mut m = SequenceMatcher::new(params, r, 5);
        let mut out = Vec::new();
        for row in rows {
            m.push(Observation::Row(row), &mut out);
        }
        m.finish(&mut out);
        out
    }

    fn correct(res: &SequenceResult, truth: Option<usize>, tol: usize) -> bool {
        truth.is_some_and(|t| res.reference.abs_diff(t) <= tol)
    }

    fn accuracy(res: &[SequenceResult], path: &[Option<usize>], from: usize) -> f64 {
        let n = (from..path.len()).filter(|&k| correct(&res[k], path[k], 2)).count();
        n as f64 / (path.len() - from) as f64
    }

    fn single_image(rows: &[Vec<f32>], path: &[Option<usize>]) -> f64 {
        let ok = rows
            .iter()
            .zip(path)
            .filter(|(row, p)| {
                let best = (0..row.len()).max_by(|&a, &b| row[a].total_cmp(&row[b])).unwrap();
                p.is_some_and(|t| best.abs_diff(t) <= 2)
            })
            .count();
        ok as f64 / rows.len() as f64
    }

    /// Positions from a list of (frames, speed) pieces, starting at `start`.
    fn drive(start: f64, pieces: &[(usize, f64)]) -> Vec<Option<usize>> {
        let mut p = start;
        let mut out = Vec::new();
        for &(n, v) in pieces {
            for _ in 0..n {
                out.push(Some(p.round() as usize));
                p += v;
            }
        }
        out
    }

    fn causal() -> SequenceParams {
        SequenceParams { lag: 0, ..SequenceParams::default() }
    }

    #[test]
    fn defaults_validate_and_bad_values_name_their_key() {
        assert_eq!(SequenceParams::default().validate(), Ok(()));
        let cases: Vec<(SequenceParams, &str)> = vec![
            (SequenceParams { beta: 0.0, ..Default::default() }, "sequence.beta"),
            (SequenceParams { beta: f32::NAN, ..Default::default() }, "sequence.beta"),
            (SequenceParams { lag: MAX_LAG + 1, ..Default::default() }, "sequence.lag"),
            (SequenceParams { z_min: 6.0, ..Default::default() }, "sequence.z_min"),
            (SequenceParams { speeds: vec![], ..Default::default() }, "sequence.speeds"),
            (SequenceParams { speeds: vec![1.0, -1.0], ..Default::default() }, "sequence.speeds"),
            (SequenceParams { jump: 1.5, ..Default::default() }, "sequence.jump"),
            (SequenceParams { jump: 0.6, leave: 0.6, ..Default::default() }, "sequence.jump"),
            (SequenceParams { still: 1.0, ..Default::default() }, "sequence.still"),
            (SequenceParams { lost_stay: -0.1, ..Default::default() }, "sequence.lost_stay"),
            (SequenceParams { speed_change: 0.7, speed_reset: 0.7, ..Default::default() }, "sequence.speed_change"),
        ];
        for (p, key) in cases {
            let e = p.validate().expect_err(key);
            assert!(e.contains(key), "{e} should name {key}");
        }
    }

    /// The backward step must be the exact transpose of the (stochastic) forward step,
    /// or the smoothed posteriors are wrong.
    #[test]
    fn transition_is_stochastic_and_backward_is_its_transpose() {
        let r = 9;
        let p = SequenceParams { speeds: vec![0.0, 0.5, 1.0, 2.5, 12.0], back: 0.05, ..Default::default() };
        let m = SequenceMatcher::new(&p, r, 3);
        let n = m.nv * r;
        let mut t = vec![vec![0.0f64; n + 1]; n + 1]; // t[to][from]
        let (mut pred, mut tmp, mut tot) = (vec![0.0; n], vec![0.0; n], vec![0.0; r]);
        for from in 0..=n {
            let mut a = vec![0.0f32; n];
            let off = if from == n { 1.0 } else { 0.0 };
            if from < n {
                a[from] = 1.0;
            }
            let po = m.predict(&a, off, &mut pred, &mut tmp, &mut tot);
            for to in 0..n {
                t[to][from] = pred[to] as f64;
            }
            t[n][from] = po as f64;
            let col: f64 = (0..=n).map(|to| t[to][from]).sum();
            assert!((col - 1.0).abs() < 1e-5, "column {from} sums to {col}");
        }
        let mut rng = Rng(7);
        let y: Vec<f32> = (0..n).map(|_| rng.uniform() as f32).collect();
        let yo = 0.3f32;
        let mut b = vec![0.0f32; n];
        let bo = m.back_step(&y, yo, &mut b, &mut tmp, &mut tot);
        for from in 0..=n {
            let want: f64 = (0..n).map(|to| t[to][from] * y[to] as f64).sum::<f64>() + t[n][from] * yo as f64;
            let got = if from < n { b[from] } else { bo } as f64;
            assert!((want - got).abs() < 1e-5, "state {from}: {got} vs {want}");
        }
    }

    #[test]
    fn constant_speed_beats_single_images() {
        let path = drive(20.0, &[(250, 1.0)]);
        let rows = rows(&path, 400, 1, PEAK);
        let single = single_image(&rows, &path);
        let res = run(&causal(), 400, &rows);
        let acc = accuracy(&res, &path, 10);
        assert!(single < 0.8, "the test must be hard for single images ({single})");
        assert!(acc >= 0.95, "sequence accuracy {acc} (single image {single})");
    }

    #[test]
    fn speed_changes_and_stops_are_followed() {
        // Slow, fast (3x), a 20-frame stop (identical rows), half speed, 2x.
        let path = drive(10.0, &[(40, 1.0), (30, 3.0), (20, 0.0), (40, 0.5), (40, 2.0), (30, 1.2)]);
        let r = 400;
        let rows = rows(&path, r, 2, PEAK);
        let single = single_image(&rows, &path);
        for (params, want) in [(causal(), 0.85), (SequenceParams::default(), 0.93)] {
            let res = run(&params, r, &rows);
            let acc = accuracy(&res, &path, 10);
            assert!(acc >= want, "lag {}: accuracy {acc} < {want} (single {single})", params.lag);
        }
    }

    /// After a jump to another part of the route the answer must be right again within a
    /// bounded number of frames, and stay right.
    #[test]
    fn relocalises_after_a_jump_within_a_bound() {
        let mut path = drive(300.0, &[(80, 1.0)]);
        path.extend(drive(60.0, &[(80, 1.0)]));
        let r = 500;
        let rows = rows(&path, r, 3, PEAK);
        let res = run(&causal(), r, &rows);
        const BOUND: usize = 12;
        let ok_from =
            (80..160).find(|&k| (k..160).filter(|&i| correct(&res[i], path[i], 2)).count() >= (160 - k) * 95 / 100);
        let k = ok_from.expect("never relocalised");
        assert!(k - 80 <= BOUND, "relocalised {} frames after the jump (bound {BOUND})", k - 80);
    }

    /// Frames whose place is not in the map must not be reported as confident matches,
    /// and the matcher must find the route again after rejoining it.
    #[test]
    fn detour_is_not_confident_and_is_recovered() {
        let mut path = drive(20.0, &[(100, 1.0)]);
        path.extend(std::iter::repeat_n(None, 60));
        path.extend(drive(250.0, &[(100, 1.0)]));
        let r = 400;
        let rows = rows(&path, r, 4, PEAK);
        for params in [causal(), SequenceParams::default()] {
            let res = run(&params, r, &rows);
            let det: Vec<&SequenceResult> = res[100..160].iter().collect();
            let confident = det.iter().filter(|x| x.confidence >= 0.5).count();
            // The first couple of detour frames may still look like the route at lag 0.
            assert!(confident <= 2, "lag {}: {confident} confident detour frames", params.lag);
            assert!(det[5..].iter().all(|x| x.confidence < 0.5), "lag {}: confident deep in the detour", params.lag);
            let after = accuracy(&res[175..], &path[175..], 0);
            assert!(after >= 0.95, "lag {}: accuracy after rejoining {after}", params.lag);
            // A re-entry is trusted only once it has held `settle` frames past the last
            // lost one, and then it is.
            let back: Vec<f32> = res[160..].iter().map(|x| x.confidence).collect();
            assert!(back[..5].iter().all(|&c| c < 0.5), "lag {}: trusted at once on rejoining: {back:?}", params.lag);
            let settled = 160 + 5 + params.settle + 10;
            let plain = run(&SequenceParams { settle: 0, ..params.clone() }, r, &rows);
            let sure = |res: &[SequenceResult]| res[settled..].iter().filter(|x| x.confidence >= 0.5).count();
            let (with, without) = (sure(&res), sure(&plain));
            // The belief can hover near "lost" for a while after a long detour (more so
            // causally), and each lost frame restarts the discount: fewer right answers
            // are confident for a while, the price of no confident detour frames.
            let keep = if params.lag == 0 { 1 } else { 4 };
            assert!(
                with * 10 >= without * keep && with > 0,
                "lag {}: {with} confident after settling, {without} without",
                params.lag
            );
        }
    }

    #[test]
    fn lag_emits_every_frame_in_order_and_is_at_least_as_accurate() {
        let path = drive(10.0, &[(60, 1.0), (40, 2.0), (15, 0.0), (60, 0.7)]);
        let r = 300;
        let rows = rows(&path, r, 5, PEAK);
        let lag = 8;
        let mut m = SequenceMatcher::new(&SequenceParams { lag, ..Default::default() }, r, 5);
        let mut out = Vec::new();
        for (k, row) in rows.iter().enumerate() {
            m.push(Observation::Row(row), &mut out);
            assert_eq!(out.len(), (k + 1).saturating_sub(lag), "frame t - lag is final when t arrives");
        }
        m.finish(&mut out);
        assert_eq!(out.len(), rows.len());
        assert!(out.iter().enumerate().all(|(k, x)| x.frame == k));
        let causal_res = run(&causal(), r, &rows);
        let (a0, al) = (accuracy(&causal_res, &path, 0), accuracy(&out, &path, 0));
        assert!(al >= a0, "lag {lag} accuracy {al} < causal {a0}");
        assert!(al > 0.9, "lag accuracy {al}");
        // Finishing twice, or pushing nothing, adds nothing.
        let n = out.len();
        m.finish(&mut out);
        assert_eq!(out.len(), n);
    }

    #[test]
    fn sparse_candidates_containing_the_path_agree_with_full_rows() {
        let path = drive(15.0, &[(80, 1.0), (40, 1.8), (60, 0.6)]);
        let r = 600;
        let rows = rows(&path, r, 6, PEAK);
        let full = run(&SequenceParams::default(), r, &rows);
        let mut m = SequenceMatcher::new(&SequenceParams::default(), r, 5);
        let mut sparse = Vec::new();
        for (row, p) in rows.iter().zip(&path) {
            let mut idx: Vec<usize> = (0..r).collect();
            idx.sort_by(|&a, &b| row[b].total_cmp(&row[a]));
            idx.truncate(60);
            if let Some(t) = p {
                if !idx.contains(t) {
                    idx.push(*t);
                }
            }
            let cands: Vec<(usize, f32)> = idx.iter().map(|&j| (j, row[j])).collect();
            m.push(Observation::Candidates(&cands), &mut sparse);
        }
        m.finish(&mut sparse);
        assert_eq!(sparse.len(), full.len());
        let same = full.iter().zip(&sparse).filter(|(a, b)| a.reference.abs_diff(b.reference) <= 1).count();
        assert!(same as f64 >= 0.97 * full.len() as f64, "only {same} of {} answers agree", full.len());
        assert!(accuracy(&sparse, &path, 5) >= 0.93, "sparse accuracy {}", accuracy(&sparse, &path, 5));
    }

    #[test]
    fn top_list_is_ranked_separated_and_led_by_the_answer() {
        let path = drive(5.0, &[(120, 1.0)]);
        let r = 200;
        let rows = rows(&path, r, 8, PEAK);
        // Without the re-entry discount: this checks the ranking and calibration from the
        // first frames on.
        let p = SequenceParams { lag: 3, settle: 0, ..Default::default() };
        let mut m = SequenceMatcher::new(&p, r, 10);
        let mut out = Vec::new();
        for row in &rows {
            m.push(Observation::Row(row), &mut out);
        }
        m.finish(&mut out);
        for x in &out {
            assert!(!x.top.is_empty() && x.top.len() <= 10);
            assert_eq!(x.top[0], (x.reference, x.confidence));
            // Ranked by mass; near-ties may be ordered by the centre share of the key.
            assert!(x.top.windows(2).all(|w| w[0].1 + CENTRE_SHARE as f32 >= w[1].1));
            for (i, a) in x.top.iter().enumerate() {
                assert!(x.top[i + 1..].iter().all(|b| a.0.abs_diff(b.0) > p.window));
            }
            let mass: f32 = x.top.iter().map(|t| t.1).sum();
            assert!(mass <= 1.0 + 1e-4, "windows are disjoint, their masses can't exceed 1: {mass}");
        }
        // On a clean, well-matched drive the confident frames are right.
        let conf: Vec<_> = out[10..].iter().zip(&path[10..]).filter(|(x, _)| x.confidence >= 0.5).collect();
        assert!(conf.len() >= 80, "only {} of 110 frames confident", conf.len());
        assert!(conf.iter().filter(|(x, p)| correct(x, **p, 2)).count() as f64 >= 0.97 * conf.len() as f64);
    }

    #[test]
    fn still_rows_do_not_pile_up_evidence() {
        // A stop at a place whose row points at a distractor: identical rows must not turn
        // one misleading frame into certainty.
        let r = 300;
        let path = drive(20.0, &[(60, 1.0)]);
        let mut rows = rows(&path, r, 9, 0.06);
        let mut bad: Vec<f32> = rows[59].iter().map(|&x| x * 0.0 + 0.2).collect();
        bad[200] = 0.45;
        bad[10] = 0.01;
        for _ in 0..25 {
            rows.push(bad.clone());
        }
        let res = run(&causal(), r, &rows);
        assert!(res[60..].iter().all(|x| !(x.reference.abs_diff(200) <= 2 && x.confidence >= 0.5)));
    }

    #[test]
    fn current_tracks_the_filter() {
        let path = drive(30.0, &[(40, 1.0)]);
        let rows = rows(&path, 100, 10, PEAK);
        let mut m = SequenceMatcher::new(&SequenceParams::default(), 100, 3);
        assert_eq!(m.current(), None);
        let mut out = Vec::new();
        for row in &rows {
            m.push(Observation::Row(row), &mut out);
        }
        let (j, c) = m.current().unwrap();
        assert!(j.abs_diff(path[39].unwrap()) <= 2 && c > 0.5, "current {j} {c}");
    }

    /// Nothing may panic or produce NaN: empty, NaN, infinite, short and long rows, bad
    /// candidates, one reference, no references, no top list, extreme parameters.
    #[test]
    fn hostile_inputs_never_panic() {
        let nan = f32::NAN;
        let inputs: Vec<Vec<f32>> = vec![
            vec![],
            vec![nan; 7],
            vec![0.3; 7],
            vec![f32::INFINITY, 0.1, nan, -f32::INFINITY, 0.2, 0.5, 0.1],
            vec![0.1, 0.9],
            vec![0.2; 50],
            vec![f32::MAX, -f32::MAX, 0.0, 1e-38, 3.0, 0.0, 0.0],
        ];
        let weird = SequenceParams {
            lag: 3,
            window: 50,
            beta: f32::INFINITY,
            z_min: 9.0,
            z_max: 1.0,
            speeds: vec![f32::NAN, 100.0],
            jump: 0.9,
            leave: 0.9,
            still: 2.0,
            ..Default::default()
        };
        for params in [SequenceParams::default(), causal(), weird] {
            for r in [0usize, 1, 2, 7] {
                for top_k in [0usize, 1, 4] {
                    let mut m = SequenceMatcher::new(&params, r, top_k);
                    let mut out = Vec::new();
                    for (i, row) in inputs.iter().enumerate() {
                        m.push(Observation::Row(row), &mut out);
                        let c: Vec<(usize, f32)> = vec![(usize::MAX, 1.0), (i % 3, nan), (0, 0.4), (0, 0.6), (1, 0.1)];
                        m.push(Observation::Candidates(&c), &mut out);
                        let huge: Vec<(usize, f32)> =
                            (0..6).map(|j| (j, if j % 2 == 0 { f32::MAX } else { -f32::MAX })).collect();
                        m.push(Observation::Candidates(&huge), &mut out);
                        m.push(Observation::Candidates(&[]), &mut out);
                        let _ = m.current();
                    }
                    m.finish(&mut out);
                    assert_eq!(out.len(), 4 * inputs.len());
                    for (k, x) in out.iter().enumerate() {
                        assert_eq!(x.frame, k);
                        assert!(x.confidence.is_finite() && (0.0..=1.0).contains(&x.confidence));
                        assert!(r == 0 || x.reference < r);
                        assert!(x.top.len() <= top_k);
                        assert!(x.top.iter().all(|t| t.1.is_finite() && t.0 < r.max(1)));
                    }
                }
            }
        }
        // finish with nothing pushed is a no-op.
        let mut m = SequenceMatcher::new(&SequenceParams::default(), 10, 3);
        let mut out = Vec::new();
        m.finish(&mut out);
        assert!(out.is_empty() && m.current().is_none());
    }

    #[test]
    fn probit_inverts_the_normal_cdf() {
        assert!(probit(0.5).abs() < 1e-9);
        assert!((probit(0.975) - 1.959_963_985).abs() < 1e-6);
        assert!((probit(0.001) + 3.090_232_306).abs() < 1e-6);
        assert!((probit(1e-6) + 4.753_424_309).abs() < 1e-5);
    }
}
