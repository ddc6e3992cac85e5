//! Sequence matching: turns one score row (or an index's candidates) per query frame into
//! a place estimate that uses the frames before it (and, with a lag, a few after it).
//!
//! Method: a hidden Markov model over (place on the reference route, speed) plus one
//! "off the map" state, run as a forward filter with fixed-lag smoothing. Single images
//! under seasonal change are right only about half the time, but the true place moves
//! smoothly along the route while false matches jump around, so accumulating evidence
//! along plausible motions (SeqSLAM's idea) recovers most frames. The HMM form keeps
//! speed as a persistent but changeable belief (stops, 0..4 places per frame, other frame
//! rates), needs no warm-up window, and yields a posterior: the confidence is the
//! posterior mass within `window` places of the answer, with the off-map state absorbing
//! frames that match nothing (detours), so it reads as a probability and drops below 0.5
//! while lost.
//!
//! Sparse belief: almost every place of a large map holds the same, tiny mass (what
//! relocalisation jumps and re-entries spread uniformly), so the belief is held as that
//! background value per speed plus the places where evidence or motion has put more (a
//! sorted support with one value per speed). A place joins the support when it is a
//! candidate of the frame or a place a supported one moves to, and leaves it (its mass
//! returns to the background) when it is among the weakest that together hold a
//! [`PRUNE_SHARE`] of the support's mass over the background: a place seen once and never
//! again along any motion. Consecutive evidence along a motion is never pruned, so relocalisation works
//! as in the full model. Work per frame is O((candidates + support) x speeds), whatever
//! the map's size; with full score rows (small maps) every place above the row's floor is
//! a candidate, and the result is the full model's up to what pruning drops. The
//! support's own places are scored exactly (through the caller's scorer, from the mapped
//! database) besides an index's candidates, so a true place missing from the candidates
//! does not erode the belief. Multi-drive maps: the motion never crosses a boundary
//! between drives (a step past a drive's last row stays there), and answer windows stay
//! within one drive.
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

/// Weight of a place's own mass in the ranking key (see `SequenceMatcher::windows`).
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

/// Each frame the support sheds its weakest places (those whose mass over the background
/// sums to at most this share of all the support's) unless they are candidates of the
/// frame: a place seen once and never again along any motion leaves it at once in a large
/// map, while a run of consecutive evidence along a motion is never pruned, so
/// relocalisation works as in the full model.
const PRUNE_SHARE: f64 = 1e-4;

/// The share of a frame's mass over the background that its support sheds once the next
/// frame has been filtered from it, candidates included: the smoothing then works on the
/// places that carry the belief, not on every candidate of every frame of the lag.
const COMPACT_SHARE: f64 = 1e-4;

/// Most places the support holds (the strongest, by their ratio to the background): a
/// bound on the work per frame whatever the evidence (a row of equal scores makes every
/// place a candidate).
pub const BEAM: usize = 4096;

/// Supported places scored exactly each frame (besides the candidates), the most
/// probable first: those holding at least `LIVE_SHARE` of the most probable one's mass.
const LIVE_MAX: usize = 64;
const LIVE_SHARE: f32 = 1e-3;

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

/// Scores references exactly against the current query, on the scale of the candidates'
/// scores: given rows, writes one score each (a non-finite score: not known).
pub type Scorer<'a> = &'a mut dyn FnMut(&[usize], &mut Vec<f32>);

/// One frame's sequence answer.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceResult {
    /// 0-based position of the frame in push order.
    pub frame: usize,
    /// Best reference index (the centre of the most probable `+-window` stretch); 0 when
    /// the map is empty.
    pub reference: usize,
    /// Probability that the answer is right (the true place within `+-window` of
    /// `reference`, in its drive), in [0, 1]; >= 0.5 means "confident". Low while lost or
    /// off the map.
    pub confidence: f32,
    /// Up to `top_k` candidates, best first: `(reference, mass)` where mass is the posterior
    /// mass within `+-window` of it (so `top[0] == (reference, confidence)`); entries are
    /// local maxima, more than `window` apart.
    pub top: Vec<(usize, f32)>,
}

/// One frame's filtered belief: the background value of each speed state, the supported
/// places (sorted) with their states, the frame's likelihoods and transition factors.
#[derive(Debug, Default)]
struct Slot {
    places: Vec<u32>,
    /// `[i * nv + v]`: place `places[i]`, speed `v`.
    a: Vec<f32>,
    /// The likelihood at each supported place (the others have `l_bg`).
    lik: Vec<f32>,
    bg: Vec<f32>,
    off: f32,
    l_bg: f32,
    l_off: f32,
    /// Novelty weight (1: a new image; 0: the previous one again).
    weight: f32,
    /// Per speed: the stop penalty and the odometry's evidence.
    speed_lik: Vec<f32>,
    /// Places the odometry says the robot advanced into this frame (NaN: none).
    moved: f32,
    /// How many of `places` are sorted (all, once the frame is filtered; while it is
    /// built, the candidates that joined follow the sorted moves).
    sorted: usize,
}

impl Slot {
    /// The index of `place` in the support (a binary search: the support is small, and a
    /// per-reference index would cost a cache miss per lookup on a large map).
    fn idx(&self, place: usize) -> Option<usize> {
        let p = place as u32;
        let sorted = &self.places[..self.sorted];
        sorted
            .binary_search(&p)
            .ok()
            .or_else(|| self.places[self.sorted..].iter().position(|&q| q == p).map(|i| i + self.sorted))
    }

    fn clear(&mut self) {
        self.sorted = 0;
        self.places.clear();
        self.a.clear();
        self.lik.clear();
    }
}

/// The streaming sequence matcher: push one observation per query frame, in order.
///
/// Memory: `lag + 2` frames of the supported places' states, plus one small index per
/// frame and one float per reference for the hub removal (a few MB at a million
/// references); work per frame O((candidates + support) x speeds x (lag + 1)), not
/// O(references), except that a full row is read once. No allocation per frame in steady
/// state except each result's `top` vector.
pub struct SequenceMatcher {
    p: SequenceParams,
    /// Number of references (places).
    r: usize,
    /// Number of speeds.
    nv: usize,
    top_k: usize,
    /// First row of each drive (starts with 0), sorted.
    drives: Vec<usize>,
    /// (last row of a drive, the row of another drive showing the same place): a move
    /// past the drive's end continues from there.
    links: Vec<(usize, usize)>,
    /// Per speed: integer part, fractional part, 1 / number of neighbouring speeds.
    lo: Vec<usize>,
    fr: Vec<f32>,
    inv_n: Vec<f32>,
    /// Probability of keeping the speed (1 - change - reset, or 1 - reset with one speed).
    keep: f32,
    change: f32,
    /// Ring of the last `lag + 2` frames (the one being filled and the one before it are distinct even without a lag).
    slots: Vec<Slot>,
    pushed: usize,
    emitted: usize,
    /// Running per-reference mean of z (hub removal), `col_scale * col[j]`: the frames
    /// with candidates decay every reference's at once through the scale.
    col: Vec<f32>,
    col_scale: f32,
    /// Dense z of the current row, and the previous frame's (full rows).
    z: Vec<f32>,
    prev_z: Vec<f32>,
    /// Candidates' (place, z), sorted by place: this frame's and the previous one's.
    cz: Vec<(u32, f32)>,
    prev_cz: Vec<(u32, f32)>,
    /// What the previous frame was: 0 none, 1 a row, 2 candidates.
    prev_kind: u8,
    /// This frame's evidence: (place, likelihood) of every place above the background.
    hits: Vec<(u32, f32)>,
    sorted: Vec<f32>,
    live: Vec<usize>,
    live_scores: Vec<f32>,
    found: Vec<(f32, usize)>,
    /// Scratch: mixed states, predicted states, backward messages.
    tmp: Vec<f32>,
    pred: Vec<f32>,
    beta: Vec<f32>,
    beta_next: Vec<f32>,
    ybuf: Vec<f32>,
    gamma: Vec<f64>,
    order: Vec<(u32, u32)>,
    evals: Vec<(usize, f64, f32)>,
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
        let slots = p.lag + 2;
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
        let slots = (0..slots)
            .map(|_| Slot {
                bg: vec![0.0; nv],
                speed_lik: vec![1.0; nv],
                moved: f32::NAN,
                weight: 1.0,
                l_bg: 1.0,
                l_off: 1.0,
                ..Slot::default()
            })
            .collect();
        SequenceMatcher {
            r,
            nv,
            top_k,
            drives: vec![0],
            links: Vec::new(),
            lo,
            fr,
            inv_n,
            keep,
            change,
            slots,
            pushed: 0,
            emitted: 0,
            col: vec![0.0; r],
            col_scale: 1.0,
            z: Vec::new(),
            prev_z: Vec::new(),
            cz: Vec::new(),
            prev_cz: Vec::new(),
            prev_kind: 0,
            hits: Vec::new(),
            sorted: Vec::new(),
            live: Vec::new(),
            live_scores: Vec::new(),
            found: Vec::new(),
            tmp: Vec::new(),
            pred: Vec::new(),
            beta: Vec::new(),
            beta_next: Vec::new(),
            ybuf: Vec::new(),
            gamma: Vec::new(),
            order: Vec::new(),
            evals: Vec::new(),
            top_buf: Vec::with_capacity(top_k.min(4096)),
            recent_off: Vec::with_capacity(p.settle),
            p,
        }
    }

    /// The matcher over a map of several drives: `starts` are the first rows of the
    /// drives after the first (sorted; others are ignored). The motion never crosses
    /// from one drive into the next, and answer windows stay inside a drive.
    pub fn with_drives(mut self, starts: &[usize]) -> SequenceMatcher {
        let mut d = vec![0];
        for &s in starts {
            if s > *d.last().unwrap() && s < self.r {
                d.push(s);
            }
        }
        self.drives = d;
        self
    }

    /// Links between drives: each `(end, twin)` says that the last row `end` of a drive
    /// shows the place of row `twin` of another drive, so that the motion carries on
    /// along that drive where the first one ends (a route stitched from two drives is
    /// followed across the seam). Others are ignored.
    pub fn with_links(mut self, links: &[(usize, usize)]) -> SequenceMatcher {
        self.links = links
            .iter()
            .copied()
            .filter(|&(e, t)| e < self.r && t < self.r && self.drive(e).1 == e && self.drive(t).0 != self.drive(e).0)
            .collect();
        self
    }

    /// Places the newest filtered belief supports (0 before the first frame).
    pub fn support(&self) -> usize {
        match self.pushed {
            0 => 0,
            n => self.slots[(n - 1) % self.slots.len()].places.len(),
        }
    }

    /// The parameters in use (after range forcing).
    pub fn params(&self) -> &SequenceParams {
        &self.p
    }

    /// The first and last row of the drive that holds `place`.
    fn drive(&self, place: usize) -> (usize, usize) {
        if self.drives.len() == 1 {
            return (0, self.r - 1);
        }
        let k = self.drives.partition_point(|&s| s <= place) - 1;
        let end = self.drives.get(k + 1).map_or(self.r, |&e| e) - 1;
        (self.drives[k], end)
    }

    /// Feeds the next query frame; appends to `out` the result that became final (frame
    /// `t - lag`), if any.
    pub fn push(&mut self, obs: Observation<'_>, out: &mut Vec<SequenceResult>) {
        self.push_with(obs, None, None, out)
    }

    /// [`push`](Self::push) with how many places the robot advanced since the previous
    /// frame, as its odometry measured it (None: unknown, the motion model alone).
    pub fn push_moved(&mut self, obs: Observation<'_>, advanced: Option<f32>, out: &mut Vec<SequenceResult>) {
        self.push_with(obs, advanced, None, out)
    }

    /// [`push_moved`](Self::push_moved) with a scorer for the places the belief holds:
    /// with candidates, the most probable supported places that are not among them are
    /// scored exactly, so that a true place the index missed keeps its evidence.
    pub fn push_with(
        &mut self,
        obs: Observation<'_>,
        advanced: Option<f32>,
        score: Option<Scorer<'_>>,
        out: &mut Vec<SequenceResult>,
    ) {
        let t = self.pushed;
        self.pushed += 1;
        if self.r == 0 {
            if t >= self.p.lag {
                out.push(self.empty_result(t - self.p.lag));
                self.emitted += 1;
            }
            return;
        }
        let slots = self.slots.len();
        let s = t % slots;
        let advanced = advanced.filter(|u| u.is_finite() && *u >= 0.0).map(|u| u.min(MAX_MOVE));
        let mut slot = std::mem::take(&mut self.slots[s]);
        slot.clear();
        slot.moved = advanced.unwrap_or(f32::NAN);
        // Prediction into the slot (its support: where the previous one moves to).
        let (pred_bg, pred_off) = if t == 0 {
            let a0 = 0.5 / (self.r as f32 * self.nv as f32);
            ([a0; MAX_SPEEDS], 0.5f32)
        } else {
            self.predict(&mut slot, (t - 1) % slots)
        };
        // The evidence, with the most probable supported places scored exactly.
        self.live.clear();
        if let (Observation::Candidates(c), Some(_)) = (obs, &score) {
            self.choose_live(&slot, c);
        }
        if let (false, Some(f)) = (self.live.is_empty(), score) {
            self.live_scores.clear();
            f(&self.live, &mut self.live_scores);
            self.live_scores.resize(self.live.len(), f32::NAN);
        } else {
            self.live.clear();
        }
        let (l_bg, l_off, w) = self.observe(obs);
        slot.l_bg = l_bg;
        slot.l_off = l_off;
        slot.weight = w;
        let stop = (-STOP_PENALTY * w).exp();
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
        for (v, f) in slot.speed_lik.iter_mut().enumerate() {
            let speed = self.p.speeds[v];
            *f = if speed == 0.0 { stop } else { 1.0 };
            // Tempered by the frame's novelty, as its image evidence is: a still frame (a
            // repeated image) is mostly no transition, so what the odometry says of this
            // step's speed barely applies.
            *f *= (odo(speed) / best).powf(w);
        }
        // The first frame has no transition: its states are the prior's.
        let mut speed_lik = [1f32; MAX_SPEEDS];
        if t > 0 {
            speed_lik[..self.nv].copy_from_slice(&slot.speed_lik);
        }
        self.update(&mut slot, &pred_bg, pred_off, &speed_lik[..self.nv], (t > 0).then(|| (t - 1) % slots));
        self.slots[s] = slot;
        // The frame before has moved on into this one: from now on only the smoothing
        // reads it, for which its frame's one-off candidates are background.
        if t > 0 && self.p.lag > 0 {
            let ps = (t - 1) % slots;
            let mut prev = std::mem::take(&mut self.slots[ps]);
            self.prune(&mut prev, COMPACT_SHARE, false);
            self.slots[ps] = prev;
        }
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
        let slots = self.slots.len();
        let mut bg = vec![1.0f32; self.nv];
        let mut bo = 1.0f32;
        self.beta.clear();
        self.beta.resize(self.slots[last % slots].places.len() * self.nv, 1.0);
        let mut k = last;
        loop {
            let res = self.posterior_result(k, &bg, bo);
            out.push(res);
            if k == first {
                break;
            }
            bo = self.back_through(k % slots, (k - 1) % slots, &mut bg, bo);
            k -= 1;
        }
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
        let slot = &self.slots[(self.pushed - 1) % self.slots.len()];
        let g: Vec<f64> = slot.a.chunks_exact(self.nv).map(|a| a.iter().map(|&x| x as f64).sum()).collect();
        let g_bg: f64 = slot.bg.iter().map(|&x| x as f64).sum();
        let mut evals = Vec::new();
        self.windows(&slot.places, &g, g_bg, &mut evals);
        let best = evals.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map_or((0, 0.0), |e| (e.0, e.2));
        Some(best)
    }

    fn empty_result(&self, frame: usize) -> SequenceResult {
        SequenceResult { frame, reference: 0, confidence: 0.0, top: Vec::new() }
    }

    /// How far speed state `v` moves into the frame of `slot`: integer places and the
    /// fraction of the mass that goes one further. Where the frame has odometry, every
    /// state moves by what it measured (SMART's idea: the motion model centred on the
    /// odometry, the split between two places and the image evidence absorbing its scale
    /// error and slip); the speed states still track it through their evidence, so that
    /// where the odometry stops the motion model carries on at the speed it last said.
    fn step(&self, moved: f32, v: usize) -> (usize, f32) {
        if moved.is_nan() {
            (self.lo[v], self.fr[v])
        } else {
            (moved.floor() as usize, moved - moved.floor())
        }
    }

    /// Where a move of `d` places (d = -1: one back) from `place` lands: past a drive's
    /// last row the motion carries on along a linked drive, or stays at the last row (the
    /// route ends, the robot doesn't vanish); a drive's first row keeps what steps back.
    fn dest(&self, place: usize, d: isize, drive: (usize, usize)) -> usize {
        if d < 0 {
            if place > drive.0 {
                place - 1
            } else {
                place
            }
        } else if place + d as usize <= drive.1 {
            place + d as usize
        } else if let Some(&(_, twin)) = self.links.iter().find(|l| l.0 == drive.1) {
            (twin + (place + d as usize - drive.1)).min(self.drive(twin).1)
        } else {
            drive.1
        }
    }

    /// The speed change of one place's states: `dst = M src` (keep, move to a
    /// neighbouring speed, reset to any).
    fn mix(&self, src: &[f32], dst: &mut [f32]) {
        let nv = self.nv;
        let reset = self.p.speed_reset / nv as f32 * src.iter().sum::<f32>();
        for v in 0..nv {
            let mut x = self.keep * src[v] + reset;
            if v > 0 {
                x += self.change * self.inv_n[v - 1] * src[v - 1];
            }
            if v + 1 < nv {
                x += self.change * self.inv_n[v + 1] * src[v + 1];
            }
            dst[v] = x;
        }
    }

    /// The transpose of [`mix`](Self::mix), scaled by `scale`, plus `add`.
    fn mix_t(&self, src: &[f32], dst: &mut [f32], scale: f32, add: f32) {
        let nv = self.nv;
        let reset = self.p.speed_reset / nv as f32 * src.iter().sum::<f32>();
        for v in 0..nv {
            let c = self.change * self.inv_n[v];
            let mut x = self.keep * src[v] + reset;
            if v > 0 {
                x += c * src[v - 1];
            }
            if v + 1 < nv {
                x += c * src[v + 1];
            }
            dst[v] = scale * x + add;
        }
    }

    /// The distinct moves (in places) a frame's transition makes, for the support.
    fn moves(&self, moved: f32) -> ([isize; 2 * MAX_SPEEDS + 2], usize) {
        let mut m = [0isize; 2 * MAX_SPEEDS + 2];
        let mut n = 0;
        let mut add = |d: isize| {
            if !m[..n].contains(&d) {
                m[n] = d;
                n += 1;
            }
        };
        add(0);
        if self.p.back > 0.0 {
            add(-1);
        }
        for v in 0..self.nv {
            let (lo, f) = self.step(moved, v);
            add(lo as isize);
            if f > 0.0 {
                add(lo as isize + 1);
            }
        }
        (m, n)
    }

    /// The transition into `slot` from slot `ps` (already filtered), without the still
    /// frame's blend (which needs the frame's evidence): the support where the previous
    /// one moves to, its predicted states in `self.pred`; returns the background's
    /// prediction per speed and the off-map mass.
    fn predict(&mut self, slot: &mut Slot, ps: usize) -> ([f32; MAX_SPEEDS], f32) {
        let (nv, r) = (self.nv, self.r);
        let prev = &self.slots[ps];
        let p = &self.p;
        let mut tmp_bg = [0f32; MAX_SPEEDS];
        self.mix(&prev.bg, &mut tmp_bg[..nv]);
        let n_prev = prev.places.len();
        let bg_sum: f64 = prev.bg.iter().map(|&x| x as f64).sum();
        let mass_on = sum_f64(&prev.a) + (r - n_prev) as f64 * bg_sum;
        let stay = 1.0 - p.jump - p.leave;
        let e =
            ((p.jump as f64 * mass_on + (1.0 - p.lost_stay as f64) * prev.off as f64) / r as f64 / nv as f64) as f32;
        let mut pred_bg = [0f32; MAX_SPEEDS];
        for v in 0..nv {
            pred_bg[v] = stay * tmp_bg[v] + e;
        }
        let off = (p.leave as f64 * mass_on + p.lost_stay as f64 * prev.off as f64) as f32;
        // The supported states' excess over the background, after the speed change.
        let mut tmp = std::mem::take(&mut self.tmp);
        tmp.clear();
        tmp.resize(n_prev * nv, 0.0);
        for (src, dst) in prev.a.chunks_exact(nv).zip(tmp.chunks_exact_mut(nv)) {
            self.mix(src, dst);
            for (d, &b) in dst.iter_mut().zip(&tmp_bg) {
                *d -= b;
            }
        }
        let (moves, nm) = self.moves(slot.moved);
        for &pl in &prev.places {
            let pl = pl as usize;
            let d = self.drive(pl);
            for &m in &moves[..nm] {
                slot.places.push(self.dest(pl, m, d) as u32);
            }
        }
        // Nearly sorted already (the previous support is, and its moves are short).
        slot.places.sort_unstable();
        slot.places.dedup();
        slot.sorted = slot.places.len();
        let mut pred = std::mem::take(&mut self.pred);
        pred.clear();
        for _ in 0..slot.places.len() {
            pred.extend_from_slice(&pred_bg[..nv]);
        }
        let back = p.back;
        let mut cs = [(0usize, 0f32, 0f32, 0f32); MAX_SPEEDS];
        for (v, c) in cs[..nv].iter_mut().enumerate() {
            let (lo, f) = self.step(slot.moved, v);
            *c = (lo, stay * (1.0 - back) * (1.0 - f), stay * (1.0 - back) * f, stay * back);
        }
        // Destinations found by walking the sorted support alongside the sorted previous
        // one (a clamped or linked move by a search).
        let places = &slot.places;
        let find = |from: &mut usize, q: usize, natural: bool| -> usize {
            if natural {
                while (places[*from] as usize) < q {
                    *from += 1;
                }
                *from
            } else {
                places.binary_search(&(q as u32)).unwrap_or(0)
            }
        };
        let mut kb = 0usize;
        for (i, &pl) in prev.places.iter().enumerate() {
            let pl = pl as usize;
            let d = self.drive(pl);
            let base = if pl > d.0 { pl - 1 } else { pl };
            while (places[kb] as usize) < base {
                kb += 1;
            }
            for v in 0..nv {
                let x = tmp[i * nv + v];
                if x == 0.0 {
                    continue;
                }
                let (lo, c0, c1, cb) = cs[v];
                let mut k = kb;
                if back > 0.0 {
                    let q = self.dest(pl, -1, d);
                    pred[find(&mut k, q, true) * nv + v] += cb * x;
                }
                let q = self.dest(pl, lo as isize, d);
                pred[find(&mut k, q, pl + lo <= d.1) * nv + v] += c0 * x;
                if c1 > 0.0 {
                    let q = self.dest(pl, lo as isize + 1, d);
                    pred[find(&mut k, q, pl + lo < d.1) * nv + v] += c1 * x;
                }
            }
        }
        self.tmp = tmp;
        self.pred = pred;
        (pred_bg, off)
    }

    /// The supported places to score exactly: the most probable (by predicted mass)
    /// that are not among the candidates.
    fn choose_live(&mut self, slot: &Slot, cands: &[(usize, f32)]) {
        let nv = self.nv;
        let mut best = 0f32;
        let masses = self.pred.chunks_exact(nv).map(|a| a.iter().sum::<f32>());
        for m in masses.clone() {
            best = best.max(m);
        }
        let thr = best * LIVE_SHARE;
        self.order.clear();
        self.order.extend(cands.iter().filter(|c| c.0 < self.r).map(|c| (c.0 as u32, 0)));
        self.order.sort_unstable();
        let mut found: Vec<(f32, usize)> = Vec::new();
        std::mem::swap(&mut found, &mut self.found);
        found.clear();
        for (m, &pl) in masses.zip(&slot.places) {
            if m >= thr && m > 0.0 && self.order.binary_search(&(pl, 0)).is_err() {
                found.push((m, pl as usize));
            }
        }
        if found.len() > LIVE_MAX {
            found.select_nth_unstable_by(LIVE_MAX - 1, |a, b| b.0.total_cmp(&a.0));
            found.truncate(LIVE_MAX);
        }
        self.live.clear();
        self.live.extend(found.iter().map(|f| f.1));
        self.live.sort_unstable();
        self.found = found;
    }

    /// Completes the slot: the candidates that are not supported join, the still frame's
    /// blend, the evidence, pruning to the support and normalisation.
    fn update(
        &mut self,
        slot: &mut Slot,
        pred_bg: &[f32; MAX_SPEEDS],
        pred_off: f32,
        speed_lik: &[f32],
        prev: Option<usize>,
    ) {
        let (nv, r) = (self.nv, self.r);
        let mut pred = std::mem::take(&mut self.pred);
        if prev.is_none() {
            pred.clear();
        }
        slot.lik.clear();
        slot.lik.resize(slot.places.len(), slot.l_bg);
        // Candidates that are not where the belief moves join with the background's
        // prediction (a place appears once among the hits).
        for &(h, l) in &self.hits {
            match slot.places[..slot.sorted].binary_search(&h) {
                Ok(i) => slot.lik[i] = l,
                Err(_) => {
                    slot.places.push(h);
                    slot.lik.push(l);
                    pred.extend_from_slice(&pred_bg[..nv]);
                }
            }
        }
        let w = slot.weight;
        let mut pbg = *pred_bg;
        let mut poff = pred_off;
        if let (Some(ps), true) = (prev, w < 1.0) {
            // A still frame is mostly "no transition": the previous belief carries over.
            let pv = &self.slots[ps];
            for (i, &pl) in slot.places.iter().enumerate() {
                let src = pv.idx(pl as usize).map_or(&pv.bg[..], |k| &pv.a[k * nv..(k + 1) * nv]);
                for (q, &x) in pred[i * nv..(i + 1) * nv].iter_mut().zip(src) {
                    *q = w * *q + (1.0 - w) * x;
                }
            }
            for (b, &x) in pbg.iter_mut().zip(&pv.bg) {
                *b = w * *b + (1.0 - w) * x;
            }
            poff = w * poff + (1.0 - w) * pv.off;
        }
        slot.a.clear();
        for (i, q) in pred.chunks_exact(nv).enumerate() {
            let l = slot.lik[i];
            slot.a.extend(q.iter().zip(speed_lik).map(|(&x, &f)| x * l * f));
        }
        for v in 0..nv {
            slot.bg[v] = pbg[v] * slot.l_bg * speed_lik[v];
        }
        slot.off = poff * slot.l_off;
        self.pred = pred;
        self.prune(slot, PRUNE_SHARE, true);
        // Normalise to total mass 1 (restarting from the prior if it ever degenerates).
        let bg_sum: f64 = slot.bg.iter().map(|&x| x as f64).sum();
        let total = sum_f64(&slot.a) + (r - slot.places.len()) as f64 * bg_sum + slot.off as f64;
        if total.is_finite() && total > 1e-300 {
            let inv = (1.0 / total) as f32;
            slot.a.iter_mut().for_each(|x| *x *= inv);
            slot.bg.iter_mut().for_each(|x| *x = (*x as f64 / total) as f32);
            slot.off = (slot.off as f64 / total) as f32;
        } else {
            slot.clear();
            let u = 0.5 / (r as f64 * nv as f64);
            slot.bg.iter_mut().for_each(|x| *x = u as f32);
            slot.off = 0.5;
        }
    }

    /// Drops the places that hold too little over the background (see [`PRUNE_SHARE`];
    /// with `keep_hits`, the frame's candidates stay whatever they hold) and sorts the
    /// support by place.
    fn prune(&mut self, slot: &mut Slot, share: f64, keep_hits: bool) {
        let nv = self.nv;
        self.order.clear();
        // (excess over the background, index) of the places that are not candidates.
        let mut small = std::mem::take(&mut self.found);
        small.clear();
        let mut total = 0f64;
        for (i, a) in slot.a.chunks_exact(nv).enumerate() {
            let e: f32 = a.iter().zip(&slot.bg).map(|(&x, &b)| (x - b).max(0.0)).sum();
            total += e as f64;
            if keep_hits && slot.lik[i] > slot.l_bg {
                self.order.push((i as u32, 0));
            } else {
                small.push((e, i));
            }
        }
        small.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        let budget = share * total;
        let mut dropped = 0f64;
        let mut first = 0;
        while first < small.len() && dropped + small[first].0 as f64 <= budget {
            dropped += small[first].0 as f64;
            first += 1;
        }
        self.order.extend(small[first..].iter().map(|&(_, i)| (i as u32, 0)));
        if self.order.len() > BEAM {
            small.clear();
            for &(i, _) in &self.order {
                let a = &slot.a[i as usize * nv..(i as usize + 1) * nv];
                small.push((a.iter().zip(&slot.bg).map(|(&x, &b)| (x - b).max(0.0)).sum(), i as usize));
            }
            small.select_nth_unstable_by(BEAM - 1, |a, b| b.0.total_cmp(&a.0));
            self.order.clear();
            self.order.extend(small[..BEAM].iter().map(|&(_, i)| (i as u32, 0)));
        }
        self.found = small;
        for o in self.order.iter_mut() {
            o.1 = slot.places[o.0 as usize];
        }
        self.order.sort_unstable_by_key(|o| o.1);
        let mut a = std::mem::take(&mut self.tmp);
        a.clear();
        let mut lik = std::mem::take(&mut self.ybuf);
        lik.clear();
        slot.places.clear();
        for &(i, pl) in &self.order {
            let i = i as usize;
            a.extend_from_slice(&slot.a[i * nv..(i + 1) * nv]);
            lik.push(slot.lik[i]);
            slot.places.push(pl);
        }
        slot.sorted = slot.places.len();
        std::mem::swap(&mut slot.a, &mut a);
        std::mem::swap(&mut slot.lik, &mut lik);
        self.tmp = a;
        self.ybuf = lik;
    }

    /// This frame's evidence into `self.hits` (every place whose likelihood differs from
    /// the background's); returns (background likelihood, off-map likelihood, novelty
    /// weight), all relative to the largest.
    fn observe(&mut self, obs: Observation<'_>) -> (f32, f32, f32) {
        self.hits.clear();
        match obs {
            Observation::Row(row) => self.observe_row(row),
            Observation::Candidates(c) => self.observe_candidates(c),
        }
        .unwrap_or((1.0, 1.0, 1.0))
    }

    fn observe_row(&mut self, row: &[f32]) -> Option<(f32, f32, f32)> {
        let r = self.r;
        self.z.resize(r, 0.0);
        if !self.z_from_row(row) {
            // Time passes (the filter still moves) but the frame says nothing.
            return None;
        }
        let p = &self.p;
        let mut w = 1.0f32;
        if p.still > 0.0 && self.prev_kind == 1 {
            let (mut zz, mut pp, mut zp) = (0.0f64, 0.0f64, 0.0f64);
            for (&a, &b) in self.z.iter().zip(&self.prev_z) {
                zz += a as f64 * a as f64;
                pp += b as f64 * b as f64;
                zp += a as f64 * b as f64;
            }
            w = novelty(zz, pp, zp, p.still);
        }
        std::mem::swap(&mut self.z, &mut self.prev_z);
        self.z.resize(r, 0.0);
        self.prev_kind = 1;
        // prev_z now holds this frame's z; z is scratch for the log-likelihoods.
        let rate = w * p.column_rate;
        let bw = w * p.beta;
        let scale = self.col_scale;
        let mut mx = 0.0f32;
        for ((ll, &z), c) in self.z.iter_mut().zip(&self.prev_z).zip(self.col.iter_mut()) {
            let cv = scale * *c;
            let zc = (z - cv).clamp(p.z_min, p.z_max);
            let zc = if zc.is_nan() { p.z_min } else { zc };
            *c = (cv + rate * (z - cv)) / scale;
            *ll = if zc > p.z_min { bw * (zc - p.z0) } else { f32::NEG_INFINITY };
            mx = mx.max(*ll);
        }
        let ll_bg = bw * (p.z_min - p.z0);
        mx = mx.max(ll_bg);
        for (j, &ll) in self.z.iter().enumerate() {
            if ll > ll_bg {
                self.hits.push((j as u32, (ll - mx).exp()));
            }
        }
        Some(((ll_bg - mx).exp(), (-mx).exp(), w))
    }

    fn observe_candidates(&mut self, cands: &[(usize, f32)]) -> Option<(f32, f32, f32)> {
        let (m, sd) = self.qq_fit(cands)?;
        let r = self.r;
        self.cz.clear();
        self.cz.extend(
            cands
                .iter()
                .filter(|(j, s)| *j < r && s.is_finite())
                .map(|&(j, s)| (j as u32, ((s as f64 - m) / sd) as f32)),
        );
        // One entry per place, its best.
        self.cz.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(b.1.total_cmp(&a.1)));
        self.cz.dedup_by_key(|c| c.0);
        let p = &self.p;
        let mut w = 1.0f32;
        if p.still > 0.0 && self.prev_kind == 2 {
            let zz: f64 = self.cz.iter().map(|c| c.1 as f64 * c.1 as f64).sum();
            let pp: f64 = self.prev_cz.iter().map(|c| c.1 as f64 * c.1 as f64).sum();
            let (mut zp, mut k) = (0.0f64, 0usize);
            for c in &self.cz {
                while k < self.prev_cz.len() && self.prev_cz[k].0 < c.0 {
                    k += 1;
                }
                if k < self.prev_cz.len() && self.prev_cz[k].0 == c.0 {
                    zp += c.1 as f64 * self.prev_cz[k].1 as f64;
                }
            }
            w = novelty(zz, pp, zp, p.still);
        }
        let rate = w * p.column_rate;
        let bw = w * p.beta;
        // Every reference's running mean decays towards its z of 0 at once.
        if self.col_scale < 1e-20 {
            let s = self.col_scale;
            self.col.iter_mut().for_each(|c| *c *= s);
            self.col_scale = 1.0;
        }
        let old = self.col_scale;
        let new = old * (1.0 - rate);
        self.col_scale = new;
        // Non-candidates have z = 0 (their running mean is at least 0 in practice).
        let ll_bg = bw * (0f32.clamp(p.z_min, p.z_max) - p.z0);
        let mut mx = 0f32.max(ll_bg);
        let live = self.live.iter().zip(&self.live_scores).filter(|(_, s)| s.is_finite());
        let live = live.map(|(&j, &s)| (j as u32, ((s as f64 - m) / sd) as f32));
        for (j, z) in self.cz.iter().copied().chain(live) {
            let c = &mut self.col[j as usize];
            let cv = old * *c;
            let zc = (z - cv).clamp(p.z_min, p.z_max);
            let zc = if zc.is_nan() { p.z_min } else { zc };
            *c = (cv + rate * (z - cv)) / new.max(f32::MIN_POSITIVE);
            let ll = bw * (zc - p.z0);
            mx = mx.max(ll);
            self.hits.push((j, ll));
        }
        self.hits.retain(|h| h.1 != ll_bg);
        for h in self.hits.iter_mut() {
            h.1 = (h.1 - mx).exp();
        }
        std::mem::swap(&mut self.cz, &mut self.prev_cz);
        self.prev_kind = 2;
        Some(((ll_bg - mx).exp(), (-mx).exp(), w))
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

    /// The row's mean and spread from sparse candidates: a least-squares fit of the
    /// candidates' order statistics to normal quantiles (the top quarter is left out, it
    /// may hold the match); None when they carry no information.
    fn qq_fit(&mut self, cands: &[(usize, f32)]) -> Option<(f64, f64)> {
        let r = self.r;
        self.sorted.clear();
        self.sorted.extend(cands.iter().filter(|(j, s)| *j < r && s.is_finite()).map(|&(_, s)| s));
        let k = self.sorted.len();
        if k == 0 {
            return None;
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
        (m.is_finite() && sd.is_finite()).then_some((m, sd))
    }

    /// Replaces the backward message `self.beta` (on slot `sk`'s support, `bg` elsewhere)
    /// by the one at the frame before (slot `sk1`); returns its off-map entry.
    fn back_through(&mut self, sk: usize, sk1: usize, bg: &mut [f32], bo: f32) -> f32 {
        let (nv, r, p) = (self.nv, self.r, &self.p);
        let slot = &self.slots[sk];
        let prev = &self.slots[sk1];
        let mut y = std::mem::take(&mut self.ybuf);
        y.clear();
        for (i, b) in self.beta.chunks_exact(nv).enumerate() {
            let l = slot.lik[i];
            y.extend(b.iter().zip(&slot.speed_lik).map(|(&x, &f)| x * l * f));
        }
        let mut y_bg = [0f32; MAX_SPEEDS];
        for v in 0..nv {
            y_bg[v] = bg[v] * slot.l_bg * slot.speed_lik[v];
        }
        let yo = bo * slot.l_off;
        let y_bg_sum: f64 = y_bg[..nv].iter().map(|&x| x as f64).sum();
        let ym = ((sum_f64(&y) + (r - slot.places.len()) as f64 * y_bg_sum) / (r as f64 * nv as f64)) as f32;
        let stay = 1.0 - p.jump - p.leave;
        let add = p.jump * ym + p.leave * yo;
        let w = slot.weight;
        let back = p.back;
        let mut next = std::mem::take(&mut self.beta_next);
        next.clear();
        next.resize(prev.places.len() * nv, 0.0);
        let mut t = [0f32; MAX_SPEEDS];
        // Each place's destinations are looked up by walking the sorted support (the
        // previous frame's places are sorted too, so the walk only moves forward): the
        // per-reference index of a large map is touched only where a move is clamped or
        // crosses a link.
        let (moves, nm) = self.moves(slot.moved);
        let mut order = [0usize; 2 * MAX_SPEEDS + 2];
        for (k, o) in order[..nm].iter_mut().enumerate() {
            *o = k;
        }
        order[..nm].sort_unstable_by_key(|&k| moves[k]);
        let which = |d: isize| moves[..nm].iter().position(|&m| m == d).unwrap_or(0);
        // Per speed: the moves its mass takes and their shares.
        let mut im = [(0usize, 0usize, 0usize); MAX_SPEEDS];
        let mut cs = [(0f32, 0f32, 0f32); MAX_SPEEDS];
        for v in 0..nv {
            let (lo, f) = self.step(slot.moved, v);
            im[v] = (which(lo as isize), if f > 0.0 { which(lo as isize + 1) } else { 0 }, which(-1));
            cs[v] = ((1.0 - back) * (1.0 - f), (1.0 - back) * f, back);
        }
        let own = which(0);
        let places = &slot.places;
        let n = places.len();
        let mut ix = [0u32; 2 * MAX_SPEEDS + 2];
        let mut kb = 0usize;
        for (i, &pl) in prev.places.iter().enumerate() {
            let pl = pl as usize;
            let d = self.drive(pl);
            let base = if pl > d.0 { pl - 1 } else { pl };
            while kb < n && (places[kb] as usize) < base {
                kb += 1;
            }
            let mut k = kb;
            for &m in &order[..nm] {
                let mv = moves[m];
                let q = self.dest(pl, mv, d);
                ix[m] = if mv < 0 || pl + mv as usize <= d.1 {
                    while k < n && (places[k] as usize) < q {
                        k += 1;
                    }
                    if k < n && places[k] as usize == q {
                        k as u32 + 1
                    } else {
                        0
                    }
                } else {
                    slot.idx(q).map_or(0, |i| i as u32 + 1)
                };
            }
            let at = |m: usize, v: usize| match ix[m] {
                0 => y_bg[v],
                k => y[(k as usize - 1) * nv + v],
            };
            for (v, tv) in t[..nv].iter_mut().enumerate() {
                let ((m0, m1, mb), (c0, c1, cb)) = (im[v], cs[v]);
                *tv = c0 * at(m0, v) + c1 * at(m1, v) + cb * at(mb, v);
            }
            let dst = &mut next[i * nv..(i + 1) * nv];
            self.mix_t(&t[..nv], dst, stay, add);
            if w < 1.0 {
                // A still frame is mostly "no transition": the message passes through.
                for (v, d) in dst.iter_mut().enumerate() {
                    *d = w * *d + (1.0 - w) * at(own, v);
                }
            }
        }
        let mut b_bg = [0f32; MAX_SPEEDS];
        self.mix_t(&y_bg[..nv], &mut b_bg[..nv], stay, add);
        let mut nbo = p.lost_stay * yo + (1.0 - p.lost_stay) * ym;
        if w < 1.0 {
            for v in 0..nv {
                b_bg[v] = w * b_bg[v] + (1.0 - w) * y_bg[v];
            }
            nbo = w * nbo + (1.0 - w) * yo;
        }
        // Rescale (messages only matter up to a constant) to stay inside f32's range.
        let mx = next.iter().chain(&b_bg[..nv]).fold(nbo, |m, &x| m.max(x));
        if mx.is_finite() && mx > 0.0 {
            let inv = 1.0 / mx;
            next.iter_mut().for_each(|x| *x *= inv);
            b_bg[..nv].iter_mut().for_each(|x| *x *= inv);
            nbo *= inv;
        } else {
            next.iter_mut().for_each(|x| *x = 1.0);
            b_bg[..nv].iter_mut().for_each(|x| *x = 1.0);
            nbo = 1.0;
        }
        bg[..nv].copy_from_slice(&b_bg[..nv]);
        self.beta_next = std::mem::replace(&mut self.beta, next);
        self.ybuf = y;
        nbo
    }

    /// The smoothed result of `frame` given frames up to `newest` (at most `lag` later).
    fn smoothed(&mut self, frame: usize, newest: usize) -> SequenceResult {
        let slots = self.slots.len();
        let mut bg = [1.0f32; MAX_SPEEDS];
        let mut bo = 1.0f32;
        self.beta.clear();
        self.beta.resize(self.slots[newest % slots].places.len() * self.nv, 1.0);
        let mut k = newest;
        while k > frame {
            bo = self.back_through(k % slots, (k - 1) % slots, &mut bg, bo);
            k -= 1;
        }
        self.posterior_result(frame, &bg, bo)
    }

    /// Decision from `alpha(frame) * beta`: the answer, its confidence and the top list.
    fn posterior_result(&mut self, frame: usize, bg_beta: &[f32], bo: f32) -> SequenceResult {
        let (nv, r) = (self.nv, self.r);
        let slot = &self.slots[frame % self.slots.len()];
        let mut g = std::mem::take(&mut self.gamma);
        g.clear();
        g.extend(
            slot.a
                .chunks_exact(nv)
                .zip(self.beta.chunks_exact(nv))
                .map(|(a, b)| a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum::<f64>()),
        );
        let g_bg: f64 = slot.bg.iter().zip(bg_beta).map(|(&x, &y)| x as f64 * y as f64).sum();
        let off = slot.off as f64 * bo as f64;
        let total = g.iter().sum::<f64>() + (r - slot.places.len()) as f64 * g_bg + off;
        let (off_share, inv) =
            if total.is_finite() && total > 0.0 { ((off / total) as f32, 1.0 / total) } else { (1.0, 0.0) };
        let mut g_bg = g_bg * inv;
        if inv == 0.0 {
            g.iter_mut().for_each(|x| *x = 1.0 / r as f64);
            g_bg = 1.0 / r as f64;
        } else {
            g.iter_mut().for_each(|x| *x *= inv);
        }
        let mut evals = std::mem::take(&mut self.evals);
        self.windows(&slot.places, &g, g_bg, &mut evals);
        self.gamma = g;
        let mut best = 0usize;
        for (k, e) in evals.iter().enumerate() {
            if e.1 > evals[best].1 {
                best = k;
            }
        }
        let w = self.p.window;
        let mut top = std::mem::take(&mut self.top_buf);
        top.clear();
        if self.top_k > 0 {
            let multi = self.drives.len() > 1;
            let same = |a: usize, b: usize| !multi || self.drive(a).0 == self.drive(b).0;
            for (k, &(j, x, _)) in evals.iter().enumerate() {
                if top.len() == self.top_k && x <= top[top.len() - 1].1 {
                    continue;
                }
                // A local maximum: above every window within w on the left, not below any
                // on the right, so that two reported places are always more than w apart.
                let left = evals[..k].iter().rev().take_while(|e| e.0 + w >= j).all(|e| e.1 < x || !same(e.0, j));
                let right = evals[k + 1..].iter().take_while(|e| e.0 <= j + w).all(|e| e.1 <= x || !same(e.0, j));
                if left && right {
                    let pos = top.iter().position(|&(_, y)| x > y).unwrap_or(top.len());
                    if pos < self.top_k {
                        if top.len() == self.top_k {
                            top.pop();
                        }
                        top.insert(pos, (k, x));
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
        let mut list = Vec::with_capacity(self.top_k);
        list.extend(top.iter().map(|&(k, _)| (evals[k].0, (evals[k].2 * trust).clamp(0.0, 1.0))));
        // Fewer maxima than asked (a belief held on a few places): the list goes on with
        // places of the background, the first ones more than a window from everything
        // listed, as the full belief's flat stretches would give them.
        let mut j = 0usize;
        while list.len() < self.top_k && j < r {
            let near = evals.partition_point(|e| e.0 + w < j);
            if let Some(e) = evals.get(near).filter(|e| e.0 <= j + w) {
                j = e.0 + w + 1;
                continue;
            }
            let d = self.drive(j);
            let count = (j + w).min(d.1) - j.saturating_sub(w).max(d.0) + 1;
            list.push((j, ((g_bg * count as f64) as f32 * trust).clamp(0.0, 1.0)));
            j += 2 * w + 1;
        }
        let (reference, confidence) = evals.get(best).map_or((0, 0.0), |e| (e.0, (e.2 * trust).clamp(0.0, 1.0)));
        self.top_buf = top;
        self.evals = evals;
        SequenceResult { frame, reference, confidence, top: list }
    }

    /// The windowed mass (the sum over `+-window` places of the same drive) at every place
    /// within a window of the support, in place order: `(place, ranking key, mass)`, the
    /// key adding a small share of the place's own mass, so that a posterior narrower
    /// than the window is answered at its centre. `g` is the supported places' mass,
    /// `g_bg` every other place's.
    fn windows(&self, places: &[u32], g: &[f64], g_bg: f64, evals: &mut Vec<(usize, f64, f32)>) {
        evals.clear();
        let w = self.p.window;
        let n = places.len();
        let (mut lo, mut hi, mut own_i) = (0usize, 0usize, 0usize);
        let mut excess = 0f64;
        let mut next = 0usize;
        for k in 0..n.max(1) {
            let (centre, d) =
                if n == 0 { (0, self.drive(0)) } else { (places[k] as usize, self.drive(places[k] as usize)) };
            let from = centre.saturating_sub(w).max(d.0).max(next);
            let to = (centre + w).min(d.1);
            for j in from..=to {
                let (ws, we) = (j.saturating_sub(w).max(d.0), (j + w).min(d.1));
                while hi < n && places[hi] as usize <= we {
                    excess += g[hi] - g_bg;
                    hi += 1;
                }
                while lo < hi && (places[lo] as usize) < ws {
                    excess -= g[lo] - g_bg;
                    lo += 1;
                }
                while own_i < n && (places[own_i] as usize) < j {
                    own_i += 1;
                }
                let own = if own_i < n && places[own_i] as usize == j { g[own_i] } else { g_bg };
                let win = (g_bg * (we - ws + 1) as f64 + excess).max(0.0);
                evals.push((j, win + CENTRE_SHARE * own, win.min(1.0) as f32));
            }
            next = next.max(to + 1);
        }
    }
}

/// The novelty weight of a row from its correlation with the previous one: rows more
/// alike than `still` are "still" (`(1 - corr) / (1 - still)`, 0 = no update).
fn novelty(zz: f64, pp: f64, zp: f64, still: f32) -> f32 {
    let den = (zz * pp).sqrt();
    let rho = if den > 0.0 { zp / den } else { 0.0 };
    (((1.0 - rho) / (1.0 - still as f64)).clamp(0.0, 1.0)) as f32
}

mod motion;
mod params;
mod stage;

use motion::*;
pub use params::{SequenceParams, MAX_LAG, MAX_SPEEDS};

pub use stage::SequenceStage;

#[cfg(test)]
mod tests;
