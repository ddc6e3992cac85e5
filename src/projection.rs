//! The projection stage: PCA with whitening of the VLAD descriptor, learned on the
//! reference traverse, so a map holds a few hundred floats per frame instead of
//! 86,016.
//!
//! Whitening is what makes the smaller descriptor recognise better, not only cost
//! less: VLAD's leading components are the appearance every frame of a route shares
//! (sky, rails, road); dividing each component by its spread lets the rarer,
//! place-specific ones decide. On nordland-dev (learned on summer, matched winter):
//! single-image R@1 0.534 with the full descriptor, 0.543 at 512 dimensions with the
//! default partial whitening ([`WHITENING`]), 0.568 with full whitening.
//!
//! Learning needs the top principal directions of `n` descriptors of `D` dimensions
//! with `n` far below `D`: those come from the `n x n` Gram matrix of the centred
//! descriptors (`G = U L U^T`, direction `j` is `Xc^T u_j / sqrt(l_j)`), never a
//! `D x D` covariance. Eigenvalues are regularised by 1% of their mean so components
//! near the rank of a short reference (`n - 1`) are not amplified noise.
//!
//! Applying it is a product of the query block with the `dims x D` matrix, held in
//! half precision and widened tile by tile like the matcher's GEMM: per frame it costs
//! `dims * D` multiply-adds, so it runs on blocks of frames (one read of the matrix per
//! block).

use std::path::Path;
use std::sync::Arc;

use half::f16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::tensorfile::{slab, Kind, Slab, Tensor, TensorFile};
use safetensors::tensor::Dtype;

/// Regularisation of the whitening: this share of the kept eigenvalues' mean is added
/// to each before dividing by its square root.
const SHRINK: f64 = 0.01;

/// Whitening exponent by default: each component divided by the square root of its
/// standard deviation, halfway to full whitening (0.5). Full whitening gives the best
/// single-image recall (nordland-dev R@1 0.568 at 512 dimensions) but makes
/// neighbouring reference frames nearly orthogonal, which costs the sequence stage
/// (0.869 against 0.966 with the full descriptor); at 0.25 single-image R@1 is 0.543
/// and the sequence's 0.950.
pub const WHITENING: f64 = 0.25;

/// Rows of the reference processed per Gram block (a widened `BLOCK x D` copy).
const GRAM_BLOCK: usize = 128;

/// A learned linear map from full VLAD descriptors to `dims` whitened dimensions.
#[derive(Debug, Clone)]
pub struct Projection {
    input: usize,
    dims: usize,
    /// The reference descriptors' mean (`input`).
    mean: Vec<f32>,
    /// `dims x input`, row-major: direction `j` divided by its whitened spread
    /// (mapped from the file when loaded: at 512 x 86,016 it is 88 MB).
    rows: Slab<f16>,
    /// `rows[j] . mean`, subtracted after the product (same f16 rows, same sums).
    bias: Vec<f32>,
    /// The eigenvalues of the kept components, largest first (for reports).
    pub eigenvalues: Vec<f64>,
    /// The whitening exponent it was learned with.
    pub whitening: f64,
    /// SHA-256 of the matrix, mean and settings: part of a database's identity.
    pub identity: String,
    /// What it was learned on (a key of inputs and settings), so a cached projection
    /// is reused only for the same reference and settings.
    pub trained_on: String,
    /// The identity of the codebook whose descriptors it was learned on: projecting
    /// another codebook's descriptors gives nonsense ("" in files that predate it).
    pub codebook: String,
}

impl Projection {
    /// Learns a projection to `dims` dimensions (at most `n - 1`, the rank of `n`
    /// centred descriptors) from `descriptors` (`n x input`, half precision).
    pub fn learn(descriptors: &[f16], input: usize, dims: usize) -> Result<Projection> {
        Self::learn_with(descriptors, input, dims, WHITENING)
    }

    /// [`Projection::learn`] with a whitening exponent: each component is divided by
    /// its (regularised) variance to this power; 0.5 is full whitening, 0 plain PCA.
    pub fn learn_with(descriptors: &[f16], input: usize, dims: usize, whitening: f64) -> Result<Projection> {
        let n = descriptors.len() / input.max(1);
        if n < 3 {
            return Err(Error::training_projection(format!(
                "a projection needs at least 3 reference frames to learn from, got {n}"
            )));
        }
        let dims = dims.min(n - 1).max(1);
        let row = |i: usize, d0: usize, out: &mut [f32]| {
            descriptors[i * input + d0..i * input + d0 + out.len()].convert_to_f32_slice(out)
        };
        let gram = gram(n, input, &row);

        // Centre: Gc = G - m 1^T - 1 m^T + (mu . mu), with m_i = x_i . mu.
        let m: Vec<f64> = (0..n).map(|i| (0..n).map(|j| gram[i * n + j]).sum::<f64>() / n as f64).collect();
        let mm = m.iter().sum::<f64>() / n as f64;
        let centred = faer::Mat::<f64>::from_fn(n, n, |i, j| gram[i * n + j] - m[i] - m[j] + mm);
        let evd = centred
            .self_adjoint_eigen(faer::Side::Lower)
            .map_err(|e| Error::training_projection(format!("the Gram matrix's eigendecomposition failed: {e:?}")))?;
        let (u, s) = (evd.U(), evd.S().column_vector());
        // Eigenvalues come in ascending order; take the largest `dims`.
        let order: Vec<usize> = (0..n).rev().take(dims).collect();
        let lambdas: Vec<f64> = order.iter().map(|&c| s[c].max(0.0)).collect();
        let mean_l = lambdas.iter().sum::<f64>() / dims as f64;
        if mean_l <= 0.0 {
            return Err(Error::training_projection(
                "the reference descriptors do not vary (all frames encode alike)".into(),
            ));
        }

        // Direction j (unnormalised): sum_i u_ij (x_i - mu) = X^T u_j - mu * sum_i u_ij.
        // Scaled by 1 / (sqrt(l_j) * sqrt(l_j + shrink)): unit direction, whitened.
        let mut ut = vec![0f32; dims * n];
        let mut coef = vec![0f64; dims];
        let mut usum = vec![0f64; dims];
        for (j, &c) in order.iter().enumerate() {
            let l = lambdas[j];
            coef[j] = if l > 0.0 { 1.0 / (l.sqrt() * (l + SHRINK * mean_l).powf(whitening)) } else { 0.0 };
            for i in 0..n {
                ut[j * n + i] = u[(i, c)] as f32;
                usum[j] += u[(i, c)];
            }
        }
        let mut mean = vec![0f64; input];
        for i in 0..n {
            let mut wide = vec![0f32; input];
            row(i, 0, &mut wide);
            mean.iter_mut().zip(&wide).for_each(|(a, &x)| *a += x as f64);
        }
        let mean: Vec<f32> = mean.iter().map(|&x| (x / n as f64) as f32).collect();
        // Column blocks of X^T U, each from its own widened slice of the reference,
        // finished (centred, scaled) and narrowed to f16 as soon as they are made: no
        // full f32 copy of the matrix (176 MB at 512 x 86,016) is ever held.
        let span = crate::gemm::SPAN;
        let blocks: Vec<(usize, Vec<f16>)> = (0..input)
            .step_by(span)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|d0| {
                let w = span.min(input - d0);
                let mut x = vec![0f32; n * w];
                for (i, r) in x.chunks_exact_mut(w).enumerate() {
                    row(i, d0, r);
                }
                let mut out = vec![0f32; dims * w];
                crate::gemm::sgemm(dims, w, n, &ut, &x, &mut out, 1);
                for j in 0..dims {
                    let (c, us) = (coef[j], usum[j]);
                    for (k, v) in out[j * w..(j + 1) * w].iter_mut().enumerate() {
                        *v = ((*v as f64 - mean[d0 + k] as f64 * us) * c) as f32;
                    }
                }
                let mut narrow = vec![f16::ZERO; out.len()];
                narrow.convert_from_f32_slice(&out);
                (d0, narrow)
            })
            .collect();
        let mut rows = vec![f16::ZERO; dims * input];
        for (d0, block) in blocks {
            let w = block.len() / dims;
            for j in 0..dims {
                rows[j * input + d0..j * input + d0 + w].copy_from_slice(&block[j * w..(j + 1) * w]);
            }
        }
        Ok(Self::from_parts(input, dims, mean, Slab::Owned(rows), lambdas, whitening))
    }

    fn from_parts(
        input: usize,
        dims: usize,
        mean: Vec<f32>,
        rows: Slab<f16>,
        eigenvalues: Vec<f64>,
        whitening: f64,
    ) -> Projection {
        let mut bias = vec![0f32; dims];
        let mut wide = vec![0f32; input];
        for (j, b) in bias.iter_mut().enumerate() {
            rows[j * input..(j + 1) * input].convert_to_f32_slice(&mut wide);
            *b = crate::simd::dot(&wide, &mean);
        }
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        h.update(format!("projection pca-whiten {input}->{dims} shrink {SHRINK} power {whitening}").as_bytes());
        h.update(bytemuck::cast_slice::<f16, u8>(&rows));
        h.update(bytemuck::cast_slice::<f32, u8>(&mean));
        let identity = format!("sha256:{:x}", h.finalize());
        Projection {
            input,
            dims,
            mean,
            rows,
            bias,
            eigenvalues,
            whitening,
            identity,
            trained_on: String::new(),
            codebook: String::new(),
        }
    }

    /// Dimensions of the full descriptors it takes.
    pub fn input(&self) -> usize {
        self.input
    }

    /// Dimensions of the descriptors it makes.
    pub fn dims(&self) -> usize {
        self.dims
    }

    /// Projects `m` descriptors (`m x input`) into `out` (`m x dims`), each whitened
    /// then scaled to unit length (an all-zero descriptor, a frame without regions,
    /// stays zero). `scratch` is reused from call to call.
    pub fn apply(&self, descriptors: &[f32], out: &mut Vec<f32>, scratch: &mut Vec<f32>) {
        let (input, dims) = (self.input, self.dims);
        let m = descriptors.len() / input;
        scratch.resize(dims * m, 0.0);
        let widen = |r: usize, d0: usize, dst: &mut [f32]| {
            self.rows[r * input + d0..r * input + d0 + dst.len()].convert_to_f32_slice(dst)
        };
        crate::gemm::widened_products(m, dims, input, descriptors, &widen, scratch);
        out.resize(m * dims, 0.0);
        for q in 0..m {
            let o = &mut out[q * dims..(q + 1) * dims];
            if descriptors[q * input..(q + 1) * input].iter().all(|&v| v == 0.0) {
                o.fill(0.0);
                continue;
            }
            for (j, v) in o.iter_mut().enumerate() {
                *v = scratch[j * m + q] - self.bias[j];
            }
            let norm = crate::simd::dot(o, o).sqrt();
            if norm > 0.0 {
                o.iter_mut().for_each(|v| *v /= norm);
            }
        }
    }

    /// Saves as a tensor file (`rows` \[dims, input\] f16, `mean` \[input\] f32).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut f = TensorFile::default();
        let bits: Vec<u16> = self.rows.iter().map(|v| v.to_bits()).collect();
        f.tensors.insert("rows".into(), Tensor::F16 { shape: vec![self.dims, self.input], data: bits });
        f.tensors.insert("mean".into(), Tensor::F32 { shape: vec![self.input], data: self.mean.clone() });
        let eig: Vec<f32> = self.eigenvalues.iter().map(|&v| v as f32).collect();
        f.tensors.insert("eigenvalues".into(), Tensor::F32 { shape: vec![eig.len()], data: eig });
        f.metadata.insert("camal.kind".into(), "projection".into());
        f.metadata.insert("camal.method".into(), "pca-whiten".into());
        f.metadata.insert("camal.whitening".into(), self.whitening.to_string());
        f.metadata.insert("camal.identity".into(), self.identity.clone());
        f.metadata.insert("camal.trained_on".into(), self.trained_on.clone());
        f.metadata.insert("camal.codebook".into(), self.codebook.clone());
        f.write(path)
    }

    /// Loads a projection file by mapping it; its identity is recomputed from its
    /// contents, so a damaged file is refused.
    pub fn load(path: &Path) -> Result<Projection> {
        let kind = Kind::Projection;
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: camal writes these files atomically and never in place; read-only.
        let map = Arc::new(unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?);
        let bytes: &[u8] = &map;
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| kind.error(path, format!("{e} (the file is truncated or is not a safetensors file)")))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| kind.error(path, e.to_string()))?;
        let meta = meta.metadata().clone().unwrap_or_default();
        if meta.get("camal.kind").map(String::as_str) != Some("projection") {
            return Err(kind.error(path, "not a camal projection (metadata camal.kind is not \"projection\")"));
        }
        let tensor = |name: &str, dtype: Dtype| {
            let t = st.tensor(name).map_err(|_| kind.error(path, format!("missing tensor {name:?}")))?;
            if t.dtype() != dtype {
                return Err(kind.error(path, format!("tensor {name:?} is {:?}, not {dtype:?}", t.dtype())));
            }
            Ok((t.shape().to_vec(), t.data().as_ptr() as usize - bytes.as_ptr() as usize, t.data().len()))
        };
        let (shape, off, len) = tensor("rows", Dtype::F16)?;
        if shape.len() != 2 || shape[0] == 0 {
            return Err(kind.error(path, format!("tensor \"rows\" should be a 2-d matrix, found shape {shape:?}")));
        }
        let (dims, input) = (shape[0], shape[1]);
        let rows: Slab<f16> = slab(&map, off, len / 2);
        let (_, moff, mlen) = tensor("mean", Dtype::F32)?;
        let mean: Vec<f32> = bytemuck::pod_collect_to_vec(&bytes[moff..moff + mlen]);
        let eigenvalues: Vec<f64> = match tensor("eigenvalues", Dtype::F32) {
            Ok((_, o, l)) => {
                bytemuck::pod_collect_to_vec::<u8, f32>(&bytes[o..o + l]).iter().map(|&v| v as f64).collect()
            }
            Err(_) => Vec::new(),
        };
        if mean.len() != input {
            return Err(kind.error(path, format!("a {dims} x {input} matrix with a mean of {}", mean.len())));
        }
        if rows.iter().any(|v| !v.is_finite()) || mean.iter().any(|v| !v.is_finite()) {
            return Err(kind.error(path, "it holds non-finite values"));
        }
        let whitening = meta.get("camal.whitening").and_then(|w| w.parse().ok()).unwrap_or(WHITENING);
        let mut p = Self::from_parts(input, dims, mean, rows, eigenvalues, whitening);
        if meta.get("camal.identity") != Some(&p.identity) {
            return Err(kind.error(path, "its contents do not match its identity (the file was modified or damaged)"));
        }
        p.trained_on = meta.get("camal.trained_on").cloned().unwrap_or_default();
        p.codebook = meta.get("camal.codebook").cloned().unwrap_or_default();
        Ok(p)
    }
}

/// Frames projected in blocks of this many: one read of the matrix per block.
pub const BLOCK: usize = 32;

/// Descriptors on their way through an optional projection, in blocks: each goes out,
/// projected (or as it came when there is no projection), with what the caller
/// attached to it, in arrival order. Buffers are reused from block to block.
pub struct Projected<T> {
    projection: Option<Arc<Projection>>,
    block: Vec<f32>,
    tags: Vec<T>,
    out: Vec<f32>,
    scratch: Vec<f32>,
}

impl<T> Projected<T> {
    pub fn new(projection: Option<Arc<Projection>>) -> Self {
        Projected { projection, block: Vec::new(), tags: Vec::new(), out: Vec::new(), scratch: Vec::new() }
    }

    /// Dimensions of what comes out, given the full descriptor's.
    pub fn dims(&self, full: usize) -> usize {
        self.projection.as_ref().map_or(full, |p| p.dims())
    }

    /// Adds a descriptor; emits the block when it is full.
    pub fn push<E>(
        &mut self,
        descriptor: &[f32],
        tag: T,
        emit: &mut impl FnMut(&[f32], T) -> std::result::Result<(), E>,
    ) -> std::result::Result<(), E> {
        if self.projection.is_none() {
            return emit(descriptor, tag);
        }
        self.block.extend_from_slice(descriptor);
        self.tags.push(tag);
        if self.tags.len() >= BLOCK {
            self.flush(emit)?;
        }
        Ok(())
    }

    /// Projects and emits what is waiting.
    pub fn flush<E>(
        &mut self,
        emit: &mut impl FnMut(&[f32], T) -> std::result::Result<(), E>,
    ) -> std::result::Result<(), E> {
        let Some(p) = &self.projection else { return Ok(()) };
        if self.tags.is_empty() {
            return Ok(());
        }
        p.apply(&self.block, &mut self.out, &mut self.scratch);
        self.block.clear();
        let d = p.dims();
        let mut first_error = None;
        for (i, tag) in self.tags.drain(..).enumerate() {
            if first_error.is_none() {
                if let Err(e) = emit(&self.out[i * d..(i + 1) * d], tag) {
                    first_error = Some(e);
                }
            }
        }
        first_error.map_or(Ok(()), Err)
    }
}

/// `G = X X^T` (`n x n`, f64) of `n` rows of `dim`, in blocks of rows widened once.
fn gram(n: usize, dim: usize, row: &(dyn Fn(usize, usize, &mut [f32]) + Sync)) -> Vec<f64> {
    let mut g = vec![0f64; n * n];
    let mut block = Vec::new();
    let mut out = vec![0f32; n * GRAM_BLOCK];
    for b0 in (0..n).step_by(GRAM_BLOCK) {
        let b = GRAM_BLOCK.min(n - b0);
        block.resize(b * dim, 0.0);
        for (i, r) in block.chunks_exact_mut(dim).enumerate() {
            row(b0 + i, 0, r);
        }
        // out[r * b + q] = x_r . x_(b0 + q)
        crate::gemm::widened_products(b, n, dim, &block, row, &mut out[..n * b]);
        for r in 0..n {
            for q in 0..b {
                g[(b0 + q) * n + r] = out[r * b + q] as f64;
            }
        }
    }
    // Symmetric by construction up to rounding; make it exactly so.
    for i in 0..n {
        for j in 0..i {
            let v = 0.5 * (g[i * n + j] + g[j * n + i]);
            g[i * n + j] = v;
            g[j * n + i] = v;
        }
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Descriptors with a few strong shared directions plus weak specific ones.
    fn data(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let basis: Vec<Vec<f32>> = (0..6).map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect()).collect();
        let mut out = Vec::with_capacity(n * dim);
        for _ in 0..n {
            let mut v: Vec<f32> = (0..dim).map(|_| 0.05 * rng.random_range(-1.0..1.0)).collect();
            for (k, b) in basis.iter().enumerate() {
                let w = rng.random_range(-1.0..1.0) / (k + 1) as f32;
                v.iter_mut().zip(b).for_each(|(x, &y)| *x += w * y);
            }
            let norm = crate::simd::dot(&v, &v).sqrt();
            out.extend(v.iter().map(|x| x / norm));
        }
        out
    }

    fn half(v: &[f32]) -> Vec<f16> {
        let mut h = vec![f16::ZERO; v.len()];
        h.convert_from_f32_slice(v);
        h
    }

    /// The projected training set is white: unit-length rows aside, its components
    /// are uncorrelated with equal spread (up to the regularisation).
    #[test]
    fn projected_reference_is_decorrelated() {
        let (n, dim, k) = (60, 700, 8);
        let x = data(n, dim, 1);
        let p = Projection::learn_with(&half(&x), dim, k, 0.5).unwrap();
        assert_eq!(p.dims(), k);
        // Raw whitened coordinates (before unit scaling): covariance ~ identity * n / (1 + shrink).
        let mut y = vec![0f32; n * k];
        let mut scratch = Vec::new();
        let widen = |r: usize, d0: usize, dst: &mut [f32]| {
            p.rows[r * dim + d0..r * dim + d0 + dst.len()].convert_to_f32_slice(dst)
        };
        scratch.resize(k * n, 0.0);
        crate::gemm::widened_products(n, k, dim, &x, &widen, &mut scratch);
        for q in 0..n {
            for j in 0..k {
                y[q * k + j] = scratch[j * n + q] - p.bias[j];
            }
        }
        for a in 0..k {
            for b in 0..k {
                let c: f64 = (0..n).map(|q| y[q * k + a] as f64 * y[q * k + b] as f64).sum();
                if a == b {
                    let l = p.eigenvalues[a];
                    let mean_l = p.eigenvalues.iter().sum::<f64>() / k as f64;
                    let want = l / (l + SHRINK * mean_l);
                    assert!((c - want).abs() < 0.02, "component {a}: variance {c} vs {want}");
                } else {
                    assert!(c.abs() < 0.02, "components {a},{b} correlate: {c}");
                }
            }
        }
    }

    #[test]
    fn dims_are_capped_at_the_rank_and_round_trip_through_a_file() {
        let (n, dim) = (20, 300);
        let x = data(n, dim, 2);
        let p = Projection::learn(&half(&x), dim, 64).unwrap();
        assert_eq!(p.dims(), n - 1);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        p.save(&path).unwrap();
        let q = Projection::load(&path).unwrap();
        assert_eq!(q.identity, p.identity);
        let (mut a, mut b, mut s) = (Vec::new(), Vec::new(), Vec::new());
        p.apply(&x, &mut a, &mut s);
        q.apply(&x, &mut b, &mut s);
        assert_eq!(a, b);
        for r in a.chunks(p.dims()) {
            assert!((crate::simd::dot(r, r) - 1.0).abs() < 1e-4);
        }
        let mut bytes = std::fs::read(&path).unwrap();
        let at = bytes.len() - 100;
        bytes[at] ^= 0x40;
        std::fs::write(&path, &bytes).unwrap();
        let e = Projection::load(&path).unwrap_err().to_string();
        assert!(e.contains("p.safetensors"), "{e}");
        assert!(Projection::learn(&half(&x[..2 * dim]), dim, 4).is_err());
    }
}
