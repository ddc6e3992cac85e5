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

/// Reusable buffers for region extraction: after the first frame, extraction
/// allocates nothing.
#[derive(Debug, Default, Clone)]
pub struct RegionExtractor {
    labels: Vec<u32>,
    stack: Vec<u32>,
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
        self.labels.resize(plane, 0);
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

    /// Labels one channel's regions and appends them to `self.all`.
    fn label_channel(&mut self, f: &[f32], h: usize, w: usize, scale: f32, channel: u32) {
        let quant = |v: f32| -> i64 {
            let s = v * scale;
            if s >= 1.0 {
                s as i64
            } else {
                0
            }
        };
        let labels = &mut self.labels;
        labels.fill(0);
        let mut next = 0u32;
        for start in 0..h * w {
            if labels[start] != 0 {
                continue;
            }
            let q = quant(f[start]);
            if q == 0 {
                continue;
            }
            next += 1;
            labels[start] = next;
            self.stack.clear();
            self.stack.push(start as u32);
            let (mut sum, mut count) = (0.0f64, 0u32);
            let (mut r0, mut c0, mut r1, mut c1) = (usize::MAX, usize::MAX, 0, 0);
            while let Some(p) = self.stack.pop() {
                let p = p as usize;
                let (y, x) = (p / w, p % w);
                sum += f[p] as f64;
                count += 1;
                r0 = r0.min(y);
                c0 = c0.min(x);
                r1 = r1.max(y + 1);
                c1 = c1.max(x + 1);
                for yy in y.saturating_sub(1)..(y + 2).min(h) {
                    for xx in x.saturating_sub(1)..(x + 2).min(w) {
                        let qq = yy * w + xx;
                        if labels[qq] == 0 && quant(f[qq]) == q {
                            labels[qq] = next;
                            self.stack.push(qq as u32);
                        }
                    }
                }
            }
            let order = self.all.len() as u32;
            self.all.push(Region {
                energy: (sum / count as f64) as f32,
                channel,
                bbox: [r0 as u16, c0 as u16, r1 as u16, c1 as u16],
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
