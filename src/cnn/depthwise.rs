//! Depthwise convolution over blocks of eight channels (NCHW8c inside the kernel).
//!
//! Each block of eight channels is transposed into a zero-padded, channel-innermost
//! buffer (`[row][col][8]`), so one vector holds one position of all eight channels:
//! a tap is a multiply and an add of whole vectors at any stride, with no per-channel
//! padding, copies or loop overhead (which dominated the small, late layers when the
//! kernel vectorised along a channel's rows), and the result is transposed back.
//!
//! Every output is `((0 + w0 x0) + w1 x1) + ...` over the taps in row-major order,
//! padding taps included, then `+ bias` and the activation: exactly the sums of the
//! previous, per-channel kernel, so recognition results do not move.

use rayon::prelude::*;

use super::conv::{Conv, OutPtr, Shape};
use super::spec::Activation;

pub use super::conv::LANES;

/// The most threads a depthwise layer uses (each needs its own buffer).
const MAX_THREADS: usize = 16;

/// The padded buffer's geometry for input `x`: `(rows, cols)`.
pub(super) fn padded(conv: &Conv, x: Shape, o: Shape) -> (usize, usize) {
    let rows = ((o.h - 1) * conv.sh + conv.kh).max(x.h + conv.pad[0]);
    let cols = ((o.w - 1) * conv.sw + conv.kw).max(x.w + conv.pad[1]);
    (rows, cols)
}

/// Floats of one thread's buffers: a ring of `kh` padded input rows and an output row.
fn per_thread(conv: &Conv, x: Shape) -> usize {
    let o = conv.out_shape(x);
    let (_, cols) = padded(conv, x, o);
    (conv.kh * cols + o.w) * LANES
}

/// Scratch floats a depthwise layer needs.
pub(crate) fn scratch_len(conv: &Conv, x: Shape) -> usize {
    per_thread(conv, x) * conv.out_shape(x).h.min(MAX_THREADS)
}

/// Where a layer's input comes from and its output goes: CHW, or blocked
/// (`[block][position][8]`, see [`super::pointwise`]).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct BlockedIo {
    pub input: bool,
    pub output: bool,
}

/// Runs depthwise `conv` on `x` into `out`, bands of output rows spread over up to
/// `threads` threads; input and output CHW, or blocked as `layout` says (whole blocks of
/// 8 channels only).
///
/// Each thread takes a band of rows with every channel block, not whole blocks: a band
/// reads only its own input rows (and the `kh - sh` next to it), where the layer before
/// wrote them when it too split by rows or positions (the stem, a projection), and the
/// projection after reads the band's positions where they were written. On two cores
/// that the host keeps apart, every value one thread writes and the other reads crosses
/// between them.
pub(crate) fn forward(
    conv: &Conv,
    x: &[f32],
    xs: Shape,
    out: &mut [f32],
    scratch: &mut [f32],
    threads: usize,
    layout: BlockedIo,
) {
    assert!(!(layout.input || layout.output) || xs.c % LANES == 0, "blocked layers have whole blocks of 8 channels");
    let os = conv.out_shape(xs);
    let blocks = xs.c.div_ceil(LANES);
    let per = per_thread(conv, xs);
    let workers = threads.clamp(1, os.h.min(MAX_THREADS));
    let out = &mut out[..xs.c * os.plane()];
    let dst = OutPtr(out.as_mut_ptr());
    let run = |(w, buf): (usize, &mut [f32])| {
        let (inp, acc) = buf.split_at_mut(per - os.w * LANES);
        // The padding columns stay zero from block to block: only the interior of a
        // row is rewritten.
        inp.fill(0.0);
        let rows = os.h * w / workers..os.h * (w + 1) / workers;
        for b in 0..blocks {
            block(conv, x, xs, b * LANES, &dst, os, rows.clone(), inp, acc, layout);
        }
    };
    let scratch = &mut scratch[..per * workers];
    if workers > 1 {
        scratch.par_chunks_mut(per).enumerate().for_each(run);
    } else {
        run((0, scratch));
    }
}

/// Channels `c0 .. c0 + 8` (fewer at the end) at output rows `out_rows`, into `out`
/// (these rows of these channels are this thread's alone). Input rows are interleaved
/// as the output rows come to need them, into a ring of `kh` padded rows (padded row r
/// in slot r % kh: an output row reads kh consecutive rows), and each output row goes
/// back to CHW as soon as it is done, so both are still in L1 when read again, whatever
/// the size of the plane. (A whole padded plane, 416 KB for EfficientNet's b0, went
/// through L2 and back to memory for every block.)
#[allow(clippy::too_many_arguments)]
fn block(
    conv: &Conv,
    x: &[f32],
    xs: Shape,
    c0: usize,
    out: &OutPtr,
    os: Shape,
    out_rows: std::ops::Range<usize>,
    inp: &mut [f32],
    acc: &mut [f32],
    layout: BlockedIo,
) {
    let nc = LANES.min(xs.c - c0);
    let (_, cols) = padded(conv, xs, os);
    let (pt, pl) = (conv.pad[0], conv.pad[1]);
    let src = &x[c0 * xs.plane()..(c0 + nc) * xs.plane()];
    let (w, bias) = block_taps(conv, c0 / LANES);
    let row = &mut acc[..os.w * LANES];
    let kh = conv.kh;
    // The padded row each slot holds (none yet for this block).
    let mut held = [usize::MAX; MAX_K];
    let mut rows = [0usize; MAX_K];
    for oy in out_rows {
        // Output row oy reads padded rows oy * sh .. oy * sh + kh.
        for (ky, r) in rows[..kh].iter_mut().enumerate() {
            let pr = oy * conv.sh + ky;
            let slot = pr % kh;
            *r = slot * cols;
            if held[slot] == pr {
                continue;
            }
            held[slot] = pr;
            let dst = &mut inp[(slot * cols + pl) * LANES..][..xs.w * LANES];
            match pr.checked_sub(pt).filter(|&y| y < xs.h) {
                // The block's eight planes are its rows of eight channels.
                Some(y) if layout.input => dst.copy_from_slice(&src[y * xs.w * LANES..(y + 1) * xs.w * LANES]),
                Some(y) => interleave(src, xs.plane(), y * xs.w, xs.w, nc, dst),
                None => dst.fill(0.0),
            }
        }
        if layout.output {
            // SAFETY: row oy of block c0 / 8 (whole blocks when blocked), inside the
            // output and this thread's alone.
            let o =
                unsafe { std::slice::from_raw_parts_mut(out.0.add(c0 * os.plane() + oy * os.w * LANES), os.w * LANES) };
            output_row(conv, inp, &rows, os.w, w, bias, o);
        } else {
            output_row(conv, inp, &rows, os.w, w, bias, row);
            // SAFETY: row oy of channels c0 .. c0 + nc, inside the output and this
            // thread's alone.
            unsafe { deinterleave_to(row, os.w, nc, out.0.add(c0 * os.plane() + oy * os.w), os.plane()) };
        }
    }
}

/// The tallest kernel (rows) of the direct kernel.
pub(super) const MAX_K: usize = super::conv::MAX_TAPS;

/// A depthwise convolution's weights and bias as vectors over blocks of 8 channels,
/// packed once when the network is built: per block, one vector per tap, then the
/// bias (missing lanes zero).
pub(super) fn pack_taps(conv: &Conv) -> Vec<[f32; LANES]> {
    let kk = conv.kh * conv.kw;
    let mut taps = vec![[0f32; LANES]; conv.out_c.div_ceil(LANES) * (kk + 1)];
    for c in 0..conv.out_c {
        let block = &mut taps[c / LANES * (kk + 1)..][..kk + 1];
        for (t, v) in block[..kk].iter_mut().enumerate() {
            v[c % LANES] = conv.weight[c * kk + t];
        }
        block[kk][c % LANES] = conv.bias[c];
    }
    taps
}

/// Block `b`'s tap weights (vectors of 8, one after another) and bias.
pub(super) fn block_taps(conv: &Conv, b: usize) -> (&[f32], &[f32; LANES]) {
    let kk = conv.kh * conv.kw;
    let block = &conv.taps[b * (kk + 1)..(b + 1) * (kk + 1)];
    (block[..kk].as_flattened(), &block[kk])
}

/// One output row (`ow` positions, with bias and activation) into `row`, as
/// `[position][8]`; `w` holds the taps' weights as vectors of 8, one after another;
/// `rows[ky]` is where (in positions of `inp`) the padded input row
/// of tap row `ky` starts (for `ky < kh`).
pub(super) fn output_row(
    conv: &Conv,
    inp: &[f32],
    rows: &[usize; MAX_K],
    ow: usize,
    w: &[f32],
    bias: &[f32; LANES],
    row: &mut [f32],
) {
    let furthest = rows[..conv.kh].iter().copied().max().unwrap_or(0) + (ow - 1) * conv.sw + conv.kw;
    assert!(
        conv.kh <= MAX_K
            && w.len() >= conv.kh * conv.kw * LANES
            && furthest * LANES <= inp.len()
            && ow * LANES <= row.len()
    );
    // SAFETY: every position a tap of this row reads lies below `furthest` (asserted
    // against inp), every store below ow (asserted against row).
    unsafe {
        // Square 3x3 and 5x5 kernels (every depthwise layer of MobileNets and
        // EfficientNets) with their taps unrolled at compile time.
        match (crate::cpu::simd(), conv.kh, conv.kw) {
            (true, 3, 3) => row_of::<3, true>(conv, inp, rows, ow, w, bias, row),
            (true, 5, 5) => row_of::<5, true>(conv, inp, rows, ow, w, bias, row),
            (true, _, _) => row_of::<0, true>(conv, inp, rows, ow, w, bias, row),
            (false, _, _) => row_of::<0, false>(conv, inp, rows, ow, w, bias, row),
        }
    }
}

/// [`output_row`] for a K x K kernel (K > 0) or any (K = 0), on the SIMD kernel or
/// the portable one.
///
/// # Safety
/// As checked by [`output_row`].
#[inline(always)]
unsafe fn row_of<const K: usize, const SIMD: bool>(
    conv: &Conv,
    inp: &[f32],
    rows: &[usize; MAX_K],
    ow: usize,
    w: &[f32],
    bias: &[f32; LANES],
    row: &mut [f32],
) {
    let mut ox = 0;
    // SAFETY (the calls): the caller's bounds cover every position of the row.
    unsafe {
        // Eight positions at a time: eight independent add chains, enough to hide the
        // adds' latency; then four and one for the rest of the row.
        while ox + 8 <= ow {
            taps::<8, K, SIMD>(conv, inp, rows, ox, w, bias, row);
            ox += 8;
        }
        while ox + 4 <= ow {
            taps::<4, K, SIMD>(conv, inp, rows, ox, w, bias, row);
            ox += 4;
        }
        while ox < ow {
            taps::<1, K, SIMD>(conv, inp, rows, ox, w, bias, row);
            ox += 1;
        }
    }
}

/// `P` outputs from column `ox`, written (with bias and activation) into `row` at `ox`.
///
/// # Safety
/// Positions `rows[ky] + (ox + P - 1) * sw + kw` must lie inside `inp` (in vectors of
/// 8), and `ox + P` inside `row`.
#[inline(always)]
unsafe fn taps<const P: usize, const K: usize, const SIMD: bool>(
    conv: &Conv,
    inp: &[f32],
    rows: &[usize; MAX_K],
    ox: usize,
    w: &[f32],
    bias: &[f32; LANES],
    row: &mut [f32],
) {
    let (kh, kw) = if K > 0 { (K, K) } else { (conv.kh, conv.kw) };
    let sw = conv.sw;
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    // SAFETY: the caller guarantees the reads and stores; AVX is enabled at compile
    // time.
    if SIMD {
        unsafe {
            use std::arch::x86_64::*;
            // Explicit vectors: left to itself the compiler vectorises across the P
            // positions (gathers and shuffles) instead of across the channels.
            let inp = inp.as_ptr();
            let mut a = [_mm256_setzero_ps(); P];
            for (ky, &r) in rows[..kh].iter().enumerate() {
                let base = r + ox * sw;
                for kx in 0..kw {
                    let wv = _mm256_loadu_ps(w.as_ptr().add((ky * kw + kx) * LANES));
                    for (p, a) in a.iter_mut().enumerate() {
                        let v = _mm256_loadu_ps(inp.add((base + p * sw + kx) * LANES));
                        *a = _mm256_add_ps(*a, _mm256_mul_ps(wv, v));
                    }
                }
            }
            let (b, zero, six) = (_mm256_loadu_ps(bias.as_ptr()), _mm256_setzero_ps(), _mm256_set1_ps(6.0));
            for (p, a) in a.iter().enumerate() {
                let v = _mm256_add_ps(*a, b);
                let v = match conv.act {
                    Activation::None => v,
                    Activation::Relu => _mm256_max_ps(v, zero),
                    Activation::Relu6 => _mm256_min_ps(_mm256_max_ps(v, zero), six),
                };
                _mm256_storeu_ps(row.as_mut_ptr().add((ox + p) * LANES), v);
            }
        }
        return;
    }
    // The portable kernel: the same sums in the same order, so the same bits.
    {
        let mut a = [[0f32; LANES]; P];
        for (ky, &r) in rows[..kh].iter().enumerate() {
            let base = r + ox * sw;
            for kx in 0..kw {
                let wv = &w[(ky * kw + kx) * LANES..][..LANES];
                for (p, a) in a.iter_mut().enumerate() {
                    let at = (base + p * sw + kx) * LANES;
                    for (c, (a, &v)) in a.iter_mut().zip(&inp[at..at + LANES]).enumerate() {
                        *a += wv[c] * v;
                    }
                }
            }
        }
        let dst = &mut row[ox * LANES..(ox + P) * LANES];
        for (d, a) in dst.chunks_exact_mut(LANES).zip(&a) {
            for c in 0..LANES {
                let v = a[c] + bias[c];
                d[c] = match conv.act {
                    Activation::None => v,
                    Activation::Relu => v.max(0.0),
                    Activation::Relu6 => v.clamp(0.0, 6.0),
                };
            }
        }
    }
}

/// Positions `at .. at + n` of `nc` channel planes (`plane` apart in `src`) into
/// `dst` as `[position][8]`.
pub(super) fn interleave(src: &[f32], plane: usize, at: usize, n: usize, nc: usize, dst: &mut [f32]) {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    if nc == LANES && n >= 8 && crate::cpu::simd() {
        assert!(7 * plane + at + n <= src.len() && n * LANES <= dst.len());
        // Tiles of eight positions; the last one ends at n, overlapping the one before
        // (it writes the same values again).
        for i in (0..n - 7).step_by(8).chain(std::iter::once(n - 8)) {
            // SAFETY: eight rows of eight floats at src[at + i + c * plane], an 8 x 8
            // block of dst from i * 8: inside both (asserted, i + 8 <= n).
            unsafe {
                crate::simd::transpose_tile(src.as_ptr().add(at + i), plane, dst.as_mut_ptr().add(i * LANES), LANES)
            };
        }
        return;
    }
    for p in 0..n {
        for c in 0..nc {
            dst[p * LANES + c] = src[c * plane + at + p];
        }
    }
}

/// The inverse of [`interleave`]: `n` positions of `src` into `nc` rows at `dst`,
/// `plane` apart (through a pointer: other threads write the rows between them).
///
/// # Safety
/// `dst + c * plane + p` for c < nc, p < n must be writable, and written by no other
/// thread meanwhile.
pub(super) unsafe fn deinterleave_to(src: &[f32], n: usize, nc: usize, dst: *mut f32, plane: usize) {
    assert!(src.len() >= n * LANES && nc <= LANES);
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    if nc == LANES && n >= 8 && crate::cpu::simd() {
        for i in (0..n - 7).step_by(8).chain(std::iter::once(n - 8)) {
            // SAFETY: an 8 x 8 block of src from i * 8 (inside, asserted); eight rows of
            // eight floats at dst + i + c * plane, as the caller guarantees (i + 8 <= n).
            unsafe { crate::simd::transpose_tile(src.as_ptr().add(i * LANES), LANES, dst.add(i), plane) };
        }
        return;
    }
    for p in 0..n {
        for c in 0..nc {
            // SAFETY: as the caller guarantees.
            unsafe { *dst.add(c * plane + p) = src[p * LANES + c] };
        }
    }
}
