//! The regions stage: CAMAL's "regional attentions" on one layer's activations
//! (METHOD.md 1.3).
//!
//! Per channel, activations are quantised (`q = trunc(scale * F)`, background below 1)
//! and each maximal 8-connected set of equal `q` is a region. Regions of all channels
//! are ranked by energy (mean activation), stable on ties (channel, then raster order
//! of the first pixel), and the top N kept. A region's descriptor is the sum over its
//! bounding box of the layer's K-dim activation vectors.
//!
//! Speed comes from labelling only what can reach the top N. A region's pixels share
//! one `q`, so every pixel of a region with `q >= T` has a larger activation than any
//! pixel of a region with `q < T`, and so a larger energy: the top N are the top N of
//! the regions with `q >= T` whenever there are at least N of those. Each channel holds
//! a region at its own maximum `q`, so T = the N-th largest channel maximum guarantees
//! that; pixels below T are background, channels whose maximum is below T are skipped.
//! [`RegionExtractor::extract_all`] labels everything (the reference's full region
//! count, for tests and statistics); the selected regions are the same.

use crate::cnn::Shape;

/// One region of one channel. Equality ignores the internal ranking key.
#[derive(Debug, Clone, Copy)]
pub struct Region {
    /// Mean of the (unscaled) activations of the region's pixels.
    pub energy: f32,
    pub channel: u32,
    /// `(row0, col0, row1, col1)`, end-exclusive.
    pub bbox: [u16; 4],
    /// Position in the pre-sort order; breaks energy ties so the ranking equals a
    /// stable sort.
    order: u32,
}

impl PartialEq for Region {
    fn eq(&self, other: &Self) -> bool {
        (self.energy, self.channel, self.bbox) == (other.energy, other.channel, other.bbox)
    }
}

/// The top-N regions of a layer (their descriptors go to the caller's buffer).
#[derive(Debug, Clone, Default)]
pub struct LayerRegions {
    /// Selected regions, best first (at most N).
    pub regions: Vec<Region>,
    /// How many regions were labelled before selection: all of the layer's with
    /// [`RegionExtractor::extract_all`], those at or above `threshold` otherwise.
    pub total: usize,
    /// The level below which pixels were left unlabelled (1: every region labelled).
    pub threshold: i32,
    pub k: usize,
}

/// Running statistics of one provisional region.
#[derive(Debug, Clone, Copy)]
struct Stats {
    sum: f64,
    count: u32,
    r0: u16,
    c0: u16,
    r1: u16,
    c1: u16,
}

impl Stats {
    const EMPTY: Stats = Stats { sum: 0.0, count: 0, r0: u16::MAX, c0: u16::MAX, r1: 0, c1: 0 };
}

/// Reusable buffers for region extraction: after the first frame, extraction
/// allocates nothing.
#[derive(Debug, Default, Clone)]
pub struct RegionExtractor {
    q: Vec<i32>,
    labels: Vec<u32>,
    parent: Vec<u32>,
    stats: Vec<Stats>,
    all: Vec<Region>,
    /// The layer transposed to `[position][channel]`, so a box's pixels are
    /// contiguous K-vectors.
    hwc: Vec<f32>,
    /// Each channel's maximum level.
    maxima: Vec<i32>,
    scratch: Vec<i32>,
    /// Foreground pixels of the channel being labelled.
    fg: Vec<u32>,
}

impl RegionExtractor {
    pub fn new() -> Self {
        Self::default()
    }

    /// Extracts the top `n` regions of `feat` (CHW, `shape`), quantising `scale * F`,
    /// into `out`, and their descriptors into `descriptors` (`n x shape.c` row-major;
    /// rows past the regions found are zero).
    pub fn extract(
        &mut self,
        feat: &[f32],
        shape: Shape,
        scale: f32,
        n: usize,
        out: &mut LayerRegions,
        descriptors: &mut [f32],
    ) {
        self.extract_with(feat, shape, scale, n, false, out, descriptors);
    }

    /// As [`RegionExtractor::extract`], but labels every region of the layer, so
    /// `out.total` is the layer's full region count (the reference's statistic).
    pub fn extract_all(
        &mut self,
        feat: &[f32],
        shape: Shape,
        scale: f32,
        n: usize,
        out: &mut LayerRegions,
        descriptors: &mut [f32],
    ) {
        self.extract_with(feat, shape, scale, n, true, out, descriptors);
    }

    #[allow(clippy::too_many_arguments)]
    fn extract_with(
        &mut self,
        feat: &[f32],
        shape: Shape,
        scale: f32,
        n: usize,
        all: bool,
        out: &mut LayerRegions,
        descriptors: &mut [f32],
    ) {
        let (h, w, k) = (shape.h, shape.w, shape.c);
        let plane = h * w;
        assert_eq!(feat.len(), k * plane, "feature map does not match its shape");
        assert_eq!(descriptors.len(), n * k, "descriptor buffer is not n x K");
        self.all.clear();
        self.maxima.clear();
        self.maxima.extend(feat.chunks_exact(plane.max(1)).map(|f| quantise(max(f) * scale)));

        // Label in bands of levels from the top down, until the bands hold n regions:
        // all regions at or above a level outrank all below it, and a band's regions
        // never touch another band's (a region's pixels share one level). A band's
        // floor is the m-th largest channel maximum: it holds at least m regions (one
        // per such channel), and m = n guarantees n. How many more it holds depends on
        // the layer (a few per channel on EfficientNet, dozens on CaffeNet), so a
        // small first band measures the regions per channel and the next band's m is
        // aimed with (the square root of) that ratio.
        let (mut hi, mut m) = (i64::MAX, (n / 8).max(1));
        loop {
            let lo = if all || m > k { 1 } else { self.nth_maximum(m).min(hi - 1) as i32 }.max(1);
            for c in 0..k {
                if self.maxima[c] >= lo {
                    self.label_channel(&feat[c * plane..(c + 1) * plane], h, w, scale, lo, hi, c as u32);
                }
            }
            out.threshold = lo;
            let found = self.all.len();
            if lo == 1 || found >= n {
                break;
            }
            hi = lo as i64;
            m = if m >= n {
                k + 1
            } else {
                // Regions per channel grow down the levels, so the measured ratio
                // overshoots: step by its square root.
                let aim = (m as f64 * (n as f64 / found.max(1) as f64).sqrt() * 1.25).ceil() as usize;
                aim.clamp(m + 1, n)
            };
        }
        out.total = self.all.len();

        // Rank by (energy desc, pre-sort order asc): a total order equal to the stable
        // sort the reference uses. Select the top n first so ranking is O(regions).
        let key = |a: &Region, b: &Region| b.energy.total_cmp(&a.energy).then(a.order.cmp(&b.order));
        let keep = n.min(self.all.len());
        if keep < self.all.len() && keep > 0 {
            self.all.select_nth_unstable_by(keep - 1, key);
        }
        self.all.truncate(keep);
        self.all.sort_unstable_by(key);
        out.regions.clear();
        out.regions.extend_from_slice(&self.all);

        self.box_sums(feat, shape, out, descriptors);
    }

    /// The m-th largest channel maximum (1-based m <= K).
    fn nth_maximum(&mut self, m: usize) -> i64 {
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.maxima);
        let (_, &mut v, _) = self.scratch.select_nth_unstable_by(m - 1, |a, b| b.cmp(a));
        v as i64
    }

    /// Labels one channel's regions with levels in `lo..hi` (other pixels are
    /// background) and appends them to `self.all`.
    ///
    /// Two-pass connected-component labelling over the foreground pixels only (they
    /// are few: the bands hold the top of the layer): a raster pass gives provisional
    /// labels from the four already-visited neighbours (W, NW, N, NE) and records
    /// equivalences in a union-find that keeps the smallest label as root; the
    /// smallest provisional label of a component is the one its first pixel created,
    /// so ordering components by root is ordering by first pixel.
    #[allow(clippy::too_many_arguments)]
    fn label_channel(&mut self, f: &[f32], h: usize, w: usize, scale: f32, lo: i32, hi: i64, channel: u32) {
        let n = h * w;
        // Foreground pixels in raster order, from 64-pixel masks (the compare
        // vectorises; the bits are then visited, not the pixels).
        self.fg.clear();
        for (ci, chunk) in f.chunks(64).enumerate() {
            let mut m = 0u64;
            for (j, &v) in chunk.iter().enumerate() {
                let q = quantise(v * scale);
                m |= ((q >= lo && (q as i64) < hi) as u64) << j;
            }
            while m != 0 {
                self.fg.push((ci * 64) as u32 + m.trailing_zeros());
                m &= m - 1;
            }
        }
        if self.fg.is_empty() {
            return;
        }
        // `labels` is all zero between calls (touched entries are reset below); `q`
        // is read only where a label is set.
        if self.labels.len() < n {
            self.labels.resize(n, 0);
            self.q.resize(n, 0);
        }
        let (labels, q, parent) = (&mut self.labels, &mut self.q, &mut self.parent);
        parent.clear();
        parent.push(0);
        fn find(parent: &mut [u32], mut a: u32) -> u32 {
            while parent[a as usize] != a {
                let p = parent[a as usize];
                parent[a as usize] = parent[p as usize];
                a = p;
            }
            a
        }
        for &p in &self.fg {
            let i = p as usize;
            let (y, x) = (i / w, i % w);
            let v = quantise(f[i] * scale);
            q[i] = v;
            let mut label = 0u32;
            let mut join = |j: usize, parent: &mut Vec<u32>| {
                if labels[j] == 0 || q[j] != v {
                    return;
                }
                let r = find(parent, labels[j]);
                if label == 0 {
                    label = r;
                } else if r != label {
                    let (lo, hi) = if r < label { (r, label) } else { (label, r) };
                    parent[hi as usize] = lo;
                    label = lo;
                }
            };
            if x > 0 {
                join(i - 1, parent);
            }
            if y > 0 {
                if x > 0 {
                    join(i - w - 1, parent);
                }
                join(i - w, parent);
                if x + 1 < w {
                    join(i - w + 1, parent);
                }
            }
            if label == 0 {
                label = parent.len() as u32;
                parent.push(label);
            }
            labels[i] = label;
        }
        self.stats.clear();
        self.stats.resize(parent.len(), Stats::EMPTY);
        for &p in &self.fg {
            let i = p as usize;
            let (y, x) = ((i / w) as u16, (i % w) as u16);
            let r = find(parent, labels[i]) as usize;
            labels[i] = 0;
            let st = &mut self.stats[r];
            st.sum += f[i] as f64;
            st.count += 1;
            st.r0 = st.r0.min(y);
            st.c0 = st.c0.min(x);
            st.r1 = st.r1.max(y + 1);
            st.c1 = st.c1.max(x + 1);
        }
        for (l, st) in self.stats.iter().enumerate().skip(1) {
            if parent[l] as usize != l {
                continue;
            }
            // Channel, then root label (made by the first pixel, in raster order):
            // the reference's pre-sort order, whichever channels were skipped.
            let order = channel * (n as u32 + 1) + l as u32;
            self.all.push(Region {
                energy: (st.sum / st.count as f64) as f32,
                channel,
                bbox: [st.r0, st.c0, st.r1, st.c1],
                order,
            });
        }
    }

    /// Writes each selected region's box sum of all channels into `descriptors`.
    ///
    /// The selected regions are small (a few pixels each), so summing a box's
    /// K-vectors directly from a transposed copy of the layer costs less than building
    /// an integral image (and cancels nothing).
    fn box_sums(&mut self, feat: &[f32], shape: Shape, out: &mut LayerRegions, descriptors: &mut [f32]) {
        let (h, w, k) = (shape.h, shape.w, shape.c);
        let plane = h * w;
        out.k = k;
        let found = out.regions.len();
        descriptors[found * k..].fill(0.0);
        if found == 0 {
            return;
        }
        // Every element is overwritten: resize without clearing.
        self.hwc.resize(plane * k, 0.0);
        crate::simd::transpose(feat, k, plane, &mut self.hwc);
        for (reg, row) in out.regions.iter().zip(descriptors.chunks_exact_mut(k)) {
            let [y0, x0, y1, x1] = reg.bbox.map(|v| v as usize);
            let first = (y0 * w + x0) * k;
            row.copy_from_slice(&self.hwc[first..first + k]);
            for y in y0..y1 {
                let span = &self.hwc[(y * w + x0) * k..(y * w + x1) * k];
                let skip = if y == y0 { 1 } else { 0 };
                for px in span.chunks_exact(k).skip(skip) {
                    for (d, &v) in row.iter_mut().zip(px) {
                        *d += v;
                    }
                }
            }
        }
    }
}

/// Maximum of a slice (at least 0), with independent lanes so it vectorises.
fn max(f: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let chunks = f.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    rest.iter().chain(&acc).fold(0f32, |m, &v| if v > m { v } else { m })
}

/// `trunc(s)` for the quantisation, 0 below 1, clamped so absurd activations cannot
/// overflow.
#[inline]
fn quantise(s: f32) -> i32 {
    if s >= 1.0 {
        s.min(i32::MAX as f32) as i32
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The fast path must select exactly what labelling everything selects, on maps
    /// with many ties (coarse values), plateaus and sparse channels.
    #[test]
    fn fast_path_selects_as_labelling_everything() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut ex, mut fast, mut all) = (RegionExtractor::new(), LayerRegions::default(), LayerRegions::default());
        let (mut fd, mut ad) = (Vec::new(), Vec::new());
        for case in 0..200 {
            let shape = Shape { c: rng.random_range(1..80), h: rng.random_range(1..16), w: rng.random_range(1..16) };
            let coarse = case % 2 == 0;
            let sparse: f32 = rng.random_range(0.0..0.9);
            let feat: Vec<f32> = (0..shape.len())
                .map(|_| {
                    if rng.random::<f32>() < sparse {
                        0.0
                    } else if coarse {
                        rng.random_range(0..6) as f32
                    } else {
                        rng.random_range(0.0..8.0)
                    }
                })
                .collect();
            let n = rng.random_range(0..100);
            let scale = [1.0, 3.0, 30.0][case % 3];
            // Stale values in the buffers must not survive.
            fd.clear();
            fd.resize(n * shape.c, f32::NAN);
            ad.clear();
            ad.resize(n * shape.c, 7.0);
            ex.extract(&feat, shape, scale, n, &mut fast, &mut fd);
            ex.extract_all(&feat, shape, scale, n, &mut all, &mut ad);
            assert_eq!(fast.regions, all.regions, "case {case}: {shape:?} n {n}");
            assert_eq!(fd, ad, "case {case}");
            assert!(fast.total <= all.total);
        }
    }
}
