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

/// Log-likelihood penalty of the speed-0 states on a frame with novelty weight `w`: their
/// likelihood is multiplied by `exp(-STOP_PENALTY * w)`. A stop shows up as repeated rows
/// (w near 0, no penalty); a changing image while "stopped" means the belief is parked on
/// a place that merely looks like several consecutive frames (a detour past a look-alike,
/// a near-duplicate stretch), which this makes the model doubt.
const STOP_PENALTY: f32 = 1.0;

/// Weight of a place's own mass in the ranking key (see `SequenceMatcher::win`).
const CENTRE_SHARE: f64 = 1e-3;

/// Odometry moves the belief by the `u` places it says the robot advanced (see
/// `SequenceMatcher::step`), and is evidence on the speed states, so that they carry on at
/// its speed where it stops: a speed `s` gets `ODO_FLOOR + exp(-((s - u) / sigma)^2 / 2)`,
/// `sigma = ODO_SIGMA + ODO_SCALE * u`. The floor keeps every speed alive (wheels slip,
/// odometry is recalibrated), ODO_SIGMA the speed grid's spacing (the default grid has no
/// speed between 2 and 3) and slip, ODO_SCALE the odometry's scale error (about 5 %). The
/// factors are relative to the best speed's and raised to the frame's novelty weight, as
/// its image evidence is weighed.
const ODO_FLOOR: f32 = 0.02;
const ODO_SIGMA: f32 = 0.5;
const ODO_SCALE: f32 = 0.05;

/// Most places one frame's odometry may move the belief (the speeds' own bound).
const MAX_MOVE: f32 = 64.0;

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
    /// Per slot and speed: the factor of the speed state's likelihood (the stop penalty
    /// and the odometry's evidence), `[slot * nv + v]`.
    speed_lik: Vec<f32>,
    /// Per slot: the places the odometry says the robot advanced into that frame (NaN:
    /// none); where known, every speed state moves by it (see `step`).
    moved: Vec<f32>,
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
            speed_lik: vec![1.0; slots * nv],
            moved: vec![f32::NAN; slots],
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
        self.push_moved(obs, None, out)
    }

    /// [`push`](Self::push) with how many places the robot advanced since the previous
    /// frame, as its odometry measured it (None: unknown, the motion model alone).
    pub fn push_moved(&mut self, obs: Observation<'_>, advanced: Option<f32>, out: &mut Vec<SequenceResult>) {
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
        let stop = (-STOP_PENALTY * w).exp();
        let advanced = advanced.filter(|u| u.is_finite() && *u >= 0.0).map(|u| u.min(MAX_MOVE));
        self.moved[s] = advanced.unwrap_or(f32::NAN);
        let odo = |speed: f32| match advanced {
            Some(u) => {
                let d = (speed - u) / (ODO_SIGMA + ODO_SCALE * u);
                ODO_FLOOR + (-0.5 * d * d).exp()
            }
            None => 1.0,
        };
        // Relative to the speed that agrees best: odometry says which speed, not whether
        // the robot is on the map (a speed between two of the grid's would otherwise
        // push the belief off it).
        let best = self.p.speeds.iter().map(|&v| odo(v)).fold(f32::MIN_POSITIVE, f32::max);
        for (v, f) in self.speed_lik[s * self.nv..(s + 1) * self.nv].iter_mut().enumerate() {
            let speed = self.p.speeds[v];
            *f = if speed == 0.0 { stop } else { 1.0 };
            // Tempered by the frame's novelty, as its image evidence is: a still frame (a
            // repeated image) is mostly no transition, so what the odometry says of this
            // step's speed barely applies.
            *f *= (odo(speed) / best).powf(w);
        }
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
            let mut off = self.predict(s, prev, prev_off, &mut pred, &mut tmp, &mut total);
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
            self.weigh_speeds(s);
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

    /// Multiplies slot `s`'s speed states by their factors: the stop penalty for the
    /// frame's novelty (see `STOP_PENALTY`) and the odometry's evidence (`ODO_FLOOR`).
    fn weigh_speeds(&mut self, s: usize) {
        let (r, n, nv) = (self.r, self.nv * self.r, self.nv);
        let a = &mut self.alpha[s * n..(s + 1) * n];
        for (v, &f) in self.speed_lik[s * nv..(s + 1) * nv].iter().enumerate() {
            if f != 1.0 {
                a[v * r..(v + 1) * r].iter_mut().for_each(|x| *x *= f);
            }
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
    fn predict(
        &self,
        s: usize,
        prev: &[f32],
        prev_off: f32,
        pred: &mut [f32],
        tmp: &mut [f32],
        total: &mut [f32],
    ) -> f32 {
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
            let (lo, fr) = self.step(s, v);
            move_forward(&mut pred[v * r..(v + 1) * r], &tmp[v * r..(v + 1) * r], lo, fr, p.back, stay, e);
        }
        (p.leave as f64 * mass_on + p.lost_stay as f64 * prev_off as f64) as f32
    }

    /// How far speed state `v` moves into the frame of slot `s`: integer places and the
    /// fraction of the mass that goes one further. Where the frame has odometry, every
    /// state moves by what it measured (SMART's idea: the motion model centred on the
    /// odometry, the split between two places and the image evidence absorbing its scale
    /// error and slip); the speed states still track it through their evidence, so that
    /// where the odometry stops the motion model carries on at the speed it last said.
    fn step(&self, s: usize, v: usize) -> (usize, f32) {
        let u = self.moved[s];
        if u.is_nan() {
            (self.lo[v], self.fr[v])
        } else {
            (u.floor() as usize, u - u.floor())
        }
    }

    /// The transposed transition: `b = T^T y`; returns the off-map entry. `tmp` and
    /// `total` are scratch.
    fn back_step(&self, sk: usize, y: &[f32], yo: f32, b: &mut [f32], tmp: &mut [f32], total: &mut [f32]) -> f32 {
        let (r, nv, p) = (self.r, self.nv, &self.p);
        for v in 0..nv {
            let (lo, fr) = self.step(sk, v);
            move_backward(&mut tmp[v * r..(v + 1) * r], &y[v * r..(v + 1) * r], lo, fr, p.back);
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
        for (v, &f) in self.speed_lik[sk * self.nv..(sk + 1) * self.nv].iter().enumerate() {
            if f != 1.0 {
                y[v * r..(v + 1) * r].iter_mut().for_each(|a| *a *= f);
            }
        }
        let yo = bo * self.lik_off[sk];
        let mut nbo = self.back_step(sk, &y, yo, b, &mut tmp, &mut total);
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

mod motion;
mod params;
mod stage;

use motion::*;
pub use params::{SequenceParams, MAX_LAG, MAX_SPEEDS};
pub use stage::SequenceStage;

#[cfg(test)]
mod tests;
