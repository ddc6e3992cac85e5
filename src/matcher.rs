//! The matcher stage (METHOD.md 1.6): cosine scores of a query against every
//! reference (descriptors are unit length, so a dot product), best K kept.
//!
//! One query is a matrix-vector product; queries known in advance are scored in
//! blocks as one GEMM, which is what makes batched matching compute-bound.

use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

use crate::database::Database;
use crate::gemm::sgemm_nt;

/// References converted to f32 at a time for the batched GEMM.
const TILE: usize = 64;

/// One candidate: reference index and score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub reference: usize,
    pub score: f32,
}

/// Dot product of an f16 row and an f32 query. With F16C and FMA (x86-64-v3, the
/// build's baseline) the halves are widened in registers as they stream in, so a pass
/// over the database runs at memory speed; otherwise through a small buffer.
fn dot_f16(row: &[half::f16], query: &[f32]) -> f32 {
    #[cfg(all(target_arch = "x86_64", target_feature = "f16c", target_feature = "fma"))]
    {
        dot_f16_f16c(row, query)
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "f16c", target_feature = "fma")))]
    {
        let mut buf = [0f32; 512];
        let mut acc = 0f32;
        for (r, q) in row.chunks(512).zip(query.chunks(512)) {
            let b = &mut buf[..r.len()];
            r.convert_to_f32_slice(b);
            acc += crate::simd::dot(b, q);
        }
        acc
    }
}

#[cfg(all(target_arch = "x86_64", target_feature = "f16c", target_feature = "fma"))]
fn dot_f16_f16c(row: &[half::f16], query: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = row.len().min(query.len());
    let whole = n / 32 * 32;
    // SAFETY: every load reads 8 elements at an offset below `whole <= n`, inside both
    // slices; F16C and FMA are enabled at compile time (the cfg above).
    let mut sum = unsafe {
        let (r, q) = (row.as_ptr() as *const __m128i, query.as_ptr());
        let mut acc = [_mm256_setzero_ps(); 4];
        for i in (0..whole).step_by(32) {
            for (l, a) in acc.iter_mut().enumerate() {
                let j = i + 8 * l;
                let h = _mm256_cvtph_ps(_mm_loadu_si128(r.add(j / 8)));
                *a = _mm256_fmadd_ps(h, _mm256_loadu_ps(q.add(j)), *a);
            }
        }
        let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), s);
        lanes.iter().sum::<f32>()
    };
    for i in whole..n {
        sum += row[i].to_f32() * query[i];
    }
    sum
}

/// Scores one query against the database into `scores` (len = references): one pass
/// over the database, split across threads.
pub fn score_one(db: &Database, query: &[f32], scores: &mut Vec<f32>) {
    scores.resize(db.len(), 0.0);
    let dim = db.dim;
    scores.par_iter_mut().with_min_len(8).enumerate().for_each(|(i, s)| {
        *s = dot_f16(&db.descriptors[i * dim..(i + 1) * dim], query);
    });
}

/// Scores `queries` (`m x dim`) against the database: `m x references`, row-major.
/// References are widened to f32 a tile at a time and multiplied as one GEMM, so the
/// database is read once per call whatever `m`.
pub fn score_many(db: &Database, queries: &[f32], scores: &mut Vec<f32>) {
    let (dim, refs) = (db.dim, db.len());
    let m = queries.len() / dim;
    scores.resize(m * refs, 0.0);
    let mut tile = vec![0f32; TILE * dim];
    let mut part = vec![0f32; m * TILE];
    for r0 in (0..refs).step_by(TILE) {
        let n = TILE.min(refs - r0);
        tile[..n * dim].convert_from_f16_slice_par(&db.descriptors[r0 * dim..(r0 + n) * dim]);
        sgemm_nt(m, n, dim, queries, &tile[..n * dim], &mut part[..m * n]);
        for q in 0..m {
            scores[q * refs + r0..q * refs + r0 + n].copy_from_slice(&part[q * n..(q + 1) * n]);
        }
    }
}

trait ConvertPar {
    fn convert_from_f16_slice_par(&mut self, src: &[half::f16]);
}

impl ConvertPar for [f32] {
    /// f16 -> f32 of a large slice, split across threads.
    fn convert_from_f16_slice_par(&mut self, src: &[half::f16]) {
        self.par_chunks_mut(1 << 14).zip(src.par_chunks(1 << 14)).for_each(|(d, s)| s.convert_to_f32_slice(d));
    }
}

/// The `k` best of `scores`, best first; ties go to the lower reference index.
pub fn top_k(scores: &[f32], k: usize, order: &mut Vec<u32>, out: &mut Vec<Candidate>) {
    order.clear();
    order.extend(0..scores.len() as u32);
    let k = k.min(scores.len());
    let cmp = |a: &u32, b: &u32| scores[*b as usize].total_cmp(&scores[*a as usize]).then(a.cmp(b));
    if k > 0 && k < order.len() {
        order.select_nth_unstable_by(k - 1, cmp);
    }
    order.truncate(k);
    order.sort_unstable_by(cmp);
    out.clear();
    out.extend(order.iter().map(|&r| Candidate { reference: r as usize, score: scores[r as usize] }));
}

/// Matches every query (`m x dim`) against the database, in blocks of queries so the
/// score matrix stays small whatever the counts.
pub fn match_all(db: &Database, queries: &[f32], k: usize) -> Vec<Vec<Candidate>> {
    let block = 256;
    let mut scores = Vec::new();
    let mut order = Vec::new();
    let mut out = Vec::new();
    let mut all = Vec::with_capacity(queries.len() / db.dim.max(1));
    for chunk in queries.chunks(block * db.dim) {
        score_many(db, chunk, &mut scores);
        for row in scores.chunks(db.len().max(1)) {
            top_k(row, k, &mut order, &mut out);
            all.push(out.clone());
        }
    }
    all
}
