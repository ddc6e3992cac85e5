//! The numeric kernels: convolution (register tiles in [`super::direct`] where the CPU has
//! them, im2col + GEMM otherwise and for the rest; depthwise ones in `depthwise`),
//! pooling, LRN, activations. All work on one CHW image and write into buffers the
//! caller owns, so a forward pass allocates nothing.

use rayon::prelude::*;

use super::spec::Activation;

pub use super::conv::{Conv, Shape, MAX_TAPS};

impl Conv {
    /// The kernel that runs this convolution: `depthwise` (channel blocks, direct),
    /// `direct` (register tiles over a padded copy of the input), `GEMM` (1x1), or
    /// `im2col + GEMM`.
    pub fn kernel(&self) -> &'static str {
        if self.is_depthwise() {
            "depthwise"
        } else if self.direct.is_some() {
            "direct"
        } else if self.is_pointwise() {
            "GEMM"
        } else {
            "im2col + GEMM"
        }
    }

    /// Scratch (im2col) floats this convolution needs for input shape `x`.
    pub fn scratch_len(&self, x: Shape) -> usize {
        if self.is_depthwise() {
            super::depthwise::scratch_len(self, x)
        } else if let Some(d) = &self.direct {
            d.scratch_len(self)
        } else if self.is_pointwise() {
            0
        } else {
            // One unfolded copy per group (groups may run side by side), after the
            // phase-split input.
            let o = self.out_shape(x);
            self.phase_len(x) + self.in_c * self.kh * self.kw * o.plane()
        }
    }

    /// Floats of the column-phase copy of input `x` that strided unfolding reads.
    fn phase_len(&self, x: Shape) -> usize {
        if self.sw > 1 && !self.is_depthwise() && !self.is_pointwise() {
            x.c * x.h * self.sw * x.w.div_ceil(self.sw)
        } else {
            0
        }
    }

    /// Multiply-accumulates of one forward pass.
    pub fn macs(&self, x: Shape) -> u64 {
        let o = self.out_shape(x);
        (o.len() * (self.in_c / self.groups) * self.kh * self.kw) as u64
    }

    /// Runs the convolution; `threads` > 1 parallelises the GEMM and the channel loops.
    pub fn forward(&self, x: &[f32], xs: Shape, out: &mut [f32], col: &mut [f32], threads: usize) {
        self.forward_in(x, xs, out, col, threads, super::depthwise::BlockedIo::default())
    }

    /// [`Conv::forward`], with the input blocked (depthwise layers) and the output
    /// blocked (depthwise and direct layers) as `layout` says.
    pub(super) fn forward_in(
        &self,
        x: &[f32],
        xs: Shape,
        out: &mut [f32],
        col: &mut [f32],
        threads: usize,
        layout: super::depthwise::BlockedIo,
    ) {
        let os = self.out_shape(xs);
        if self.is_depthwise() {
            super::depthwise::forward(self, x, xs, out, col, threads, layout);
        } else if let Some(d) = &self.direct {
            assert!(!layout.input, "direct convolutions read CHW");
            super::direct::forward(self, d, x, xs, out, col, threads, layout.output);
        } else {
            assert!(!(layout.input || layout.output), "im2col and GEMM layers run on CHW");
            let icg = self.in_c / self.groups;
            let ocg = self.out_c / self.groups;
            let k = icg * self.kh * self.kw;
            let n = os.plane();
            // Strided: the input split into column phases first, so every unfolded
            // row is made of contiguous copies instead of strided gathers.
            let (phases, col) = col.split_at_mut(self.phase_len(xs));
            if !phases.is_empty() {
                split_phases(x, xs, self.sw, phases, threads);
            }
            let phases = &*phases;
            let per_channel = self.phase_len(Shape { c: 1, ..xs });
            let group = |g: usize, dst: &mut [f32], col: &mut [f32], threads: usize| {
                let xg = &x[g * icg * xs.plane()..(g + 1) * icg * xs.plane()];
                let pg = if phases.is_empty() {
                    phases
                } else {
                    &phases[g * icg * per_channel..(g + 1) * icg * per_channel]
                };
                let rhs: &[f32] = if self.is_pointwise() {
                    xg
                } else {
                    let col = &mut col[..k * n];
                    self.im2col(xg, pg, xs, os, col, threads);
                    col
                };
                let w = &self.weight[g * ocg * k..(g + 1) * ocg * k];
                // Column blocks small enough that the block's output is still in cache
                // when its bias and activation are applied: one pass over memory
                // instead of two, which is most of the time of the large, shallow
                // layers. As many blocks as a multiple of the threads, of even sizes:
                // a short last block left one thread idle for most of the layer.
                let nb = if ocg * n <= EPILOGUE_FLOATS {
                    // Small planes (14 x 14 and below) in one column block per thread:
                    // the gemm crate's own threading of such small products costs
                    // more than it shares (the 14 x 14 projections 1.1-1.25x faster
                    // at 2 threads, tools/layer_ab.py); larger ones split well inside
                    // the crate.
                    if threads > 1 && n < SMALL_PLANE {
                        n.div_ceil(threads).next_multiple_of(8)
                    } else {
                        n
                    }
                } else {
                    let blocks = n.div_ceil((EPILOGUE_FLOATS / ocg).max(256)).next_multiple_of(threads.max(1));
                    n.div_ceil(blocks).next_multiple_of(16)
                };
                let bias = &self.bias[g * ocg..(g + 1) * ocg];
                if nb >= n {
                    crate::gemm::sgemm(ocg, n, k, w, rhs, dst, threads);
                    for (row, &b) in dst.chunks_mut(n).zip(bias) {
                        apply(row, b, self.act);
                    }
                    return;
                }
                // Blocks side by side on the threads, each a single-threaded product:
                // no synchronisation inside a block.
                assert!(dst.len() >= ocg * n);
                let out = SendPtr(dst.as_mut_ptr());
                let block = |n0: usize| {
                    let w_n = nb.min(n - n0);
                    let out = &out;
                    // SAFETY: dst holds ocg rows of n (asserted) and is exclusively
                    // borrowed for this call; each block writes only its own columns
                    // n0..n0 + w_n of each row, disjoint from every other block's.
                    unsafe {
                        crate::gemm::sgemm_block_ptr(ocg, w_n, k, w, &rhs[n0..], n, out.0.add(n0), n, 1);
                        for (c, &b) in bias.iter().enumerate() {
                            apply(std::slice::from_raw_parts_mut(out.0.add(c * n + n0), w_n), b, self.act);
                        }
                    }
                };
                if threads > 1 {
                    (0..n).into_par_iter().step_by(nb).for_each(block);
                } else {
                    (0..n).step_by(nb).for_each(block);
                }
            };
            let col_len = if self.is_pointwise() { 0 } else { k * n };
            if self.groups > 1 && threads > 1 {
                // Groups side by side: two half-size GEMMs scale better than one
                // after the other on all threads.
                let per = (threads / self.groups).max(1);
                let outs = out.par_chunks_mut(ocg * n).enumerate();
                if col_len == 0 {
                    outs.for_each(|(g, dst)| group(g, dst, &mut [], per));
                } else {
                    let cols = col[..col_len * self.groups].par_chunks_mut(col_len);
                    outs.zip(cols).for_each(|((g, dst), col)| group(g, dst, col, per));
                }
            } else {
                for (g, dst) in out.chunks_mut(ocg * n).enumerate() {
                    group(g, dst, col, threads);
                }
            }
        }
    }

    /// Unfolds `x` (one group's channels) into `col`: row `(ci, ky, kx)` holds that
    /// tap's input for every output position. Rows are independent, so they are
    /// filled in parallel.
    fn im2col(&self, x: &[f32], phases: &[f32], xs: Shape, os: Shape, col: &mut [f32], threads: usize) {
        let n = os.plane();
        let (pt, pl) = (self.pad[0] as isize, self.pad[1] as isize);
        let (sw, qw) = (self.sw, xs.w.div_ceil(self.sw));
        let fill = |(row, dst): (usize, &mut [f32])| {
            let (ci, ky, kx) = (row / (self.kh * self.kw), row / self.kw % self.kh, row % self.kw);
            let plane = &x[ci * xs.plane()..(ci + 1) * xs.plane()];
            // Input column ox * sw + kx - pl is element ox + shift of phase cp.
            let (cp, shift) =
                ((kx as isize - pl).rem_euclid(sw as isize) as usize, (kx as isize - pl).div_euclid(sw as isize));
            for oy in 0..os.h {
                let iy = (oy * self.sh) as isize - pt + ky as isize;
                let d = &mut dst[oy * os.w..(oy + 1) * os.w];
                if iy < 0 || iy >= xs.h as isize {
                    d.fill(0.0);
                    continue;
                }
                let src = &plane[iy as usize * xs.w..(iy as usize + 1) * xs.w];
                let (lo, hi) = valid_range(os.w, self.sw, kx as isize - pl, xs.w);
                d[..lo].fill(0.0);
                d[hi..].fill(0.0);
                let start = (lo as isize * self.sw as isize - pl + kx as isize) as usize;
                if sw == 1 {
                    d[lo..hi].copy_from_slice(&src[start..start + hi - lo]);
                } else if !phases.is_empty() {
                    let prow = &phases[((ci * xs.h + iy as usize) * sw + cp) * qw..][..qw];
                    let j0 = (lo as isize + shift) as usize;
                    d[lo..hi].copy_from_slice(&prow[j0..j0 + hi - lo]);
                } else {
                    for (v, s) in d[lo..hi].iter_mut().zip(src[start..].iter().step_by(sw)) {
                        *v = *s;
                    }
                }
            }
        };
        if threads > 1 && col.len() > 1 << 15 {
            col.par_chunks_mut(n).enumerate().for_each(fill);
        } else {
            col.chunks_mut(n).enumerate().for_each(fill);
        }
    }
}

/// Splits each row of `x` into its `sw` column phases: `phases[c][y][cp][j]` is
/// column `j * sw + cp` (rows of `ceil(w / sw)`; the tail of short phases is unused).
fn split_phases(x: &[f32], xs: Shape, sw: usize, phases: &mut [f32], threads: usize) {
    let qw = xs.w.div_ceil(sw);
    let split = |(r, dst): (usize, &mut [f32])| {
        let row = &x[r * xs.w..(r + 1) * xs.w];
        for (cp, d) in dst.chunks_exact_mut(qw).enumerate() {
            for (v, s) in d.iter_mut().zip(row.iter().skip(cp).step_by(sw)) {
                *v = *s;
            }
        }
    };
    let rows = phases[..xs.c * xs.h * sw * qw].chunks_mut(sw * qw);
    if threads > 1 {
        phases[..xs.c * xs.h * sw * qw].par_chunks_mut(sw * qw).enumerate().for_each(split);
    } else {
        rows.enumerate().for_each(split);
    }
}

/// A pointer that may be shared between threads that write disjoint parts of what
/// it points to.
struct SendPtr(*mut f32);
// SAFETY: only used for disjoint writes, each justified where it is dereferenced.
unsafe impl Send for SendPtr {}
// SAFETY: as above.
unsafe impl Sync for SendPtr {}

/// Output floats of a convolution block whose bias and activation are applied while
/// it is in cache (256 KiB).
const EPILOGUE_FLOATS: usize = 1 << 16;
/// Output planes below this many positions are split over the threads by columns.
const SMALL_PLANE: usize = 512;

/// The output columns `lo..hi` whose input column `ox * stride + off` lies in `0..w`.
fn valid_range(ow: usize, stride: usize, off: isize, w: usize) -> (usize, usize) {
    let s = stride as isize;
    let lo = if off >= 0 { 0 } else { ((-off) + s - 1) / s };
    let hi = if (w as isize - off) <= 0 { 0 } else { ((w as isize - off - 1) / s + 1).min(ow as isize) };
    let lo = (lo as usize).min(ow);
    let hi = (hi.max(0) as usize).max(lo);
    (lo, hi)
}

/// Adds a bias and applies an activation in place.
pub fn apply(v: &mut [f32], bias: f32, act: Activation) {
    match act {
        Activation::None => {
            if bias != 0.0 {
                v.iter_mut().for_each(|x| *x += bias)
            }
        }
        Activation::Relu => v.iter_mut().for_each(|x| *x = (*x + bias).max(0.0)),
        Activation::Relu6 => v.iter_mut().for_each(|x| *x = (*x + bias).clamp(0.0, 6.0)),
    }
}

pub use crate::gemm::sgemm;

/// Pooling window geometry shared by max and average pooling.
#[derive(Debug, Clone, Copy)]
pub struct Pool {
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
    pub ceil: bool,
}

fn pooled(len: usize, k: usize, s: usize, p: usize, ceil: bool) -> usize {
    let span = len + 2 * p - k;
    let mut out = if ceil { span.div_ceil(s) + 1 } else { span / s + 1 };
    // Caffe: the last window must start inside the image (or its leading padding).
    if p > 0 && (out - 1) * s >= len + p {
        out -= 1;
    }
    out
}

impl Pool {
    pub fn out_shape(&self, x: Shape) -> Shape {
        Shape {
            c: x.c,
            h: pooled(x.h, self.kh, self.sh, self.ph, self.ceil),
            w: pooled(x.w, self.kw, self.sw, self.pw, self.ceil),
        }
    }

    /// Max over each window, ignoring padding (Caffe). Separable: the window's rows
    /// are first reduced at full width, then the row maximum is split into its `sw`
    /// column phases, so that every column tap of the interior outputs is one
    /// contiguous, vectorised run; only the outputs whose window crosses an edge take
    /// the max of their columns one by one.
    pub fn max(&self, x: &[f32], xs: Shape, out: &mut [f32], scratch: &mut [f32], threads: usize) {
        let os = self.out_shape(xs);
        let (w, sw, pw) = (xs.w, self.sw, self.pw);
        let qw = w.div_ceil(sw);
        // Interior outputs: ox * sw >= pw and ox * sw + kw - pw <= w.
        let lo = pw.div_ceil(sw).min(os.w);
        let hi = if w + pw >= self.kw { ((w + pw - self.kw) / sw + 1).min(os.w) } else { 0 }.max(lo);
        let per = self.max_scratch(Shape { c: 1, ..xs });
        // f32::max, not `if v > m`: the compiler turns a conditional assignment into
        // masked stores, which are microcoded (slow) on AMD CPUs.
        let pmax = f32::max;
        let first_tap = ((-(pw as isize)).rem_euclid(sw as isize) as usize, (-(pw as isize)).div_euclid(sw as isize));
        let channel = |(c, (o, buf)): (usize, (&mut [f32], &mut [f32]))| {
            let (rowmax, phases) = buf.split_at_mut(w);
            let plane = &x[c * xs.plane()..(c + 1) * xs.plane()];
            for oy in 0..os.h {
                let y0 = (oy * self.sh).saturating_sub(self.ph);
                let y1 = (oy * self.sh + self.kh - self.ph).min(xs.h);
                if y1 <= y0 {
                    rowmax.fill(f32::NEG_INFINITY);
                } else {
                    rowmax.copy_from_slice(&plane[y0 * w..(y0 + 1) * w]);
                }
                for y in y0 + 1..y1 {
                    for (m, &v) in rowmax.iter_mut().zip(&plane[y * w..(y + 1) * w]) {
                        *m = pmax(*m, v);
                    }
                }
                let orow = &mut o[oy * os.w..(oy + 1) * os.w];
                let edge = |ox: usize| {
                    // A window past the last column (stride above the kernel, ceil
                    // mode) is empty.
                    let x1 = (ox * sw + self.kw - pw).min(w);
                    let x0 = (ox * sw).saturating_sub(pw).min(x1);
                    rowmax[x0..x1].iter().fold(f32::NEG_INFINITY, |m, &v| pmax(m, v))
                };
                for ox in (0..lo).chain(hi..os.w) {
                    orow[ox] = edge(ox);
                }
                if lo == hi {
                    continue;
                }
                let rows: &[f32] = if sw == 1 {
                    rowmax
                } else {
                    let (even, odd) = phases.split_at_mut(qw);
                    if sw == 2 {
                        // A plain loop over pairs, which the compiler turns into shuffles.
                        for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(rowmax.chunks_exact(2)) {
                            *e = pair[0];
                            *o = pair[1];
                        }
                        if w % 2 == 1 {
                            even[w / 2] = rowmax[w - 1];
                        }
                    } else {
                        for (cp, d) in phases.chunks_exact_mut(qw).enumerate() {
                            for (v, s) in d.iter_mut().zip(rowmax[cp.min(w)..].iter().step_by(sw)) {
                                *v = *s;
                            }
                        }
                    }
                    phases
                };
                let stride = if sw == 1 { 0 } else { qw };
                let dst = &mut orow[lo..hi];
                // Tap k of output ox reads column ox * sw + k - pw: phase (k - pw) mod
                // sw, element ox + (k - pw) div sw, stepped from tap 0's.
                let (mut cp, mut shift) = first_tap;
                for k in 0..self.kw {
                    let start = (cp * stride) as isize + lo as isize + shift;
                    let src = &rows[start as usize..start as usize + (hi - lo)];
                    if k == 0 {
                        dst.copy_from_slice(src);
                    } else {
                        dst.iter_mut().zip(src).for_each(|(m, &v)| *m = pmax(*m, v));
                    }
                    cp += 1;
                    if cp == sw {
                        cp = 0;
                        shift += 1;
                    }
                }
            }
        };
        let scratch = &mut scratch[..per * xs.c];
        if threads > 1 {
            out.par_chunks_mut(os.plane()).zip(scratch.par_chunks_mut(per)).enumerate().for_each(channel);
        } else {
            out.chunks_mut(os.plane()).zip(scratch.chunks_mut(per)).enumerate().for_each(channel);
        }
    }

    /// Scratch floats [`Pool::max`] needs: a row and its column phases per channel.
    pub fn max_scratch(&self, x: Shape) -> usize {
        x.c * (x.w + self.sw * x.w.div_ceil(self.sw))
    }

    /// Mean over each window, dividing by the window clipped to the padded input (Caffe).
    pub fn avg(&self, x: &[f32], xs: Shape, out: &mut [f32], threads: usize) {
        let os = self.out_shape(xs);
        let channel = |(c, o): (usize, &mut [f32])| {
            let plane = &x[c * xs.plane()..(c + 1) * xs.plane()];
            for oy in 0..os.h {
                let ys = (oy * self.sh) as isize - self.ph as isize;
                let ye = (ys + self.kh as isize).min((xs.h + self.ph) as isize);
                for ox in 0..os.w {
                    let xs0 = (ox * self.sw) as isize - self.pw as isize;
                    let xe = (xs0 + self.kw as isize).min((xs.w + self.pw) as isize);
                    let size = ((ye - ys) * (xe - xs0)) as f32;
                    let (y0, y1) = (ys.max(0) as usize, (ye as usize).min(xs.h));
                    let (x0, x1) = (xs0.max(0) as usize, (xe as usize).min(xs.w));
                    let mut s = 0.0;
                    for y in y0..y1 {
                        s += plane[y * xs.w + x0..y * xs.w + x1].iter().sum::<f32>();
                    }
                    o[oy * os.w + ox] = s / size;
                }
            }
        };
        if threads > 1 {
            out.par_chunks_mut(os.plane()).enumerate().for_each(channel);
        } else {
            out.chunks_mut(os.plane()).enumerate().for_each(channel);
        }
    }
}

/// Caffe's cross-channel LRN.
#[derive(Debug, Clone, Copy)]
pub struct Lrn {
    pub size: usize,
    pub alpha: f32,
    pub beta: f32,
    pub k: f32,
}

impl Lrn {
    /// Per output channel: the window's sum of squares accumulated plane-wise (so it
    /// vectorises), then the scale; beta 0.75 (every CaffeNet) as square roots
    /// instead of `powf`.
    pub fn forward(&self, x: &[f32], xs: Shape, out: &mut [f32], threads: usize) {
        let pre = (self.size - 1) / 2;
        let n = xs.plane();
        let a = self.alpha / self.size as f32;
        let channel = |(c, o): (usize, &mut [f32])| {
            let lo = c.saturating_sub(pre);
            let hi = (c + self.size - pre).min(xs.c);
            o.fill(0.0);
            for cc in lo..hi {
                for (s, &v) in o.iter_mut().zip(&x[cc * n..(cc + 1) * n]) {
                    *s += v * v;
                }
            }
            let xc = &x[c * n..(c + 1) * n];
            if self.beta == 0.75 {
                for (s, &v) in o.iter_mut().zip(xc) {
                    let t = self.k + a * *s;
                    *s = v / (t * t.sqrt()).sqrt();
                }
            } else {
                for (s, &v) in o.iter_mut().zip(xc) {
                    *s = v * (self.k + a * *s).powf(-self.beta);
                }
            }
        };
        if threads > 1 {
            out.par_chunks_mut(n).enumerate().for_each(channel);
        } else {
            out.chunks_mut(n).enumerate().for_each(channel);
        }
    }
}
