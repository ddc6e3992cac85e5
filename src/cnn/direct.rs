//! Direct convolution in register tiles, for the dense convolutions of CaffeNet-style
//! networks (HybridNet's conv1-conv4) and of the stems of MobileNets and
//! EfficientNets.
//!
//! im2col and a GEMM cost these layers an unfolded copy of the input (kh x kw times
//! its size, out of cache by the time the product reads it) and, on several threads,
//! the barriers between unfolding and multiplying. Here the input is copied at most
//! once, into a zero-padded buffer, and each register tile of 16 output channels by up
//! to 6 positions sums its taps (input channel, row, column) with the filters packed
//! at build in the order the tile reads them. The taps go in chunks whose weights stay
//! in L1 while every position of the layer goes by, the partial sums waiting in a
//! small buffer; the last chunk writes the result to CHW with bias and activation.
//!
//! The padded input has one of two layouts:
//! - blocked (`[block][row][col][8]`, eight channels innermost) for stride-1 layers
//!   whose groups have whole blocks of eight input channels (conv2-conv4): a tap row
//!   of eight channels is one cache line;
//! - planar (CHW, padded) for the rest (conv1's three channels at stride 4, a stem's
//!   three at stride 2), read in place when there is no padding.
//!
//! A SIMD kernel (AVX2 + FMA). Elsewhere, and under `CAMAL_KERNELS=portable`, these
//! layers run on im2col and the GEMM crate ([`super::ops`]), whose sums are ordered
//! differently; both agree with the naive reference in the tests.

use rayon::prelude::*;

use super::conv::{Conv, Direct, OutPtr, Shape};
use super::spec::Activation;

/// Input channels per block of the blocked layout: one AVX register of f32.
const LANES: usize = 8;
/// Output channels per register tile (two registers).
const OC_TILE: usize = 16;
/// Output positions per register tile: 6 x 2 accumulators, 2 filter registers and a
/// broadcast fill 15 of the 16 AVX registers.
const P: usize = 6;
/// The most threads a layer uses (each needs its own accumulator buffer).
const MAX_THREADS: usize = 16;
/// Taps per chunk: their weights (16 KiB) stay in L1 while the positions go by.
const CHUNK_TAPS: usize = 256;

/// Whether the direct kernel runs on this CPU: built with AVX2 and FMA, not turned off
/// (`CAMAL_KERNELS=portable`), and no AVX-512, where the `gemm` crate's products run
/// twice as wide as this kernel's registers (untested here: this project's machines
/// have none).
pub fn available() -> bool {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma"))]
    {
        static NO_AVX512: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        crate::cpu::simd() && *NO_AVX512.get_or_init(|| !std::is_x86_feature_detected!("avx512f"))
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma")))]
    false
}

/// The direct kernel's form of `conv` for input `x`, where it applies: the kernel is
/// built and enabled, the layer is neither pointwise nor depthwise (those have their
/// own paths), and its groups have whole tiles of output channels.
pub(super) fn prepare(conv: &Conv, x: Shape) -> Option<Direct> {
    let (icg, ocg) = (conv.in_c / conv.groups, conv.out_c / conv.groups);
    let applies = available() && !conv.is_pointwise() && !conv.is_depthwise() && ocg % OC_TILE == 0 && x.c == conv.in_c;
    if !applies {
        return None;
    }
    let blocked = conv.sh == 1 && conv.sw == 1 && icg % LANES == 0;
    let o = conv.out_shape(x);
    let rows = ((o.h - 1) * conv.sh + conv.kh).max(x.h + conv.pad[0]);
    let cols = ((o.w - 1) * conv.sw + conv.kw).max(x.w + conv.pad[1]);
    // (input channel, tap row, tap column) in the order the weights are packed, and
    // where each reads.
    let mut order = Vec::with_capacity(icg * conv.kh * conv.kw);
    if blocked {
        for b in 0..icg / LANES {
            for ky in 0..conv.kh {
                for kx in 0..conv.kw {
                    for c in 0..LANES {
                        let at = ((b * rows + ky) * cols + kx) * LANES + c;
                        order.push((b * LANES + c, ky, kx, at));
                    }
                }
            }
        }
    } else {
        for c in 0..icg {
            for ky in 0..conv.kh {
                for kx in 0..conv.kw {
                    order.push((c, ky, kx, (c * rows + ky) * cols + kx));
                }
            }
        }
    }
    // Offsets within one group's input; a layer too large for them stays on im2col.
    let taps = order.iter().map(|&(.., at)| u32::try_from(at).ok()).collect::<Option<Vec<u32>>>()?;
    let kk = conv.kh * conv.kw;
    let mut weights = Vec::with_capacity(conv.weight.len());
    for t in 0..conv.out_c / OC_TILE {
        for &(c, ky, kx, _) in &order {
            for o in t * OC_TILE..(t + 1) * OC_TILE {
                weights.push(conv.weight[(o * icg + c) * kk + ky * conv.kw + kx]);
            }
        }
    }
    Some(Direct { input: x, blocked, rows, cols, taps, weights })
}

impl Direct {
    /// Whether the input is read in place (planar, unpadded): no copy.
    fn in_place(&self, conv: &Conv) -> bool {
        !self.blocked && self.rows == self.input.h && self.cols == self.input.w && conv.pad == [0; 4]
    }

    /// Scratch floats: the padded input (unless read in place), then one accumulator
    /// buffer per thread, for whichever thread count needs the most.
    pub(super) fn scratch_len(&self, conv: &Conv) -> usize {
        let copy = if self.in_place(conv) { 0 } else { self.input.c * self.rows * self.cols };
        let os = conv.out_shape(self.input);
        let accs = (1..=MAX_THREADS)
            .map(|t| {
                let s = Split::new(conv, os, t);
                s.workers * s.acc_len(os)
            })
            .max()
            .unwrap_or(0);
        copy + accs
    }
}

/// How a layer's work is cut for `threads` threads: items of one tile of 16 output
/// channels and one band of output rows, in runs of `per_worker` items.
struct Split {
    tiles: usize,
    bands: usize,
    workers: usize,
    per_worker: usize,
}

impl Split {
    fn new(conv: &Conv, os: Shape, threads: usize) -> Split {
        let tiles = conv.out_c / OC_TILE;
        // Whole tiles while there are at least two for every thread (a tile's weights
        // are then read by one core only); otherwise a band of rows for each thread,
        // with every tile, so that each thread reads only its band's input rows. The
        // stem's two tiles on two threads, one each, had both threads stream the whole
        // 600 KB padded input past L2: its bands are 0.95-0.96x the time, alternated in
        // one process.
        let bands = if tiles < 2 * threads { threads.min(os.h) } else { 1 };
        let items = tiles * bands;
        let workers = threads.clamp(1, items.min(MAX_THREADS));
        Split { tiles, bands, workers, per_worker: items.div_ceil(workers) }
    }

    /// Output rows `y0 .. y1` of band `b`.
    fn band(&self, os: Shape, b: usize) -> (usize, usize) {
        (os.h * b / self.bands, os.h * (b + 1) / self.bands)
    }

    /// Floats of one accumulator buffer: 16 channels of the tallest band.
    fn acc_len(&self, os: Shape) -> usize {
        OC_TILE * os.h.div_ceil(self.bands) * os.w
    }
}

/// Runs `conv` (prepared as `d`) on CHW `x` into `out`: CHW, or blocked
/// (`[block][position][8]`, see [`super::pointwise`]) when `blocked`.
#[allow(clippy::too_many_arguments)]
pub(super) fn forward(
    conv: &Conv,
    d: &Direct,
    x: &[f32],
    xs: Shape,
    out: &mut [f32],
    scratch: &mut [f32],
    threads: usize,
    blocked: bool,
) {
    assert_eq!(xs, d.input, "the direct convolution was prepared for another input shape");
    let os = conv.out_shape(xs);
    let (rows, cols) = (d.rows, d.cols);
    let (pt, pl) = (conv.pad[0], conv.pad[1]);
    let (inp, accs): (&[f32], &mut [f32]) = if d.in_place(conv) {
        (&x[..xs.len()], scratch)
    } else {
        let (inp, accs) = scratch.split_at_mut(xs.c * rows * cols);
        if d.blocked {
            let fill = |(b, dst): (usize, &mut [f32])| {
                dst.fill(0.0);
                let src = &x[b * LANES * xs.plane()..(b + 1) * LANES * xs.plane()];
                for y in 0..xs.h {
                    let row = &mut dst[((y + pt) * cols + pl) * LANES..][..xs.w * LANES];
                    super::depthwise::interleave(src, xs.plane(), y * xs.w, xs.w, LANES, row);
                }
            };
            if threads > 1 {
                inp.par_chunks_mut(rows * cols * LANES).enumerate().for_each(fill);
            } else {
                inp.chunks_mut(rows * cols * LANES).enumerate().for_each(fill);
            }
        } else {
            let fill = |(c, dst): (usize, &mut [f32])| {
                dst.fill(0.0);
                for (y, src) in x[c * xs.plane()..(c + 1) * xs.plane()].chunks_exact(xs.w).enumerate() {
                    dst[(y + pt) * cols + pl..][..xs.w].copy_from_slice(src);
                }
            };
            if threads > 1 {
                inp.par_chunks_mut(rows * cols).enumerate().for_each(fill);
            } else {
                inp.chunks_mut(rows * cols).enumerate().for_each(fill);
            }
        }
        (&*inp, accs)
    };
    let (icg, ocg) = (conv.in_c / conv.groups, conv.out_c / conv.groups);
    let tile_len = d.taps.len() * OC_TILE;
    let split = Split::new(conv, os, threads);
    assert!(d.weights.len() == split.tiles * tile_len && out.len() >= os.len());
    let acc_len = split.acc_len(os);
    let dst = OutPtr(out.as_mut_ptr());
    let run = |(i, acc): (usize, &mut [f32])| {
        let items = i * split.per_worker..((i + 1) * split.per_worker).min(split.tiles * split.bands);
        for item in items {
            // Band-major, so that a worker's items are whole bands.
            let (t, band) = (item % split.tiles, item / split.tiles);
            let g = t * OC_TILE / ocg;
            let x = &inp[g * icg * rows * cols..(g + 1) * icg * rows * cols];
            let w = &d.weights[t * tile_len..(t + 1) * tile_len];
            let bias = &conv.bias[t * OC_TILE..(t + 1) * OC_TILE];
            let at = Band { rows: split.band(os, band), channel: t * OC_TILE, blocked };
            tile(conv, d, x, os, w, bias, at, acc, &dst);
        }
    };
    let accs = &mut accs[..split.workers * acc_len];
    if split.workers > 1 {
        accs.par_chunks_mut(acc_len).enumerate().for_each(run);
    } else {
        run((0, accs));
    }
}

/// Where one item writes: output rows `rows.0 .. rows.1` of channels `channel ..
/// channel + 16`.
#[derive(Clone, Copy)]
struct Band {
    rows: (usize, usize),
    channel: usize,
    /// The output is blocked, not CHW.
    blocked: bool,
}

/// One item: the band's output rows of one tile of 16 output channels. `x` is the
/// group's padded input, `w` the tile's packed filters, `acc` the accumulator buffer
/// (`[position][16]`, from the band's first row).
#[allow(clippy::too_many_arguments)]
fn tile(
    conv: &Conv,
    d: &Direct,
    x: &[f32],
    os: Shape,
    w: &[f32],
    bias: &[f32],
    at: Band,
    acc: &mut [f32],
    out: &OutPtr,
) {
    let (y0, y1) = at.rows;
    // Floats between neighbouring positions, and between output rows.
    let unit = if d.blocked { LANES } else { 1 };
    let (step, row_step) = (conv.sw * unit, conv.sh * d.cols * unit);
    let furthest = (y1.max(1) - 1) * row_step + (os.w - 1) * step + d.taps.iter().max().map_or(0, |&t| t as usize);
    let n_pos = (y1 - y0) * os.w;
    assert!(
        furthest < x.len()
            && w.len() == d.taps.len() * OC_TILE
            && bias.len() == OC_TILE
            && acc.len() >= OC_TILE * n_pos
            && y1 <= os.h
            && at.channel + OC_TILE <= conv.out_c
    );
    // Each row in tiles of at most P positions, of even sizes (13 as 5 + 4 + 4: a tile
    // of one position is bound by its loads); the taps in chunks of even sizes.
    let row_tiles = os.w.div_ceil(P);
    let chunks = d.taps.len().div_ceil(CHUNK_TAPS);
    let mut t0 = 0;
    for c in 0..chunks {
        let nt = (d.taps.len() - t0).div_ceil(chunks - c);
        let taps = &d.taps[t0..t0 + nt];
        let w = &w[t0 * OC_TILE..(t0 + nt) * OC_TILE];
        for oy in y0..y1 {
            let mut ox = 0;
            for r in 0..row_tiles {
                let n = (os.w - ox).div_ceil(row_tiles - r);
                let a = &mut acc[((oy - y0) * os.w + ox) * OC_TILE..][..n * OC_TILE];
                let base = oy * row_step + ox * step;
                // SAFETY: every read is at base + tap + j * step for j < n <= P, at
                // most `furthest`, inside x (asserted); w holds 16 weights per tap and
                // a 16 sums per position (both sliced to size).
                #[cfg(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma"))]
                unsafe {
                    let last = (c + 1 == chunks).then_some((bias, conv.act));
                    let args = (x, base, step, taps, w, a, t0 == 0, last);
                    match n {
                        6 => sums::<6>(args),
                        5 => sums::<5>(args),
                        4 => sums::<4>(args),
                        3 => sums::<3>(args),
                        2 => sums::<2>(args),
                        _ => sums::<1>(args),
                    }
                }
                ox += n;
            }
        }
        t0 += nt;
    }
    // The sums (bias and activation added by the last chunk) to CHW: positions
    // y0 * ow .. y1 * ow of the tile's 16 planes.
    let p0 = y0 * os.w;
    if at.blocked {
        // Blocked: the tile's two blocks of eight channels, each `[position][8]` from
        // its channels' first plane on.
        // SAFETY: as below; blocks channel / 8 and channel / 8 + 1, positions p0 ..
        // p0 + n_pos.
        let (b0, b1) =
            unsafe { (out.0.add(at.channel * os.plane() + p0 * 8), out.0.add((at.channel + 8) * os.plane() + p0 * 8)) };
        for (p, a) in acc[..OC_TILE * n_pos].chunks_exact(OC_TILE).enumerate() {
            // SAFETY: position p < n_pos of each block, as above.
            unsafe {
                std::ptr::copy_nonoverlapping(a.as_ptr(), b0.add(p * 8), 8);
                std::ptr::copy_nonoverlapping(a.as_ptr().add(8), b1.add(p * 8), 8);
            }
        }
        return;
    }
    // SAFETY: the item owns these positions of these channels (its tile and band,
    // disjoint from every other item's), inside the output of os.len() floats
    // (asserted by the caller and above).
    unsafe { to_planes(&acc[..OC_TILE * n_pos], n_pos, out.0.add(at.channel * os.plane() + p0), os.plane()) };
}

/// `acc` (`[n][16]`) into 16 rows of `n` floats, `ld` apart, at `dst`.
///
/// # Safety
/// `dst + c * ld .. + n` must be writable, and written by nobody else, for c < 16.
unsafe fn to_planes(acc: &[f32], n: usize, dst: *mut f32, ld: usize) {
    let mut p = 0;
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    while p + 8 <= n {
        for half in 0..2 {
            // SAFETY: rows p .. p + 8 of acc, channels half * 8 .. + 8 (inside acc);
            // the caller guarantees the destination.
            unsafe {
                crate::simd::transpose_tile(
                    acc.as_ptr().add(p * OC_TILE + half * 8),
                    OC_TILE,
                    dst.add(half * 8 * ld + p),
                    ld,
                )
            };
        }
        p += 8;
    }
    for p in p..n {
        for c in 0..OC_TILE {
            // SAFETY: as the caller guarantees.
            unsafe { *dst.add(c * ld + p) = acc[p * OC_TILE + c] };
        }
    }
}

/// What [`sums`] reads: the padded input, the tile's first position in it, the floats
/// between positions, the chunk's tap offsets and weights, the tile's sums and
/// whether they start from zero; for the last chunk, the bias and activation.
type SumArgs<'a> =
    (&'a [f32], usize, usize, &'a [u32], &'a [f32], &'a mut [f32], bool, Option<(&'a [f32], Activation)>);

/// Adds the chunk's taps for `N` positions and 16 output channels to `acc` (`[N][16]`;
/// sets it when `first`), adding the bias and the activation when `last` gives them.
///
/// # Safety
/// Every `x[base + tap + j * step]` (`j < N`) must lie inside `x`, `w` must hold 16
/// floats per tap and `acc` `N x 16`.
#[cfg(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma"))]
#[inline(always)]
unsafe fn sums<const N: usize>((x, base, step, taps, w, acc, first, last): SumArgs) {
    use std::arch::x86_64::*;
    // SAFETY: the caller guarantees the reads and the stores.
    unsafe {
        let mut a = [[_mm256_setzero_ps(); 2]; N];
        if !first {
            for (j, a) in a.iter_mut().enumerate() {
                a[0] = _mm256_loadu_ps(acc.as_ptr().add(j * OC_TILE));
                a[1] = _mm256_loadu_ps(acc.as_ptr().add(j * OC_TILE + 8));
            }
        }
        let (xb, mut wp) = (x.as_ptr().add(base), w.as_ptr());
        for &t in taps {
            let xk = xb.add(t as usize);
            let w0 = _mm256_loadu_ps(wp);
            let w1 = _mm256_loadu_ps(wp.add(8));
            wp = wp.add(OC_TILE);
            for (j, a) in a.iter_mut().enumerate() {
                let v = _mm256_broadcast_ss(&*xk.add(j * step));
                a[0] = _mm256_fmadd_ps(v, w0, a[0]);
                a[1] = _mm256_fmadd_ps(v, w1, a[1]);
            }
        }
        if let Some((bias, act)) = last {
            let b = [_mm256_loadu_ps(bias.as_ptr()), _mm256_loadu_ps(bias.as_ptr().add(8))];
            let (zero, six) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
            for a in a.iter_mut() {
                for h in 0..2 {
                    let v = _mm256_add_ps(a[h], b[h]);
                    a[h] = match act {
                        Activation::None => v,
                        Activation::Relu => _mm256_max_ps(v, zero),
                        Activation::Relu6 => _mm256_min_ps(_mm256_max_ps(v, zero), six),
                    };
                }
            }
        }
        for (j, a) in a.iter().enumerate() {
            _mm256_storeu_ps(acc.as_mut_ptr().add(j * OC_TILE), a[0]);
            _mm256_storeu_ps(acc.as_mut_ptr().add(j * OC_TILE + 8), a[1]);
        }
    }
}
