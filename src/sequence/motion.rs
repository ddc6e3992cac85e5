//! The filter's arithmetic: sums, the motion model's shifts and mixes, the probit.

/// Sum of `x` in f64 precision where it matters (between blocks) and vectorisable f32
/// lanes inside each block.
pub(super) fn sum_f64(x: &[f32]) -> f64 {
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
pub(super) fn sum_speeds(a: &[f32], total: &mut [f32]) {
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
pub(super) fn mix(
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
pub(super) fn move_forward(dst: &mut [f32], src: &[f32], lo: usize, f: f32, back: f32, stay: f32, e: f32) {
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
pub(super) fn move_backward(dst: &mut [f32], y: &[f32], lo: usize, f: f32, back: f32) {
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
pub(super) fn probit(p: f64) -> f64 {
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
