//! Drive variants for evaluation: from two aligned traverses (image folders whose
//! i-th frames show the same place, like Nordland's seasons), deterministic variants
//! of the query drive that real robots produce: speed changes and stops, another frame
//! rate, detours through places the map does not hold, and a drive that starts
//! mid-route and jumps. Each variant is a query folder, a reference folder (the
//! original one, or a copy with stretches left out) and a ground-truth CSV, so camal
//! (and its sequence stage) can be judged on data it was not tuned on.
//!
//! `cargo run --release --example drive_variants` writes them; the tests use them.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::source::ImageFolder;

/// A kind of variant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    /// The query as it is.
    Aligned,
    /// Speed a random walk between 0.4 and 2.5 reference frames per query frame,
    /// with stops of 5 to 30 frames.
    Speed,
    /// The query at this many query frames per reference frame (0.5: half the frame
    /// rate, every other frame; 2: double, each frame twice).
    FrameRate(f64),
    /// Three or four stretches of 40 to 80 frames left out of the reference: the query
    /// drives through places the map does not hold, then rejoins the route.
    Detours,
    /// The query is three stretches of the route in shuffled order: it starts
    /// mid-route and jumps twice.
    Jumps,
}

impl Kind {
    /// Query frames per reference frame of drive time: the query's frame rate relative to
    /// the reference's (the robot drives at the reference's speed on average).
    pub fn frame_rate(self) -> f64 {
        match self {
            Kind::FrameRate(r) => r,
            _ => 1.0,
        }
    }

    /// Every kind the evaluation runs, with names for folders and reports.
    pub fn all() -> Vec<(&'static str, Kind)> {
        vec![
            ("aligned", Kind::Aligned),
            ("speed", Kind::Speed),
            ("half-rate", Kind::FrameRate(0.5)),
            ("double-rate", Kind::FrameRate(2.0)),
            ("detours", Kind::Detours),
            ("jumps", Kind::Jumps),
        ]
    }
}

/// A variant: which original frames make the query, which make the reference, and the
/// ground truth in the variant's own indices.
#[derive(Debug, Clone, PartialEq)]
pub struct Variant {
    /// The kind it was made as.
    pub kind: Kind,
    /// For each query frame, the original query frame it shows.
    pub query: Vec<usize>,
    /// For each reference frame, the original reference frame (all of them unless
    /// stretches were left out).
    pub reference: Vec<usize>,
    /// For each query frame, the correct reference indices (empty: not in the map).
    pub ground_truth: Vec<Vec<usize>>,
}

impl Variant {
    /// Makes a variant of aligned traverses of `frames` frames; a query frame is
    /// correct for the references within `tolerance` frames of its place.
    pub fn make(kind: Kind, frames: usize, tolerance: usize, seed: u64) -> Variant {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let last = frames.saturating_sub(1);
        let all: Vec<usize> = (0..frames).collect();
        let (query, reference) = match kind {
            Kind::Aligned => (all.clone(), all),
            Kind::Speed => (speed_walk(&mut rng, last), all),
            Kind::FrameRate(r) => {
                let n = ((frames as f64) * r).floor() as usize;
                ((0..n).map(|k| ((k as f64 / r) as usize).min(last)).collect(), all)
            }
            Kind::Detours => {
                let mut keep = vec![true; frames];
                let stretches = rng.random_range(3..=4);
                let span = frames / stretches;
                for s in 0..stretches {
                    // One stretch in each part of the route, away from its ends.
                    let len = rng.random_range(40..=80).min(span / 2);
                    let lo = s * span + span / 8;
                    let start = rng.random_range(lo..=(lo + span / 2).min(frames.saturating_sub(len)));
                    keep[start..start + len].iter_mut().for_each(|k| *k = false);
                }
                (all, (0..frames).filter(|&i| keep[i]).collect())
            }
            Kind::Jumps => {
                let len = frames / 4;
                let mut starts: Vec<usize> =
                    (0..3).map(|i| i * frames / 3 + rng.random_range(0..frames / 12)).collect();
                // Shuffled, and never in route order.
                starts.rotate_left(rng.random_range(1..3));
                (starts.iter().flat_map(|&s| s..(s + len).min(frames)).collect(), all)
            }
        };
        let mut position = vec![None; frames];
        for (j, &r) in reference.iter().enumerate() {
            position[r] = Some(j);
        }
        let ground_truth = query
            .iter()
            .map(|&q| (q.saturating_sub(tolerance)..=(q + tolerance).min(last)).filter_map(|r| position[r]).collect())
            .collect();
        Variant { kind, query, reference, ground_truth }
    }

    /// Writes the variant of the traverses in `reference` and `query` (image folders)
    /// to `out`: `query/` (copies of the frames, in drive order), `reference/` (only
    /// when stretches were left out; else the original folder is the reference) and
    /// `ground_truth.csv`. Returns the reference folder to use.
    pub fn write(&self, reference: &Path, query: &Path, out: &Path) -> Result<PathBuf> {
        let refs = ImageFolder::open(reference)?;
        let queries = ImageFolder::open(query)?;
        let needed = self.query.iter().chain(&self.reference).max().copied().unwrap_or(0);
        if refs.len().min(queries.len()) <= needed {
            return Err(Error::Input {
                path: query.to_path_buf(),
                reason: format!(
                    "the variant needs {} aligned frames, the folders have {} and {}",
                    needed + 1,
                    refs.len(),
                    queries.len()
                ),
            });
        }
        let copy = |files: &[PathBuf], picks: &[usize], dir: &Path, stem: &str| -> Result<()> {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            for (k, &i) in picks.iter().enumerate() {
                let src = &files[i];
                let ext = src.extension().and_then(|e| e.to_str()).unwrap_or("png");
                let dst = dir.join(format!("{stem}-{k:05}.{ext}"));
                std::fs::copy(src, &dst).map_err(|e| Error::io(&dst, e))?;
            }
            Ok(())
        };
        copy(&queries.files, &self.query, &out.join("query"), "q")?;
        let reference_dir = if self.reference.len() == refs.len() {
            reference.to_path_buf()
        } else {
            copy(&refs.files, &self.reference, &out.join("reference"), "r")?;
            out.join("reference")
        };
        let mut csv = String::from("query_index,reference_indices\n");
        for (k, g) in self.ground_truth.iter().enumerate() {
            let list: Vec<String> = g.iter().map(|r| r.to_string()).collect();
            csv += &format!("{k},{}\n", list.join(";"));
        }
        let gt = out.join("ground_truth.csv");
        std::fs::write(&gt, csv).map_err(|e| Error::io(&gt, e))?;
        self.write_positions(out, refs.len().max(queries.len()))?;
        Ok(reference_dir)
    }

    /// Writes `reference_positions.csv` and `query_positions.csv` (`frame,x,y`, metres):
    /// the frames' true positions (see [`Variant::true_positions`]) with [`GNSS_SIGMA_M`]
    /// of seeded noise per axis and traverse, so the variant can be evaluated from
    /// positions (`radius_m`) as a real drive pair is; `query_odometry.csv` (`frame,x,y`):
    /// the query's wheel odometry, the true displacement between frames over-read by
    /// [`ODOMETRY_SCALE`] and turned by a heading drift of [`ODOMETRY_DRIFT`] radians a
    /// frame, in its own frame; and `route.csv` (`traverse,frame,place,t_s,x,y`): the
    /// original frame each shows, its true position and its time, from which `tools/variant_logs.py` writes the
    /// variant as a pair of MCAP logs with GNSS and odometry.
    pub fn write_positions(&self, out: &Path, frames: usize) -> Result<()> {
        let (reference, query) = self.true_positions(frames);
        let mut rng = ChaCha8Rng::seed_from_u64(0x9e37_79b9);
        for (name, places) in [("reference_positions.csv", &reference), ("query_positions.csv", &query)] {
            let mut csv = String::from("frame,x,y\n");
            for (k, &(x, y)) in places.iter().enumerate() {
                let (nx, ny) = gaussian_pair(&mut rng);
                csv += &format!("{k},{:.3},{:.3}\n", x + GNSS_SIGMA_M * nx, y + GNSS_SIGMA_M * ny);
            }
            let path = out.join(name);
            std::fs::write(&path, csv).map_err(|e| Error::io(&path, e))?;
        }
        let (mut x, mut y, mut prev) = (0.0f64, 0.0f64, None);
        let mut csv = String::from("frame,x,y\n");
        for (k, &at) in query.iter().enumerate() {
            if let Some((px, py)) = prev {
                let (dx, dy): (f64, f64) = (at.0 - px, at.1 - py);
                let heading = dy.atan2(dx) + ODOMETRY_DRIFT * k as f64;
                let d = ODOMETRY_SCALE * dx.hypot(dy);
                x += d * heading.cos();
                y += d * heading.sin();
            }
            prev = Some(at);
            csv += &format!("{k},{x:.3},{y:.3}\n");
        }
        let path = out.join("query_odometry.csv");
        std::fs::write(&path, csv).map_err(|e| Error::io(&path, e))?;
        let query_rate = FRAME_RATE_HZ * self.kind.frame_rate();
        let mut csv = String::from("traverse,frame,place,t_s,x,y\n");
        for (traverse, picks, places, rate) in
            [("reference", &self.reference, &reference, FRAME_RATE_HZ), ("query", &self.query, &query, query_rate)]
        {
            for (k, (&i, (x, y))) in picks.iter().zip(places).enumerate() {
                csv += &format!("{traverse},{k},{i},{:.4},{x:.3},{y:.3}\n", k as f64 / rate);
            }
        }
        let path = out.join("route.csv");
        std::fs::write(&path, csv).map_err(|e| Error::io(&path, e))?;
        Ok(())
    }

    /// True east and north of every reference and query frame, metres: the original
    /// frames lie along a synthetic curved route [`SPACING_M`] apart; query frames of a
    /// detour (original frames the reference left out) are moved off the route, up to
    /// [`DETOUR_M`] sideways, so that a detour is off the map in metres as it is in the
    /// ground truth.
    pub fn true_positions(&self, frames: usize) -> (Vec<Point>, Vec<Point>) {
        let route = route(frames.max(self.query.iter().chain(&self.reference).max().map_or(0, |m| m + 1)));
        let at = |i: usize| route[i.min(route.len() - 1)];
        let reference: Vec<(f64, f64)> = self.reference.iter().map(|&i| at(i)).collect();
        let mut held = vec![false; route.len()];
        self.reference.iter().for_each(|&i| held[i] = true);
        let mut query: Vec<(f64, f64)> = self.query.iter().map(|&i| at(i)).collect();
        let mut k = 0;
        while k < query.len() {
            if held[self.query[k]] {
                k += 1;
                continue;
            }
            let end = (k..query.len()).find(|&j| held[self.query[j]]).unwrap_or(query.len());
            let len = (end - k) as f64;
            for (j, q) in query.iter_mut().enumerate().take(end).skip(k) {
                let i = self.query[j].min(route.len() - 2);
                let (a, b) = (route[i], route[i + 1]);
                let (dx, dy) = (b.0 - a.0, b.1 - a.1);
                let norm = dx.hypot(dy).max(f64::EPSILON);
                let side = DETOUR_M * (std::f64::consts::PI * (j - k + 1) as f64 / (len + 1.0)).sin();
                q.0 -= side * dy / norm;
                q.1 += side * dx / norm;
            }
            k = end;
        }
        (reference, query)
    }
}

/// East and north, metres.
pub type Point = (f64, f64);

/// Frames per second of the reference and of a query at the original frame rate.
pub const FRAME_RATE_HZ: f64 = 10.0;
/// How far a detour leaves the route, metres, at its middle.
pub const DETOUR_M: f64 = 150.0;
/// Metres between consecutive places of the original traverses on the variants' route.
pub const SPACING_M: f64 = 10.0;
/// GNSS-like noise of the variants' positions, metres per axis.
pub const GNSS_SIGMA_M: f64 = 1.0;
/// The variants' odometry over-reads distance by 3 %.
pub const ODOMETRY_SCALE: f64 = 1.03;
/// And its heading drifts by this many radians a frame.
pub const ODOMETRY_DRIFT: f64 = 0.001;

/// East and north of `frames` places [`SPACING_M`] apart along a route that winds
/// (heading swings of about 30 degrees over a few kilometres, tighter bends on top).
fn route(frames: usize) -> Vec<(f64, f64)> {
    const SUB: usize = 10;
    let heading = |s: f64| {
        let tau = std::f64::consts::TAU;
        0.5 * (tau * s / 3000.0).sin() + 0.3 * (tau * s / 700.0).sin()
    };
    let (mut x, mut y) = (0.0f64, 0.0f64);
    let mut out = Vec::with_capacity(frames.max(1));
    for i in 0..frames.max(1) {
        out.push((x, y));
        for j in 0..SUB {
            let s = (i as f64 + (j as f64 + 0.5) / SUB as f64) * SPACING_M;
            x += heading(s).cos() * SPACING_M / SUB as f64;
            y += heading(s).sin() * SPACING_M / SUB as f64;
        }
    }
    out
}

/// Two independent standard normal samples (Box-Muller).
fn gaussian_pair(rng: &mut ChaCha8Rng) -> (f64, f64) {
    let u: f64 = rng.random_range(f64::EPSILON..1.0);
    let v: f64 = rng.random_range(0.0..1.0);
    let r = (-2.0 * u.ln()).sqrt();
    let a = std::f64::consts::TAU * v;
    (r * a.cos(), r * a.sin())
}

/// Query positions of a drive whose speed wanders between 0.4 and 2.5 reference frames
/// per query frame, with a stop of 5 to 30 frames about every 150 frames.
fn speed_walk(rng: &mut ChaCha8Rng, last: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let (mut p, mut v) = (0.0f64, 1.0f64);
    while p <= last as f64 {
        out.push((p.round() as usize).min(last));
        if rng.random_bool(1.0 / 150.0) {
            let stop = rng.random_range(5..=30);
            out.extend(std::iter::repeat_n((p.round() as usize).min(last), stop));
        }
        v = (v + rng.random_range(-0.15..0.15)).clamp(0.4, 2.5);
        p += v;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_are_deterministic_and_their_ground_truth_is_consistent() {
        for (name, kind) in Kind::all() {
            let a = Variant::make(kind, 999, 2, 7);
            assert_eq!(a, Variant::make(kind, 999, 2, 7), "{name}");
            assert_eq!(a.query.len(), a.ground_truth.len());
            for (k, g) in a.ground_truth.iter().enumerate() {
                for &r in g {
                    assert!(a.reference[r].abs_diff(a.query[k]) <= 2, "{name}: query {k} -> {r}");
                }
            }
        }
        let speed = Variant::make(Kind::Speed, 999, 2, 7);
        let steps: Vec<isize> = speed.query.windows(2).map(|w| w[1] as isize - w[0] as isize).collect();
        assert!(steps.iter().all(|&s| (0..=3).contains(&s)), "speeds within 0..3 frames per frame");
        let stopped = steps.windows(5).filter(|w| w.iter().all(|&s| s == 0)).count();
        assert!(stopped > 0, "at least one stop");
        let detours = Variant::make(Kind::Detours, 999, 2, 7);
        let lost = detours.ground_truth.iter().filter(|g| g.is_empty()).count();
        assert!((3 * 36..=4 * 80).contains(&lost), "{lost} detour frames");
        // Detours leave the route: their middles are far from every reference position,
        // while every frame the map holds lies on it.
        let (refs, queries) = detours.true_positions(999);
        let nearest = |q: (f64, f64)| refs.iter().map(|r| (r.0 - q.0).hypot(r.1 - q.1)).fold(f64::INFINITY, f64::min);
        let far = queries.iter().filter(|&&q| nearest(q) > 50.0).count();
        assert!(far > lost / 2 && far < lost, "{far} of {lost} detour frames far off the map");
        for (k, g) in detours.ground_truth.iter().enumerate() {
            if detours.query[k] == detours.reference[g.first().copied().unwrap_or(0)] {
                assert!(nearest(queries[k]) < 1e-9, "query {k} on the route");
            }
        }
        let half = Variant::make(Kind::FrameRate(0.5), 999, 2, 7);
        assert_eq!(half.query[..3], [0, 2, 4]);
        let double = Variant::make(Kind::FrameRate(2.0), 999, 2, 7);
        assert_eq!(double.query[..4], [0, 0, 1, 1]);
    }
}
