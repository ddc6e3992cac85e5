//! A pointwise convolution that reads its input blocked (`[block][position][8]`, eight
//! channels innermost), as the depthwise layer before it hands it over (fused with
//! its expansion, [`super::fused`], or alone, [`super::depthwise`]): an
//! inverted-residual block's projection. The depthwise output then skips its
//! transposes back to CHW, and the product reads eight channels of a position in one
//! place instead of striding across the planes. (A stem hands its output to the
//! depthwise layer after it blocked the same way: [`super::direct`].) Where the
//! block's residual sum alone reads the projection, it is added here, per chunk while
//! the chunk's output is in L1, and the sum's own pass over three planes goes.
//!
//! An AVX2 + FMA register tile of 16 output channels by 6 positions (or 8 by 12, for
//! the last 8 channels of 24 or 40), 12 accumulators, sums one fused multiply-add
//! chain per output over the input channels in order from zero, as the `gemm` crate
//! does for depths up to 512 ([`super::fused::MAX_DEPTH`]); the bias and activation
//! follow as [`super::ops::apply`] does them. So the result is the unblocked layer's.

use rayon::prelude::*;

use super::conv::{Conv, OutPtr, Shape};
use super::depthwise::LANES;
use super::spec::Activation;

/// The most positions per chunk: a multiple of both tiles' widths.
const CHUNK: usize = 96;
/// Input floats per chunk (64 KiB).
const CHUNK_INPUT: usize = 1 << 14;
/// The most threads one layer uses (each needs its own chunk buffer).
const MAX_THREADS: usize = 16;

/// A pointwise convolution's weights packed for the tiles: per tile of 16 (or 8)
/// output channels, `[k][16]` (or `[k][8]`), and its bias padded to whole blocks.
#[derive(Debug, Clone)]
pub(crate) struct Blocked {
    m: usize,
    k: usize,
    /// Tiles: (first output channel, vectors of 8 channels: 2 or 1).
    tiles: Vec<(usize, usize)>,
    weight: Vec<f32>,
    bias: Vec<f32>,
    act: Activation,
}

impl Blocked {
    /// Packs pointwise `conv` for a blocked input, where this CPU runs the tiles, the
    /// channels come in whole blocks of 8 and the depth is within the fused one's.
    pub(crate) fn new(conv: &Conv) -> Option<Blocked> {
        if !super::fused::available()
            || !conv.is_pointwise()
            || conv.groups != 1
            || conv.in_c % LANES != 0
            || conv.out_c % LANES != 0
            || conv.in_c > super::fused::MAX_DEPTH
        {
            return None;
        }
        let (m, k) = (conv.out_c, conv.in_c);
        let tiles: Vec<(usize, usize)> = (0..m).step_by(16).map(|c0| (c0, if m - c0 >= 16 { 2 } else { 1 })).collect();
        let mut weight = Vec::with_capacity(m * k);
        for &(c0, v) in &tiles {
            for d in 0..k {
                weight.extend((c0..c0 + v * LANES).map(|c| conv.weight[c * k + d]));
            }
        }
        Some(Blocked { m, k, tiles, weight, bias: conv.bias.clone(), act: conv.act })
    }

    /// Scratch floats: per thread, a chunk's sums and a short tile's input.
    pub(crate) fn scratch_len(&self) -> usize {
        MAX_THREADS * self.own()
    }

    /// Floats of one thread's buffers.
    fn own(&self) -> usize {
        CHUNK * self.m + 12 * self.k
    }
}

/// `p` of blocked `x` (shape `xs`, channels in whole blocks of 8) into CHW `out`, plus
/// CHW `residual` where given (a residual sum fused into the projection).
pub(crate) fn forward(
    p: &Blocked,
    x: &[f32],
    xs: Shape,
    out: &mut [f32],
    scratch: &mut [f32],
    threads: usize,
    residual: Option<&[f32]>,
) {
    let plane = xs.plane();
    assert!(xs.c == p.k && x.len() >= xs.len() && out.len() >= p.m * plane);
    assert!(residual.is_none_or(|r| r.len() >= p.m * plane));
    // Even shares of the positions (a 14 x 14 plane in chunks of 96 left one of two
    // threads 4 positions), each in chunks whose input stays in L1 and L2 while every
    // tile reads it: 96 positions for shallow inputs, 24 for 672 channels.
    let workers = threads.clamp(1, plane.div_ceil(12).min(MAX_THREADS));
    let size = (CHUNK_INPUT / p.k).clamp(12, CHUNK) / 12 * 12;
    let own = p.own();
    let dst = OutPtr(out.as_mut_ptr());
    let run = |(w, buf): (usize, &mut [f32])| {
        let (from, to) = (plane * w / workers, plane * (w + 1) / workers);
        for p0 in (from..to).step_by(size) {
            chunk(p, x, plane, p0, size.min(to - p0), buf, &dst, residual);
        }
    };
    let scratch = &mut scratch[..workers * own];
    if workers > 1 {
        scratch.par_chunks_mut(own).enumerate().for_each(run);
    } else {
        run((0, scratch));
    }
}

/// Positions `p0 .. p0 + n` of every output channel: the tiles into `buf`
/// (`[position][m]`, then a tail tile's input), then to CHW, plus `residual`'s.
#[allow(clippy::too_many_arguments)]
fn chunk(
    p: &Blocked,
    x: &[f32],
    plane: usize,
    p0: usize,
    n: usize,
    buf: &mut [f32],
    out: &OutPtr,
    residual: Option<&[f32]>,
) {
    let (sums, tail) = buf.split_at_mut(CHUNK * p.m);
    assert!(n > 0 && n <= CHUNK && p0 + n <= plane && x.len() >= p.k * plane && tail.len() >= p.k * 12);
    let mut w_at = 0;
    for &(c0, v) in &p.tiles {
        let w = &p.weight[w_at..w_at + p.k * v * LANES];
        w_at += p.k * v * LANES;
        let bias = &p.bias[c0..c0 + v * LANES];
        let step = if v == 2 { 6 } else { 12 };
        let mut i = 0;
        while i < n {
            let keep = step.min(n - i);
            // A full tile reads its positions in place; a short one (the chunk's end)
            // from a copy padded with zeros, so no read goes past the input.
            let (src, block) = if keep == step {
                (&x[(p0 + i) * LANES..], plane * LANES)
            } else {
                for b in 0..p.k / LANES {
                    let from = &x[(b * plane + p0 + i) * LANES..][..keep * LANES];
                    let to = &mut tail[b * step * LANES..(b + 1) * step * LANES];
                    to[..keep * LANES].copy_from_slice(from);
                    to[keep * LANES..].fill(0.0);
                }
                (&tail[..], step * LANES)
            };
            assert!(src.len() >= (p.k / LANES - 1) * block + step * LANES);
            // SAFETY: every read is src[b * block + j * 8 + l] for b < k / 8, j < step,
            // l < 8: inside src (asserted); w holds k * v * 8 weights, bias v * 8, and
            // the stores go to positions i .. i + keep <= n of sums, channels c0 .. c0 +
            // v * 8 <= m (asserted). The tiles exist where `Blocked::new` found AVX2
            // and FMA.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                let at = sums.as_mut_ptr().add(i * p.m + c0);
                if v == 2 {
                    avx2::tile::<2, 6>(p.k, src.as_ptr(), block, w, bias, p.act, at, p.m, keep)
                } else {
                    avx2::tile::<1, 12>(p.k, src.as_ptr(), block, w, bias, p.act, at, p.m, keep)
                }
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                let _ = (src, block, w, bias);
                unreachable!("blocked inputs are made only on x86-64 with AVX2 and FMA")
            }
            i += step;
        }
    }
    // To CHW: 8 x 8 transposes, the last positions one by one.
    let mut q = 0;
    #[cfg(target_arch = "x86_64")]
    while q + 8 <= n {
        for ob in 0..p.m / LANES {
            // SAFETY: positions q .. q + 8 of sums, channels ob * 8 .. + 8 (inside);
            // rows ob * 8 .. + 8 of the output at positions p0 + q .. + 8: this chunk's,
            // written by no other thread, inside out (m planes, asserted by the caller).
            unsafe {
                crate::simd::transpose_tile(
                    sums.as_ptr().add(q * p.m + ob * LANES),
                    p.m,
                    out.0.add(ob * LANES * plane + p0 + q),
                    plane,
                )
            };
        }
        q += 8;
    }
    for q in q..n {
        for c in 0..p.m {
            // SAFETY: as above, position p0 + q of channel c.
            unsafe { *out.0.add(c * plane + p0 + q) = sums[q * p.m + c] };
        }
    }
    // The residual, while this chunk of the output is in L1.
    if let Some(r) = residual {
        for c in 0..p.m {
            let at = c * plane + p0;
            // SAFETY: positions p0 .. p0 + n of channel c, written above by this thread
            // alone.
            let o = unsafe { std::slice::from_raw_parts_mut(out.0.add(at), n) };
            o.iter_mut().zip(&r[at..at + n]).for_each(|(o, r)| *o += r);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Activation, LANES};

    /// `keep` (<= N) positions of `V` x 8 output channels: input channel `d` of
    /// position `j` is at `x + (d / 8) * block + j * 8 + d % 8`; `w` is `[k][V * 8]`.
    /// Position j's sums, with bias and activation, go to `out + j * ld`.
    ///
    /// # Safety
    /// Every read and store so described must be inside the caller's buffers; AVX2 and
    /// FMA must be present.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn tile<const V: usize, const N: usize>(
        k: usize,
        x: *const f32,
        block: usize,
        w: &[f32],
        bias: &[f32],
        act: Activation,
        out: *mut f32,
        ld: usize,
        keep: usize,
    ) {
        // SAFETY (whole body): as the caller guarantees.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); V]; N];
            let mut wp = w.as_ptr();
            for b in 0..k / LANES {
                let xb = x.add(b * block);
                for l in 0..LANES {
                    let wv: [__m256; V] = std::array::from_fn(|h| _mm256_loadu_ps(wp.add(h * LANES)));
                    wp = wp.add(V * LANES);
                    for (j, acc) in acc.iter_mut().enumerate() {
                        let v = _mm256_broadcast_ss(&*xb.add(j * LANES + l));
                        for h in 0..V {
                            acc[h] = _mm256_fmadd_ps(wv[h], v, acc[h]);
                        }
                    }
                }
            }
            let zero = _mm256_setzero_ps();
            let six = _mm256_set1_ps(6.0);
            for h in 0..V {
                let b = _mm256_loadu_ps(bias.as_ptr().add(h * LANES));
                // As `ops::apply`: without an activation, a zero bias is not added (x + 0
                // would turn -0 into +0).
                let skip = if act == Activation::None { _mm256_cmp_ps::<_CMP_EQ_OQ>(b, zero) } else { zero };
                for (j, acc) in acc.iter().enumerate().take(keep) {
                    _mm256_storeu_ps(
                        out.add(j * ld + h * LANES),
                        super::super::fused::avx2::finish(acc[h], b, skip, act, six),
                    );
                }
            }
        }
    }
}
