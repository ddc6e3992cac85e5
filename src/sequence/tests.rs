//! The sequence stage's unit tests.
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

/// Makes slot `s` support every place with states `a` (place-major), background `bg`
/// and off-map mass `off`, with neutral evidence.
fn set_slot(m: &mut SequenceMatcher, s: usize, a: &[f32], bg: f32, off: f32) {
    let (r, nv) = (m.r, m.nv);
    let slot = &mut m.slots[s];
    slot.clear();
    for j in 0..r {
        slot.places.push(j as u32);
    }
    slot.sorted = r;
    slot.a = a.to_vec();
    slot.lik = vec![1.0; r];
    slot.bg = vec![bg; nv];
    slot.off = off;
    slot.l_bg = 1.0;
    slot.l_off = 1.0;
    slot.weight = 1.0;
    slot.speed_lik = vec![1.0; nv];
}

/// The backward step must be the exact transpose of the (stochastic) forward step,
/// or the smoothed posteriors are wrong: checked state by state on a map of two drives,
/// and the motion never crosses from one drive into the other.
#[test]
#[allow(clippy::needless_range_loop)]
fn transition_is_stochastic_and_backward_is_its_transpose() {
    let r = 9;
    let p = SequenceParams { speeds: vec![0.0, 0.5, 1.0, 2.5, 12.0], back: 0.05, ..Default::default() };
    // Without odometry (each speed state its own move) and with it (all move by it).
    for moved in [f32::NAN, 1.37, 0.0] {
        for drives in [vec![], vec![4]] {
            let mut m = SequenceMatcher::new(&p, r, 3).with_drives(&drives);
            let nv = m.nv;
            let n = nv * r;
            let mut t = vec![vec![0.0f64; n + 1]; n + 1]; // t[to][from]
            for from in 0..=n {
                let mut a = vec![0.0f32; n];
                let off = if from == n { 1.0 } else { 0.0 };
                if from < n {
                    a[from] = 1.0;
                }
                set_slot(&mut m, 0, &a, 0.0, off);
                let mut slot = std::mem::take(&mut m.slots[1]);
                slot.clear();
                slot.moved = moved;
                let (pred_bg, po) = m.predict(&mut slot, 0);
                for to in 0..n {
                    let (j, v) = (to / nv, to % nv);
                    t[to][from] = slot.idx(j).map_or(pred_bg[v], |k| m.pred[k * nv + v]) as f64;
                }
                t[n][from] = po as f64;
                m.slots[1] = slot;
                let col: f64 = (0..=n).map(|to| t[to][from]).sum();
                assert!((col - 1.0).abs() < 1e-5, "moved {moved}: column {from} sums to {col}");
                if from < n && drives == [4] {
                    let (j, v) = (from / nv, from % nv);
                    let moved_out = (0..n).filter(|&to| t[to][from] > 1e-6 && ((to / nv) < 4) != (j < 4)).count();
                    // Only the uniform jump reaches the other drive.
                    let jump = p.jump as f64 / n as f64 * 1.01;
                    let across =
                        (0..n).filter(|&to| ((to / nv) < 4) != (j < 4)).map(|to| t[to][from]).fold(0.0, f64::max);
                    assert!(
                        across <= jump,
                        "state ({j}, {v}) moves {across} into the other drive ({moved_out} states)"
                    );
                }
            }
            let mut rng = Rng(7);
            let y: Vec<f32> = (0..n).map(|_| rng.uniform() as f32).collect();
            let yo = 0.3f32;
            set_slot(&mut m, 0, &vec![1.0; n], 1.0, 1.0);
            set_slot(&mut m, 1, &vec![1.0; n], 1.0, 1.0);
            m.slots[1].moved = moved;
            m.beta = y.clone();
            let mut bg = vec![0.0f32; nv];
            let bo = m.back_through(1, 0, &mut bg, yo);
            // back_through rescales by the largest entry: compare up to that factor.
            let want: Vec<f64> = (0..=n)
                .map(|from| (0..n).map(|to| t[to][from] * y[to] as f64).sum::<f64>() + t[n][from] * yo as f64)
                .collect();
            let scale = want.iter().fold(0.0f64, |a, &b| a.max(b));
            for from in 0..=n {
                let got = if from < n { m.beta[from] } else { bo } as f64 * scale;
                assert!((want[from] - got).abs() < 1e-5, "moved {moved}: state {from}: {got} vs {}", want[from]);
            }
        }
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

fn run_moved(params: &SequenceParams, r: usize, rows: &[Vec<f32>], moved: &[Option<f32>]) -> Vec<SequenceResult> {
    let mut m = SequenceMatcher::new(params, r, 5);
    let mut out = Vec::new();
    for (row, &u) in rows.iter().zip(moved) {
        m.push_moved(Observation::Row(row), u, &mut out);
    }
    m.finish(&mut out);
    out
}

#[test]
fn odometry_steers_the_speed_and_wrong_odometry_degrades_gracefully() {
    let path = drive(10.0, &[(40, 1.0), (30, 3.0), (20, 0.0), (40, 0.5), (40, 2.0), (30, 1.2), (40, 0.7)]);
    let r = 400;
    // Weaker peaks than elsewhere: single images are right less often.
    let rows = rows(&path, r, 7, 0.07);
    let p = SequenceParams::default();
    // Odometry: the advance between the places the frames show, 3 % over-read.
    let odo: Vec<Option<f32>> = (0..path.len())
        .map(|k| (k > 0).then(|| (1.03 * (path[k].unwrap() as f64 - path[k - 1].unwrap() as f64)) as f32))
        .collect();
    let without = accuracy(&run(&p, r, &rows), &path, 10);
    let none = run_moved(&p, r, &rows, &vec![None; path.len()]);
    assert_eq!(none, run(&p, r, &rows), "no odometry is the motion model alone");
    let with = accuracy(&run_moved(&p, r, &rows, &odo), &path, 10);
    assert!(with >= without && with >= 0.9, "with odometry {with}, without {without}");
    // Odometry that lies for a stretch (says 4 places a frame while stopped) costs the
    // stretch at most, not the drive.
    let mut lying = odo.clone();
    lying[70..90].iter_mut().for_each(|u| *u = Some(4.0));
    let lied = accuracy(&run_moved(&p, r, &rows, &lying), &path, 10);
    assert!(lied >= without - 0.1, "lying odometry {lied}, without {without}");
}

/// A map of two drives, A = rows 0..200 and B = rows 200..400, where B's row 250 shows
/// A's last place: a query along A that drives on past A's end is followed into B
/// through the link, and without the link the belief never steps from A's end into B's
/// first rows (which follow A's in row order but are another place).
#[test]
fn drives_are_never_crossed_and_links_carry_the_motion_on() {
    let r = 400;
    // Along A from 120 to its end (199), then on in B from row 251 (the place after 199).
    let mut path = drive(120.0, &[(80, 1.0)]);
    path.extend(drive(251.0, &[(60, 1.0)]));
    let rows = rows(&path, r, 12, PEAK);
    let run_with = |links: &[(usize, usize)]| {
        let mut m = SequenceMatcher::new(&SequenceParams::default(), r, 5).with_drives(&[200]).with_links(links);
        let mut out = Vec::new();
        for row in &rows {
            m.push(Observation::Row(row), &mut out);
        }
        m.finish(&mut out);
        out
    };
    let linked = run_with(&[(199, 250)]);
    let after = accuracy(&linked[82..], &path[82..], 0);
    assert!(after >= 0.95, "linked: accuracy after the seam {after}");
    // The belief went across by the link, not by relocalising: no lost frames there.
    assert!(linked[78..90].iter().all(|x| x.confidence >= 0.5), "linked: confidence at the seam dips");
    let unlinked = run_with(&[]);
    for x in &unlinked {
        assert!(!(200..205).contains(&x.reference), "frame {}: answered {} (B's first rows)", x.frame, x.reference);
    }
    // A link from a row that is not a drive's end, or within one drive, is ignored.
    let m =
        SequenceMatcher::new(&SequenceParams::default(), r, 5).with_drives(&[200]).with_links(&[(150, 250), (199, 10)]);
    assert!(m.links.is_empty());
}
