//! The regions stage: CAMAL's "regional attentions" on one layer's activations
//! (METHOD.md 1.3).
//!
//! Per channel, activations are quantised (`q = trunc(scale * F)`, background below 1)
//! and each maximal 8-connected set of equal `q` is a region. Regions of all channels
//! are ranked by energy (mean activation), stable on ties (channel, then raster order
//! of the first pixel), and the top N kept. A region's descriptor is the sum over its
//! bounding box of the layer's K-dim activation vectors, read from an integral image.

use crate::cnn::Shape;

/// One region of one channel.
#[derive(Debug, Clone, Copy, PartialEq)]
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

/// The top-N regions of a layer and their descriptors.
#[derive(Debug, Clone, Default)]
pub struct LayerRegions {
    /// Selected regions, best first (at most N).
    pub regions: Vec<Region>,
    /// How many regions the layer had before selection.
    pub total: usize,
    /// `N x K` row-major region descriptors; rows past `regions.len()` are zero.
    pub descriptors: Vec<f32>,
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
    integral: Vec<f64>,
    row: Vec<f64>,
}

impl RegionExtractor {
    pub fn new() -> Self {
        Self::default()
    }

    /// Extracts the top `n` regions of `feat` (CHW, `shape`), quantising `scale * F`,
    /// into `out` (whose `descriptors` become `n x shape.c`).
    pub fn extract(&mut self, feat: &[f32], shape: Shape, scale: f32, n: usize, out: &mut LayerRegions) {
        let (h, w, k) = (shape.h, shape.w, shape.c);
        let plane = h * w;
        assert_eq!(feat.len(), k * plane, "feature map does not match its shape");
        self.all.clear();
        for c in 0..k {
            let f = &feat[c * plane..(c + 1) * plane];
            self.label_channel(f, h, w, scale, c as u32);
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

        self.box_sums(feat, shape, n, out);
    }

    /// Labels one channel's regions and appends them to `self.all`, in raster order of
    /// each region's first pixel.
    ///
    /// Two-pass connected-component labelling: a raster pass gives provisional labels
    /// from the four already-visited neighbours (W, NW, N, NE) and records
    /// equivalences in a union-find that keeps the smallest label as root; the smallest
    /// provisional label of a component is the one its first pixel created, so ordering
    /// components by root is ordering by first pixel.
    fn label_channel(&mut self, f: &[f32], h: usize, w: usize, scale: f32, channel: u32) {
        let n = h * w;
        let q = &mut self.q;
        q.clear();
        q.extend(f.iter().map(|&v| {
            let s = v * scale;
            // Background below 1; clamp so absurd activations cannot overflow.
            if s >= 1.0 {
                s.min(i32::MAX as f32) as i32
            } else {
                0
            }
        }));
        let labels = &mut self.labels;
        labels.clear();
        labels.resize(n, 0);
        let parent = &mut self.parent;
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
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let v = q[i];
                if v == 0 {
                    continue;
                }
                let mut label = 0u32;
                let join = |j: usize, label: &mut u32, parent: &mut Vec<u32>| {
                    if q[j] != v {
                        return;
                    }
                    let r = find(parent, labels[j]);
                    if *label == 0 {
                        *label = r;
                    } else if r != *label {
                        let (lo, hi) = if r < *label { (r, *label) } else { (*label, r) };
                        parent[hi as usize] = lo;
                        *label = lo;
                    }
                };
                if x > 0 {
                    join(i - 1, &mut label, parent);
                }
                if y > 0 {
                    if x > 0 {
                        join(i - w - 1, &mut label, parent);
                    }
                    join(i - w, &mut label, parent);
                    if x + 1 < w {
                        join(i - w + 1, &mut label, parent);
                    }
                }
                if label == 0 {
                    label = parent.len() as u32;
                    parent.push(label);
                }
                labels[i] = label;
            }
        }
        let count = parent.len();
        if count == 1 {
            return;
        }
        self.stats.clear();
        self.stats.resize(count, Stats::EMPTY);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if labels[i] == 0 {
                    continue;
                }
                let r = find(parent, labels[i]) as usize;
                let st = &mut self.stats[r];
                st.sum += f[i] as f64;
                st.count += 1;
                st.r0 = st.r0.min(y as u16);
                st.c0 = st.c0.min(x as u16);
                st.r1 = st.r1.max(y as u16 + 1);
                st.c1 = st.c1.max(x as u16 + 1);
            }
        }
        for (l, st) in self.stats.iter().enumerate().skip(1) {
            if parent[l] as usize != l {
                continue;
            }
            let order = self.all.len() as u32;
            self.all.push(Region {
                energy: (st.sum / st.count as f64) as f32,
                channel,
                bbox: [st.r0, st.c0, st.r1, st.c1],
                order,
            });
        }
    }

    /// Writes each selected region's box sum of all channels into `out.descriptors`.
    fn box_sums(&mut self, feat: &[f32], shape: Shape, n: usize, out: &mut LayerRegions) {
        let (h, w, k) = (shape.h, shape.w, shape.c);
        let iw = w + 1;
        let plane = h * w;
        // Integral image laid out [position][channel], in f64 so box sums match direct
        // summation; each box corner is then one contiguous K-vector.
        self.integral.clear();
        self.integral.resize((h + 1) * iw * k, 0.0);
        self.row.clear();
        self.row.resize(k, 0.0);
        for y in 0..h {
            self.row.fill(0.0);
            for x in 0..w {
                let (above, here) = self.integral.split_at_mut(((y + 1) * iw + x + 1) * k);
                let above = &above[(y * iw + x + 1) * k..(y * iw + x + 2) * k];
                let here = &mut here[..k];
                for c in 0..k {
                    self.row[c] += feat[c * plane + y * w + x] as f64;
                    here[c] = above[c] + self.row[c];
                }
            }
        }
        out.k = k;
        out.descriptors.clear();
        out.descriptors.resize(n * k, 0.0);
        let at = |y: usize, x: usize| (y * iw + x) * k;
        for (r, reg) in out.regions.iter().enumerate() {
            let [y0, x0, y1, x1] = reg.bbox.map(|v| v as usize);
            let s = &self.integral;
            let (a, b, c, d) = (at(y1, x1), at(y0, x1), at(y1, x0), at(y0, x0));
            let row = &mut out.descriptors[r * k..(r + 1) * k];
            for (i, v) in row.iter_mut().enumerate() {
                *v = (s[a + i] - s[b + i] - s[c + i] + s[d + i]) as f32;
            }
        }
    }
}
