//! An inverted-residual block's pointwise expansion and its depthwise convolution, run
//! as one pass, so that the expanded tensor (the block's largest, 4.8 MB in
//! EfficientNet-Lite0's block 1) never goes to memory.
//!
//! The input is cut into strips of rows. For each strip and each group of 16 expanded
//! channels in turn, an AVX2 + FMA microkernel (16 channels by 6 positions, 12
//! accumulators, weights packed at build time) computes the group's channels and
//! stores them, with bias and activation, straight into small ring buffers of padded
//! rows in the depthwise kernel's channel-innermost layout ([`super::depthwise`]);
//! then the group's depthwise output rows whose input rows are all there are computed
//! from the rows just written and go out. Each thread takes whole channel groups (small
//! planes) or a band of output rows with every group (larger ones, where it expands
//! the few input rows its neighbour's band also reads) for the whole layer, so threads
//! never wait for one another inside it.
//!
//! The expansion's sums are the `gemm` crate's, bit for bit: one fused multiply-add
//! chain per output over the input channels from zero (the crate splits no depth below
//! 512, [`MAX_DEPTH`]), then the bias and activation as [`super::ops::apply`] does
//! them; the depthwise sums are the depthwise kernel's own. So fusing changes no
//! result.

use rayon::prelude::*;

use super::conv::{Conv, OutPtr, Shape};
use super::depthwise::{self, LANES, MAX_K};
use super::spec::Activation;

/// Expanded channels per microkernel tile: two vectors, two depthwise blocks.
const GROUP: usize = 2 * LANES;
/// Positions per microkernel tile.
const TILE: usize = 6;
/// The deepest expansion fused: the `gemm` crate sums deeper products in blocks, whose
/// order this kernel would have to follow.
pub(crate) const MAX_DEPTH: usize = 512;
/// Floats of all ring buffers together (512 KiB: this machine's L2).
const RING_FLOATS: usize = 1 << 17;
/// The largest two padded planes computed group by group (32 KiB: L1).
const PLANE_FLOATS: usize = 1 << 13;
/// The largest block input packed whole for the group-by-group order (256 KiB).
const PACK_FLOATS: usize = 1 << 16;
/// The most threads one fused layer uses (each needs its own output row).
const MAX_THREADS: usize = 16;

/// A pointwise convolution's weights packed for the microkernel: `[group][k][16]`
/// (zero past the channels), and its bias padded to whole groups.
#[derive(Debug, Clone)]
pub(crate) struct Expansion {
    channels: usize,
    k: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
    act: Activation,
}

impl Expansion {
    /// Packs pointwise `conv` for fusion, where this CPU runs the microkernel and the
    /// depth is within [`MAX_DEPTH`]; None otherwise.
    pub(crate) fn new(conv: &Conv) -> Option<Expansion> {
        if !available() || !conv.is_pointwise() || conv.groups != 1 || conv.in_c > MAX_DEPTH || conv.in_c == 0 {
            return None;
        }
        let (m, k) = (conv.out_c, conv.in_c);
        let groups = m.div_ceil(GROUP);
        let mut weight = vec![0.0; groups * k * GROUP];
        for c in 0..m {
            for d in 0..k {
                weight[((c / GROUP) * k + d) * GROUP + c % GROUP] = conv.weight[c * k + d];
            }
        }
        let mut bias = vec![0.0; groups * GROUP];
        bias[..m].copy_from_slice(&conv.bias);
        Some(Expansion { channels: m, k, weight, bias, act: conv.act })
    }
}

/// Whether this CPU runs the expansion microkernel.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        crate::cpu::simd() && std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The ring geometry for depthwise `dw` on the expansion `e` of shape `xs`: `(strip
/// rows, ring rows, by group)`.
///
/// Small planes go by group: one group's two blocks are computed whole (their padded
/// planes in L1) before the next, from the block input packed once. Larger planes go
/// by strips of rows for all groups at once, in rings: the rows an output row not yet
/// computed may read span at most `kh - 1` rows before the strip being written, and
/// the last strip comes with up to `kh - 1` rows of bottom padding, so a ring of
/// `strip + 2 kh` padded rows holds them all.
fn rings(e: &Expansion, dw: &Conv, xs: Shape) -> (usize, usize, bool) {
    let os = dw.out_shape(xs);
    let (rows, cols) = depthwise::padded(dw, xs, os);
    if 2 * rows * cols * LANES <= PLANE_FLOATS && xs.plane().next_multiple_of(TILE) * e.k <= PACK_FLOATS {
        return (xs.h, rows, true);
    }
    let blocks = xs.c.div_ceil(LANES);
    let strip = (RING_FLOATS / (blocks * cols * LANES)).saturating_sub(2 * dw.kh).clamp(1, xs.h);
    (strip, (strip + 2 * dw.kh).min(rows), false)
}

/// Floats of one thread's own buffers: an output row, and a strip of the block input
/// packed for the microkernel (`[tile][k][6]`, zero past the strip).
fn per_thread(e: &Expansion, dw: &Conv, es: Shape) -> usize {
    let (strip, _, _) = rings(e, dw, es);
    dw.out_shape(es).w * LANES + (strip * es.w).next_multiple_of(TILE) * e.k
}

/// Scratch floats of the fused layer for expansion `e` of shape `es`: every block's
/// ring (one set per thread where threads may split the rows, [`row_split`]), and each
/// thread's own buffers.
pub(crate) fn scratch_len(e: &Expansion, dw: &Conv, es: Shape) -> usize {
    let (_, ring, by_group) = rings(e, dw, es);
    let (_, cols) = depthwise::padded(dw, es, dw.out_shape(es));
    let groups = es.c.div_ceil(GROUP);
    let sets = if by_group { 1 } else { MAX_THREADS };
    sets * groups * 2 * ring * cols * LANES + MAX_THREADS * per_thread(e, dw, es)
}

/// How many threads split a strip-by-strip layer's output rows between them, each doing
/// every channel group for its rows (None: they split the channel groups, as
/// group-by-group layers do). Rows cost each thread the expansion of the `kh - sh` input
/// rows its neighbour also needs; groups cost every thread packing the whole block input,
/// and the busiest thread a group more where they do not divide (b2 and b3 of
/// EfficientNet-Lite0 have nine for two threads). Rows won or tied on every
/// strip-by-strip layer of EfficientNet-Lite0, alternated in one process at two
/// threads: b1 0.89-0.91x, b2 and b3 0.90-0.92x, b4 level, b5 0.97-0.99x.
fn row_split(os: Shape, threads: usize, by_group: bool) -> Option<usize> {
    let workers = threads.clamp(1, os.h.min(MAX_THREADS));
    (!by_group && workers > 1).then_some(workers)
}

/// Depthwise `dw` of the expansion `e` of CHW `x` (shape `xs`) into `out`: CHW, or
/// blocked (`[block][position][8]`, for [`super::pointwise`]) when `blocked`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward(
    e: &Expansion,
    dw: &Conv,
    x: &[f32],
    xs: Shape,
    out: &mut [f32],
    scratch: &mut [f32],
    threads: usize,
    blocked: bool,
) {
    let es = Shape { c: e.channels, ..xs };
    let os = dw.out_shape(es);
    let (strip, ring, by_group) = rings(e, dw, es);
    let (_, cols) = depthwise::padded(dw, es, os);
    let groups = e.channels.div_ceil(GROUP);
    let per_block = ring * cols * LANES;
    let geo = Geometry { xs, es, os, strip, ring, cols, by_group, blocked };
    let own = per_thread(e, dw, es);
    let out = &mut out[..e.channels * os.plane()];
    let dst = OutPtr(out.as_mut_ptr());
    let split = row_split(os, threads, by_group);
    // Worker w's channel groups and output rows, and the floats of its rings.
    let (workers, per_worker) = match split {
        Some(workers) => (workers, groups),
        None => {
            let workers = threads.clamp(1, groups.min(MAX_THREADS));
            (workers, groups.div_ceil(workers))
        }
    };
    let ring_set = per_worker * 2 * per_block;
    let part = |w: usize| match split {
        Some(_) => (0..groups, os.h * w / workers..os.h * (w + 1) / workers),
        None => (w * per_worker..((w + 1) * per_worker).min(groups), 0..os.h),
    };
    let sets = if by_group { 1 } else { MAX_THREADS };
    let (rings_buf, own_buf) = scratch.split_at_mut(sets * groups * 2 * per_block);
    let rings_buf = &mut rings_buf[..(workers * ring_set).min(groups * 2 * per_block * sets)];
    let own_buf = &mut own_buf[..workers * own];
    let run = |(w, (bb, row)): (usize, (&mut [f32], &mut [f32]))| {
        let (g, r) = part(w);
        if !g.is_empty() && !r.is_empty() {
            worker(e, dw, x, geo, g, r, &dst, bb, row);
        }
    };
    if workers > 1 {
        rings_buf.par_chunks_mut(ring_set).zip(own_buf.par_chunks_mut(own)).enumerate().for_each(run);
    } else {
        run((0, (rings_buf, own_buf)));
    }
}

/// The shapes and ring geometry of one fused layer.
#[derive(Clone, Copy)]
struct Geometry {
    /// Block input, expansion and output shapes.
    xs: Shape,
    es: Shape,
    os: Shape,
    /// Input rows per strip, padded rows per ring, padded columns.
    strip: usize,
    ring: usize,
    cols: usize,
    /// Group by group, each whole, instead of strip by strip.
    by_group: bool,
    /// Output blocked, not CHW.
    blocked: bool,
}

/// Channel groups `groups` of the layer at output rows `out_rows`, top to bottom:
/// `out` is the layer's output (these channels and rows are this thread's alone),
/// `rings` the groups' blocks' rings, `own` this thread's buffers.
#[allow(clippy::too_many_arguments)]
fn worker(
    e: &Expansion,
    dw: &Conv,
    x: &[f32],
    g: Geometry,
    groups: std::ops::Range<usize>,
    out_rows: std::ops::Range<usize>,
    out: &OutPtr,
    rings: &mut [f32],
    own: &mut [f32],
) {
    let (row, pack) = own.split_at_mut(g.os.w * LANES);
    let (pt, pl) = (dw.pad[0], dw.pad[1]);
    let ring_len = g.ring * g.cols * LANES;
    let c_lo = groups.start * GROUP;
    let c_hi = (groups.end * GROUP).min(e.channels);
    // The image rows these output rows read: from the first one's top tap to the last
    // one's bottom tap.
    let first_in = (out_rows.start * dw.sh).saturating_sub(pt).min(g.xs.h);
    let last_in = ((out_rows.end - 1) * dw.sh + dw.kh).saturating_sub(pt).min(g.xs.h);
    let (padded_rows, _) = depthwise::padded(dw, g.es, g.os);
    let mut offsets = [0usize; MAX_K];
    let hw = g.xs.plane();
    if g.by_group {
        // The whole block input, packed once for every group.
        pack_strip(x, hw, 0, hw, e.k, &mut pack[..hw.next_multiple_of(TILE) * e.k]);
    }
    let per_chunk = if g.by_group { 1 } else { groups.len() };
    for chunk in groups.clone().step_by(per_chunk) {
        let chunk = chunk..(chunk + per_chunk).min(groups.end);
        // The chunk's blocks: global (for weights and output) and in the rings.
        let first = (chunk.start - groups.start) * 2;
        let nb = ((chunk.end * GROUP).min(e.channels) - chunk.start * GROUP).div_ceil(LANES);
        let rings = &mut rings[..nb * ring_len];
        // Padding rows and columns read zero: columns are never written, rows are
        // zeroed again where the ring reuses the slot of an image row (below).
        rings.fill(0.0);
        let mut filled = first_in; // image rows in the rings, from first_in
        let mut next = out_rows.start; // next output row
        while next < out_rows.end {
            let rows = g.strip.min(last_in - filled);
            let n = rows * g.xs.w;
            let pack = &mut pack[..n.next_multiple_of(TILE) * e.k];
            if !g.by_group {
                pack_strip(x, hw, filled * g.xs.w, n, e.k, pack);
            }
            let y0 = filled;
            filled += rows;
            // Every output row whose padded rows are in: all rows are, once the image is.
            let mut end = next;
            while end < out_rows.end && (filled == g.xs.h || end * dw.sh + dw.kh <= filled + pt) {
                end += 1;
            }
            // Group by group, its strip and then its output rows, so the depthwise
            // reads rows just written, still in L1 or L2.
            for grp in chunk.clone() {
                let b0 = (grp - chunk.start) * 2;
                let blocks = b0..(b0 + 2).min(nb);
                if rows > 0 {
                    expand_strip(e, pack, g, grp, y0, rows, pt, pl, &mut rings[b0 * ring_len..]);
                }
                if filled == g.xs.h && g.ring < padded_rows {
                    // Bottom padding rows whose ring slots held image rows.
                    for py in g.xs.h + pt..padded_rows {
                        let slot = py % g.ring;
                        for b in blocks.clone() {
                            rings[b * ring_len + slot * g.cols * LANES..][..g.cols * LANES].fill(0.0);
                        }
                    }
                }
                for oy in next..end {
                    for (ky, o) in offsets[..dw.kh].iter_mut().enumerate() {
                        *o = (oy * dw.sh + ky) % g.ring * g.cols;
                    }
                    for b in blocks.clone() {
                        let gb = first + b;
                        let c0 = c_lo + gb * LANES;
                        let nc = LANES.min(c_hi - c0);
                        let (w, bias) = depthwise::block_taps(dw, c0 / LANES);
                        let ring = &rings[b * ring_len..(b + 1) * ring_len];
                        let (plane, ow) = (g.os.plane(), g.os.w);
                        if g.blocked {
                            // Block gb's rows where its eight channels' planes would be.
                            // SAFETY: row oy of block c0 / 8 (inside the output: c0 <
                            // channels, whole blocks when blocked), this thread's alone.
                            let o = unsafe {
                                std::slice::from_raw_parts_mut(out.0.add(c0 * plane + oy * ow * LANES), ow * LANES)
                            };
                            depthwise::output_row(dw, ring, &offsets, ow, w, bias, o);
                        } else {
                            depthwise::output_row(dw, ring, &offsets, ow, w, bias, row);
                            // SAFETY: row oy of channels c0 .. c0 + nc, inside the output
                            // and this thread's alone.
                            unsafe { depthwise::deinterleave_to(row, ow, nc, out.0.add(c0 * plane + oy * ow), plane) };
                        }
                    }
                }
            }
            next = end;
        }
    }
}

/// Positions `p0 .. p0 + n` of the `k` CHW planes of `x` (`hw` apart) as `[tile][k][6]`,
/// zero past `n`: the microkernel then reads each depth step's six inputs from one
/// place, and the tiles one after another, instead of striding across the planes.
fn pack_strip(x: &[f32], hw: usize, p0: usize, n: usize, k: usize, pack: &mut [f32]) {
    let tiles = n.div_ceil(TILE);
    for d in 0..k {
        let src = &x[d * hw + p0..d * hw + p0 + n];
        for t in 0..tiles {
            let dst = &mut pack[(t * k + d) * TILE..(t * k + d + 1) * TILE];
            let from = &src[t * TILE..((t + 1) * TILE).min(n)];
            dst[..from.len()].copy_from_slice(from);
            dst[from.len()..].fill(0.0);
        }
    }
}

/// Expanded channels of group `grp` at image rows `y0 .. y0 + rows` (packed in
/// `pack`) into the rings of its two blocks (`rings` starts at the first).
#[allow(clippy::too_many_arguments)]
fn expand_strip(
    e: &Expansion,
    pack: &[f32],
    g: Geometry,
    grp: usize,
    y0: usize,
    rows: usize,
    pt: usize,
    pl: usize,
    rings: &mut [f32],
) {
    let ring_len = g.ring * g.cols * LANES;
    let two = (e.channels - grp * GROUP) > LANES;
    let need = if two { 2 * ring_len } else { ring_len };
    let w = g.xs.w;
    assert!(
        rings.len() >= need
            && pack.len() >= (rows * w).next_multiple_of(TILE) * e.k
            && e.weight.len() >= (grp + 1) * e.k * GROUP
            && e.bias.len() >= (grp + 1) * GROUP
    );
    let wt = &e.weight[grp * e.k * GROUP..(grp + 1) * e.k * GROUP];
    let bias = &e.bias[grp * GROUP..(grp + 1) * GROUP];
    let at = Place { w, rows, first_slot: (y0 + pt) % g.ring, ring: g.ring, cols: g.cols, pl };
    // SAFETY: the strip's tiles lie inside `pack`, the ring offsets (slot < ring,
    // column < cols) inside the ring(s) written (asserted); the microkernel exists
    // where `Expansion::new` found AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    unsafe {
        avx2::strip(e.k, pack, wt, bias, e.act, at, rings.as_mut_ptr(), if two { ring_len } else { 0 })
    };
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (wt, bias, at, two);
        unreachable!("expansions are fused only on x86-64 with AVX2 and FMA")
    }
}

/// Where a strip's positions land in a ring.
#[derive(Clone, Copy)]
struct Place {
    /// Image width, rows.
    w: usize,
    rows: usize,
    /// The ring slot of the first row, slots in the ring, padded columns, left padding.
    first_slot: usize,
    ring: usize,
    cols: usize,
    pl: usize,
}

#[cfg(target_arch = "x86_64")]
pub(super) mod avx2 {
    use std::arch::x86_64::*;

    use super::{Activation, Place, GROUP, LANES, TILE};

    /// A strip's positions (`at`), six at a time, into the rings (see [`tile`]).
    ///
    /// # Safety
    /// `pack` must hold the strip's tiles (`[tile][k][6]`), every ring offset must be
    /// writable; AVX2 and FMA must be present.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn strip(
        k: usize,
        pack: &[f32],
        w: &[f32],
        bias: &[f32],
        act: Activation,
        at: Place,
        rings: *mut f32,
        second: usize,
    ) {
        let (mut p, end) = (0, at.rows * at.w);
        // The next position's slot and column, counted (a division per position cost
        // as much as a shallow expansion's arithmetic).
        let (mut slot, mut col) = (at.first_slot, 0);
        while p < end {
            let n = TILE.min(end - p);
            let offs: [usize; TILE] = std::array::from_fn(|_| {
                let o = (slot * at.cols + at.pl + col) * LANES;
                col += 1;
                if col == at.w {
                    col = 0;
                    slot += 1;
                    if slot == at.ring {
                        slot = 0;
                    }
                }
                o
            });
            // SAFETY: as the caller guarantees, for positions p .. p + n.
            unsafe { tile(k, pack.as_ptr().add(p * k), w, bias, act, n, &offs, rings, second) };
            p += n;
        }
    }

    /// `a + b` (`a` where `keep` is set) and the activation, as `ops::apply` does them.
    ///
    /// # Safety
    /// AVX2 must be present.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(in crate::cnn) unsafe fn finish(a: __m256, b: __m256, keep: __m256, act: Activation, six: __m256) -> __m256 {
        let zero = _mm256_setzero_ps();
        let v = _mm256_blendv_ps(_mm256_add_ps(a, b), a, keep);
        match act {
            Activation::None => v,
            Activation::Relu => _mm256_max_ps(v, zero),
            Activation::Relu6 => _mm256_min_ps(_mm256_max_ps(v, zero), six),
        }
    }

    /// `n` (<= 6) positions of 16 expanded channels: `x` points at their packed tile
    /// (`[k][6]`, zero past `n`); `w` is `[k][16]`. Stores position
    /// i's first 8 channels at `rings + offs[i]`, the next 8 at `rings + second +
    /// offs[i]` (when `second` > 0).
    ///
    /// # Safety
    /// `x[d * hw + i]` must be readable for d < k, i < n; the stores must lie inside
    /// the caller's rings; AVX2 and FMA must be present.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile(
        k: usize,
        x: *const f32,
        w: &[f32],
        bias: &[f32],
        act: Activation,
        n: usize,
        offs: &[usize; TILE],
        rings: *mut f32,
        second: usize,
    ) {
        // SAFETY (whole body): as the caller guarantees.
        unsafe {
            let w = w.as_ptr();
            let mut acc = [[_mm256_setzero_ps(); 2]; TILE];
            for d in 0..k {
                let w0 = _mm256_loadu_ps(w.add(d * GROUP));
                let w1 = _mm256_loadu_ps(w.add(d * GROUP + LANES));
                let xd = x.add(d * TILE);
                for (i, acc) in acc.iter_mut().enumerate() {
                    let v = _mm256_broadcast_ss(&*xd.add(i));
                    acc[0] = _mm256_fmadd_ps(w0, v, acc[0]);
                    acc[1] = _mm256_fmadd_ps(w1, v, acc[1]);
                }
            }
            let zero = _mm256_setzero_ps();
            let six = _mm256_set1_ps(6.0);
            let halves = if second > 0 { 2 } else { 1 };
            for h in 0..halves {
                let b = _mm256_loadu_ps(bias.as_ptr().add(h * LANES));
                // As `ops::apply`: without an activation, a zero bias is not added (x + 0
                // would turn -0 into +0).
                let keep = if act == Activation::None { _mm256_cmp_ps::<_CMP_EQ_OQ>(b, zero) } else { zero };
                for (i, acc) in acc.iter().enumerate().take(n) {
                    _mm256_storeu_ps(rings.add(h * second + offs[i]), finish(acc[h], b, keep, act, six));
                }
            }
        }
    }
}
