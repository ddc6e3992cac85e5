//! The VLAD stage (METHOD.md 1.5): hard-assign each regional descriptor to its nearest
//! codeword, sum residuals per codeword, signed square root, global L2 normalisation.
//! Also the codebook: its file format and its k-means training.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::Result;
use crate::tensorfile::{Kind, Tensor, TensorFile};

/// A V x K codebook of visual words.
#[derive(Debug, Clone)]
pub struct Codebook {
    pub words: usize,
    pub dim: usize,
    /// `words x dim`, row-major.
    pub centers: Vec<f32>,
    /// `dim x words`: the GEMM kernel runs faster on a row-major right operand than
    /// on a transposed one.
    centers_t: Vec<f32>,
    /// `tiles x dim x TILE`: the words in tiles of [`TILE`] (the last padded with
    /// zeros), each tile `dim x TILE` row-major, so that a tile's values stream from
    /// memory in order.
    centers_p: Vec<f32>,
    norms: Vec<f32>,
    /// Settings that produced it (pipeline identity), checked before reuse.
    pub identity: String,
}

impl Codebook {
    pub fn new(words: usize, dim: usize, centers: Vec<f32>, identity: String) -> Self {
        assert_eq!(centers.len(), words * dim);
        let norms = centers.chunks(dim).map(|c| crate::simd::dot(c, c)).collect();
        let mut centers_t = vec![0.0; words * dim];
        for (w, c) in centers.chunks(dim).enumerate() {
            for (d, &v) in c.iter().enumerate() {
                centers_t[d * words + w] = v;
            }
        }
        let tiles = words.div_ceil(TILE);
        let mut centers_p = vec![0.0; tiles * dim * TILE];
        for (w, c) in centers.chunks(dim).enumerate() {
            for (d, &v) in c.iter().enumerate() {
                centers_p[((w / TILE) * dim + d) * TILE + w % TILE] = v;
            }
        }
        Codebook { words, dim, centers, centers_t, centers_p, norms, identity }
    }

    /// Descriptor length: `words * dim`.
    pub fn descriptor_len(&self) -> usize {
        self.words * self.dim
    }

    /// Saves as a tensor file (`centers` [V, K], metadata `camal.identity`).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut f = TensorFile::default();
        f.tensors
            .insert("centers".into(), Tensor::F32 { shape: vec![self.words, self.dim], data: self.centers.clone() });
        f.metadata.insert("camal.kind".into(), "codebook".into());
        f.metadata.insert("camal.identity".into(), self.identity.clone());
        f.write(path)
    }

    /// Loads a codebook file.
    pub fn load(path: &Path) -> Result<Codebook> {
        let mut f = TensorFile::read(path, Kind::Codebook)?;
        if f.metadata.get("camal.kind").map(String::as_str) != Some("codebook") {
            return Err(Kind::Codebook.error(path, "not a camal codebook (metadata camal.kind is not \"codebook\")"));
        }
        let (shape, centers) = f.take_f32("centers", 2, path, Kind::Codebook)?;
        if shape[0] == 0 || shape[1] == 0 {
            return Err(Kind::Codebook.error(path, "codebook is empty"));
        }
        if centers.iter().any(|v| !v.is_finite()) {
            return Err(Kind::Codebook.error(path, "codebook holds non-finite values"));
        }
        let identity = f.metadata.get("camal.identity").cloned().unwrap_or_default();
        Ok(Codebook::new(shape[0], shape[1], centers, identity))
    }

    /// Nearest codeword of each row of `rows` (`n x dim`), Euclidean, lowest index on
    /// ties.
    ///
    /// On several threads each takes a share of the rows, its dot products and its
    /// rows' nearest words, so the threads meet once instead of inside the product and
    /// again for the search (600 rows of 672: 0.95x the time on two threads). A share
    /// of dense rows takes its dot products from one product (the `gemm` crate's,
    /// single-threaded); a share of sparse rows from `Codebook::sparse_dots`.
    pub fn assign(&self, rows: &[f32], scratch: &mut AssignScratch, out: &mut Vec<u32>) {
        let n = rows.len() / self.dim;
        let threads = rayon::current_num_threads();
        // Shares of at least 32 rows, so that a thread's work outweighs its hand-over.
        let per = n.div_ceil(threads).max(32);
        let shares = n.div_ceil(per);
        scratch.dots.resize(n * self.words, 0.0);
        scratch.panels.resize_with(shares, Panel::default);
        out.resize(n, 0);
        let (dots, panels) = (&mut scratch.dots, &mut scratch.panels);
        if shares > 1 {
            let rows = rows.par_chunks(per * self.dim).zip(panels.par_iter_mut());
            let dots = dots.par_chunks_mut(per * self.words).zip(out.par_chunks_mut(per));
            rows.zip(dots).for_each(|((rows, panel), (dots, out))| self.assign_share(rows, panel, dots, out));
        } else if n > 0 {
            self.assign_share(rows, &mut panels[0], dots, out);
        }
    }

    /// [`Codebook::assign`] on one thread's share of the rows.
    fn assign_share(&self, rows: &[f32], panel: &mut Panel, dots: &mut [f32], out: &mut [u32]) {
        let nonzero = rows.iter().filter(|&&v| v != 0.0).count();
        if nonzero * 100 < rows.len() * SPARSE_PERCENT {
            let (rows, dots) = (rows.chunks(PANEL * self.dim), dots.chunks_mut(PANEL * self.words));
            rows.zip(dots).for_each(|(rows, dots)| self.sparse_dots(rows, panel, dots));
        } else {
            crate::gemm::sgemm(out.len(), self.words, self.dim, rows, &self.centers_t, dots, 1);
        }
        for ((row, d), best) in rows.chunks_exact(self.dim).zip(dots.chunks_exact_mut(self.words)).zip(out) {
            *best = self.nearest(row, d);
        }
    }

    /// The dot products `dots` of up to [`PANEL`] rows with every word, skipping the
    /// dimensions where all the rows are zero.
    ///
    /// Regional descriptors are box sums of a few ReLU pixels: about 3 in 4 of their
    /// values are zero, and about half of their dimensions are zero in all four rows
    /// of a panel. Skipping single zeros row by row would skip more arithmetic, but
    /// every value would then load a whole word row of the codebook for one row's use
    /// (and the codebook does not fit in L1); in a panel each loaded 16 words serve
    /// four rows, as in a dense product's kernel. Ordering the rows so that panels
    /// share more zeros (0.40 of the dimensions live instead of 0.52) saved under 4%.
    fn sparse_dots(&self, rows: &[f32], panel: &mut Panel, dots: &mut [f32]) {
        let dim = self.dim;
        let m = rows.len() / dim;
        // A short last panel repeats its last row; those sums are not kept.
        let rows: [&[f32]; PANEL] = std::array::from_fn(|r| &rows[r.min(m - 1) * dim..][..dim]);
        panel.live.resize(dim, 0);
        panel.flags.resize(dim, 0);
        for (k, f) in panel.flags.iter_mut().enumerate() {
            *f = rows.iter().fold(0, |any, row| any | (row[k] != 0.0) as u32);
        }
        // Branch-free: a branch per dimension would mispredict about as often as
        // dimensions are live.
        let mut live = 0;
        for (k, &f) in panel.flags.iter().enumerate() {
            panel.live[live] = k as u32;
            live += f as usize;
        }
        let live = &panel.live[..live];
        for j in (0..self.words).step_by(TILE) {
            let mut acc = [[0f32; TILE]; PANEL];
            let words = &self.centers_p[j * dim..][..dim * TILE];
            #[cfg(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma"))]
            if crate::cpu::simd() {
                // SAFETY: every k in `live` is < dim, so each row's value k is inside
                // the row and each read of TILE floats at k * TILE is inside `words`
                // (dim x TILE); AVX2 and FMA are enabled at compile time.
                unsafe { avx2::panel(live, rows.map(|r| r.as_ptr()), words.as_ptr(), &mut acc) };
            } else {
                panel_sums(live, rows, words, &mut acc);
            }
            #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma")))]
            panel_sums(live, rows, words, &mut acc);
            let width = TILE.min(self.words - j);
            for (acc, d) in acc.iter().zip(dots.chunks_exact_mut(self.words)).take(m) {
                d[j..j + width].copy_from_slice(&acc[..width]);
            }
        }
    }

    /// The nearest word of `row`, from its dot products `d` with every word (which it
    /// overwrites).
    fn nearest(&self, row: &[f32], d: &mut [f32]) -> u32 {
        // |x - c|^2 = |x|^2 - 2 x.c + |c|^2; |x|^2 is the same for every c. Each step
        // is a separate pass so it vectorises.
        for (v, &nc) in d.iter_mut().zip(&self.norms) {
            *v = nc - 2.0 * *v;
        }
        let bv = min(d);
        let mut best = d.iter().position(|&v| v == bv).unwrap_or(0);
        // The GEMM form loses a few ulps; when two words are that close, decide exactly
        // so assignments match a direct computation.
        let xn = crate::simd::dot(row, row);
        let tol = 1e-5 * (xn + bv.abs() + 1.0);
        if d.iter().filter(|&&v| v <= bv + tol).count() > 1 {
            // Only the words inside the ambiguity band can be the nearest.
            best = self.exact_nearest(row, d.iter().map(|&v| v <= bv + tol));
        }
        best as u32
    }

    /// The nearest of the candidate words (lowest index on ties), in f64.
    fn exact_nearest(&self, row: &[f32], candidates: impl Iterator<Item = bool>) -> usize {
        let mut best = (0, f64::INFINITY);
        for (j, (c, _)) in self.centers.chunks(self.dim).zip(candidates).enumerate().filter(|(_, (_, k))| *k) {
            let d = sq_dist_f64(row, c);
            if d < best.1 {
                best = (j, d);
            }
        }
        best.0
    }
}

/// Squared Euclidean distance in f64, over independent lanes so it vectorises.
fn sq_dist_f64(a: &[f32], b: &[f32]) -> f64 {
    let mut lanes = [0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca.remainder().iter().zip(cb.remainder()).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
    for (x, y) in ca.zip(cb) {
        for ((l, &x), &y) in lanes.iter_mut().zip(x).zip(y) {
            let d = x as f64 - y as f64;
            *l += d * d;
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// Below this share of nonzero values (in percent) a share of rows takes its dot
/// products from [`Codebook::sparse_dots`]; above it the dense product is faster.
const SPARSE_PERCENT: usize = 40;
/// Rows and words of [`Codebook::sparse_dots`]'s block of sums: 8 AVX registers.
const PANEL: usize = 4;
const TILE: usize = 16;

/// The sums of a panel's rows with one tile of words, over the live dimensions:
/// `acc[r][w] += rows[r][k] * words[k * TILE + w]`. The portable form of
/// `avx2::panel`.
fn panel_sums(live: &[u32], rows: [&[f32]; PANEL], words: &[f32], acc: &mut [[f32; TILE]; PANEL]) {
    for &k in live {
        let k = k as usize;
        let c = &words[k * TILE..][..TILE];
        for (acc, row) in acc.iter_mut().zip(rows) {
            let x = row[k];
            for (a, &c) in acc.iter_mut().zip(c) {
                *a = madd(x, c, *a);
            }
        }
    }
}

#[cfg(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma"))]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{PANEL, TILE};

    /// [`super::panel_sums`] with its sums in eight AVX registers. Named, not in an
    /// array: with an array, or six rows, the compiler keeps some sums in memory.
    ///
    /// # Safety
    /// For every k in `live`, `rows[r] + k` must be readable and `words + k * TILE`
    /// must have TILE readable floats.
    #[inline]
    pub(super) unsafe fn panel(
        live: &[u32],
        rows: [*const f32; PANEL],
        words: *const f32,
        out: &mut [[f32; TILE]; PANEL],
    ) {
        // SAFETY (whole body): the reads are those the caller guarantees; the stores
        // go to `out`.
        unsafe {
            let z = _mm256_setzero_ps();
            let (mut a0, mut b0, mut a1, mut b1, mut a2, mut b2, mut a3, mut b3) = (z, z, z, z, z, z, z, z);
            let [r0, r1, r2, r3] = rows;
            // One row's step: its value times the tile's two halves.
            macro_rules! row {
                ($row:ident, $k:ident, $c0:ident, $c1:ident, $a:ident, $b:ident) => {
                    let x = _mm256_broadcast_ss(&*$row.add($k));
                    $a = _mm256_fmadd_ps(x, $c0, $a);
                    $b = _mm256_fmadd_ps(x, $c1, $b);
                };
            }
            for &k in live {
                let k = k as usize;
                let c = words.add(k * TILE);
                let (c0, c1) = (_mm256_loadu_ps(c), _mm256_loadu_ps(c.add(8)));
                row!(r0, k, c0, c1, a0, b0);
                row!(r1, k, c0, c1, a1, b1);
                row!(r2, k, c0, c1, a2, b2);
                row!(r3, k, c0, c1, a3, b3);
            }
            for ((a, b), out) in [(a0, b0), (a1, b1), (a2, b2), (a3, b3)].into_iter().zip(out) {
                _mm256_storeu_ps(out.as_mut_ptr(), a);
                _mm256_storeu_ps(out.as_mut_ptr().add(8), b);
            }
        }
    }
}

/// `x * c + a`: fused where the CPU has the instruction, two operations where it does
/// not (there `mul_add` would call a library routine for every value).
#[inline(always)]
fn madd(x: f32, c: f32, a: f32) -> f32 {
    if cfg!(any(target_feature = "fma", target_arch = "aarch64")) {
        x.mul_add(c, a)
    } else {
        x * c + a
    }
}

/// Reusable buffers for [`Codebook::assign`].
#[derive(Debug, Default, Clone)]
pub struct AssignScratch {
    dots: Vec<f32>,
    /// One per share of rows.
    panels: Vec<Panel>,
}

/// A panel's live dimensions: those where any of its rows is nonzero.
#[derive(Debug, Default, Clone)]
struct Panel {
    flags: Vec<u32>,
    live: Vec<u32>,
}

/// Reusable buffers for VLAD encoding.
#[derive(Debug, Default, Clone)]
pub struct VladEncoder {
    scratch: AssignScratch,
    /// Squared norms of each thread's range of words, in lanes.
    norms: Vec<[f64; 8]>,
    assignment: Vec<u32>,
}

impl VladEncoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Encodes `rows` (`T x K`) into `out` (`V * K`), unit length (or all zero).
    ///
    /// On several threads each sums the residuals of its own range of words (and
    /// takes their square roots and squared norm), so no two threads write one sum.
    pub fn encode(&mut self, cb: &Codebook, rows: &[f32], out: &mut [f32]) {
        assert_eq!(out.len(), cb.descriptor_len());
        assert_eq!(rows.len() % cb.dim, 0);
        cb.assign(rows, &mut self.scratch, &mut self.assignment);
        let threads = rayon::current_num_threads();
        let per = cb.words.div_ceil(threads).max(1);
        self.norms.resize(cb.words.div_ceil(per), [0.0; 8]);
        let assignment = &self.assignment;
        let words = |(part, (sums, lanes)): (usize, (&mut [f32], &mut [f64; 8]))| {
            sums.fill(0.0);
            let first = part * per;
            for (row, &a) in rows.chunks_exact(cb.dim).zip(assignment) {
                let Some(w) = (a as usize).checked_sub(first).filter(|&w| w < per) else { continue };
                let acc = &mut sums[w * cb.dim..(w + 1) * cb.dim];
                let c = &cb.centers[(first + w) * cb.dim..(first + w + 1) * cb.dim];
                for ((o, x), c) in acc.iter_mut().zip(row).zip(c) {
                    *o += x - c;
                }
            }
            // Signed square root, and the squared norm in f64 over independent lanes
            // (a single accumulator would serialise on its add latency).
            *lanes = [0.0; 8];
            for chunk in sums.chunks_mut(8) {
                for (v, l) in chunk.iter_mut().zip(lanes.iter_mut()) {
                    *v = v.signum() * v.abs().sqrt();
                    *l += (*v as f64) * (*v as f64);
                }
            }
        };
        let parts = out.chunks_mut(per * cb.dim).zip(self.norms.iter_mut()).enumerate();
        // A thread's range must outweigh its hand-over: a few rows do not.
        if threads > 1 && rows.len() >= 64 * cb.dim {
            let parts = out.par_chunks_mut(per * cb.dim).zip(self.norms.par_iter_mut()).enumerate();
            parts.for_each(words);
        } else {
            parts.for_each(words);
        }
        let norm: f64 = self.norms.iter().flatten().sum();
        if norm > 0.0 {
            let inv = (1.0 / norm.sqrt()) as f32;
            out.iter_mut().for_each(|v| *v *= inv);
        }
    }

    /// The assignment of the last encoded rows.
    pub fn assignment(&self) -> &[u32] {
        &self.assignment
    }
}

/// Minimum of a slice (+inf if empty), over independent lanes so it vectorises.
fn min(v: &[f32]) -> f32 {
    let mut acc = [f32::INFINITY; 16];
    let chunks = v.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a = if x < *a { x } else { *a };
        }
    }
    rest.iter().chain(&acc).fold(f32::INFINITY, |m, &x| if x < m { x } else { m })
}

/// k-means settings.
#[derive(Debug, Clone, Copy)]
pub struct KMeans {
    pub words: usize,
    pub max_iterations: usize,
    /// Stop when the centres move less than `tolerance` times the data's mean variance
    /// (scikit-learn's criterion).
    pub tolerance: f64,
    pub seed: u64,
}

impl Default for KMeans {
    fn default() -> Self {
        KMeans { words: 128, max_iterations: 100, tolerance: 1e-4, seed: 0x5eed }
    }
}

/// What training did.
#[derive(Debug, Clone, Copy)]
pub struct KMeansReport {
    pub iterations: usize,
    pub inertia: f64,
    pub converged: bool,
}

impl KMeans {
    /// Trains a codebook on `rows` (`n x dim`): k-means++ seeding, then Lloyd
    /// iterations with parallel assignment.
    pub fn train(&self, rows: &[f32], dim: usize, identity: String) -> Result<(Codebook, KMeansReport)> {
        self.train_with_progress(rows, dim, identity, &mut |_| true)
    }

    /// [`KMeans::train`], calling `progress` with the number of finished iterations
    /// (0 after seeding); training stops with [`crate::Error::Interrupted`] when it
    /// returns false, so a long training honours Ctrl-C within one iteration.
    pub fn train_with_progress(
        &self,
        rows: &[f32],
        dim: usize,
        identity: String,
        progress: &mut dyn FnMut(usize) -> bool,
    ) -> Result<(Codebook, KMeansReport)> {
        let n = rows.len() / dim;
        let v = self.words;
        if n < v {
            return Err(crate::Error::training_codebook(format!(
                "k-means needs at least {v} training rows for {v} words, got {n} (use more images, or fewer words)"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let row = |i: usize| &rows[i * dim..(i + 1) * dim];
        let sq = crate::simd::sq_dist;

        // k-means++: each next centre drawn with probability proportional to its
        // squared distance from the nearest centre so far.
        let mut centers = Vec::with_capacity(v * dim);
        let first = rng.random_range(0..n);
        centers.extend_from_slice(row(first));
        let mut d2: Vec<f32> = (0..n).into_par_iter().map(|i| sq(row(i), row(first))).collect();
        for _ in 1..v {
            let total: f64 = d2.iter().map(|&x| x as f64).sum();
            let pick = if total > 0.0 {
                let mut t = rng.random::<f64>() * total;
                let mut pick = n - 1;
                for (i, &x) in d2.iter().enumerate() {
                    t -= x as f64;
                    if t <= 0.0 {
                        pick = i;
                        break;
                    }
                }
                pick
            } else {
                rng.random_range(0..n)
            };
            let c = row(pick).to_vec();
            d2.par_iter_mut().enumerate().for_each(|(i, d)| *d = d.min(sq(row(i), &c)));
            centers.extend_from_slice(&c);
        }

        let mean_var = {
            let mut mean = vec![0.0f64; dim];
            for i in 0..n {
                row(i).iter().zip(&mut mean).for_each(|(x, m)| *m += *x as f64);
            }
            mean.iter_mut().for_each(|m| *m /= n as f64);
            let var: f64 =
                (0..n).map(|i| row(i).iter().zip(&mean).map(|(x, m)| (*x as f64 - m).powi(2)).sum::<f64>()).sum();
            var / (n * dim) as f64
        };

        let mut cb = Codebook::new(v, dim, centers, identity.clone());
        let mut scratch = AssignScratch::default();
        let mut assign = Vec::new();
        let mut report = KMeansReport { iterations: 0, inertia: 0.0, converged: false };
        for it in 0..self.max_iterations {
            if !progress(it) {
                return Err(crate::Error::InterruptedBefore { doing: "training the codebook" });
            }
            cb.assign(rows, &mut scratch, &mut assign);
            let mut sums = vec![0.0f64; v * dim];
            let mut counts = vec![0usize; v];
            for &a in &assign {
                counts[a as usize] += 1;
            }
            // Each word's sum is owned by one task: parallel without locks.
            sums.par_chunks_mut(dim).enumerate().for_each(|(j, s)| {
                for (i, &a) in assign.iter().enumerate() {
                    if a as usize == j {
                        s.iter_mut().zip(row(i)).for_each(|(s, x)| *s += *x as f64);
                    }
                }
            });
            let mut new = vec![0.0f32; v * dim];
            for j in 0..v {
                if counts[j] == 0 {
                    // An empty word takes the row farthest from its centre.
                    let far = (0..n)
                        .map(|i| (i, sq(row(i), &cb.centers[assign[i] as usize * dim..(assign[i] as usize + 1) * dim])))
                        .max_by(|a, b| a.1.total_cmp(&b.1))
                        .map(|p| p.0)
                        .unwrap_or(0);
                    new[j * dim..(j + 1) * dim].copy_from_slice(row(far));
                } else {
                    for d in 0..dim {
                        new[j * dim + d] = (sums[j * dim + d] / counts[j] as f64) as f32;
                    }
                }
            }
            let shift: f64 = new.iter().zip(&cb.centers).map(|(a, b)| ((a - b) as f64).powi(2)).sum();
            cb = Codebook::new(v, dim, new, identity.clone());
            report.iterations = it + 1;
            if shift <= self.tolerance * mean_var {
                report.converged = true;
                break;
            }
        }
        cb.assign(rows, &mut scratch, &mut assign);
        report.inertia = assign
            .par_iter()
            .enumerate()
            .map(|(i, &a)| sq(row(i), &cb.centers[a as usize * dim..(a as usize + 1) * dim]) as f64)
            .sum();
        Ok((cb, report))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn assignments_are_the_exact_nearest_words_on_any_number_of_threads() {
        // Enough rows for shares on several threads (and a last, shorter share and
        // panel), rows as dense as projected descriptors and as sparse as regional
        // ones (the two ways to the dot products), words in one full and one partial
        // tile, and rows equidistant from two words (ties go to the lower index).
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (words, dim, n) = (21, 40, 301);
        let centers: Vec<f32> = (0..words * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let cb = Codebook::new(words, dim, centers.clone(), String::new());
        for zeros in [0.0, 0.5, 0.8, 0.95] {
            let mut rows: Vec<f32> =
                (0..n * dim).map(|_| if rng.random_bool(zeros) { 0.0 } else { rng.random_range(-1.0..1.0) }).collect();
            for (d, v) in rows[..dim].iter_mut().enumerate() {
                *v = (centers[d] + centers[dim + d]) / 2.0;
            }
            let exact: Vec<u32> = rows
                .chunks(dim)
                .map(|r| {
                    let d: Vec<f64> = centers.chunks(dim).map(|c| sq_dist_f64(r, c)).collect();
                    let best = d.iter().cloned().fold(f64::INFINITY, f64::min);
                    d.iter().position(|&v| v == best).unwrap() as u32
                })
                .collect();
            for threads in [1, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let (mut scratch, mut got) = (AssignScratch::default(), vec![99; 7]);
                pool.install(|| cb.assign(&rows, &mut scratch, &mut got));
                assert_eq!(got, exact, "{threads} threads, {zeros} of the values zero");
                // The distances behind them (less |x|^2, the same for every word),
                // against f64.
                for (r, d) in rows.chunks(dim).zip(scratch.dots.chunks(words)) {
                    for (c, &got) in centers.chunks(dim).zip(d) {
                        let want: f64 = c.iter().zip(r).map(|(&c, &x)| c as f64 * (c as f64 - 2.0 * x as f64)).sum();
                        assert!((got as f64 - want).abs() < 1e-4, "{zeros}: {got} against {want}");
                    }
                }
            }
        }
    }
}
