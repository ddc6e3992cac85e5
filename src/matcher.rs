//! The matcher stage (METHOD.md 1.6): cosine scores of a query against every
//! reference (descriptors are unit length, so a dot product), best K kept.
//!
//! One query is a matrix-vector product; queries known in advance are scored in
//! blocks as one GEMM, which is what makes batched matching compute-bound.

use crate::database::Database;
use crate::vlad::gemm_nt;

/// One candidate: reference index and score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub reference: usize,
    pub score: f32,
}

/// Scores one query against the database into `scores` (len = references).
pub fn score_one(db: &Database, query: &[f32], scores: &mut Vec<f32>) {
    scores.resize(db.len(), 0.0);
    gemm_nt(db.len(), 1, db.dim, &db.descriptors, query, scores);
}

/// Scores `queries` (`m x dim`) against the database: `m x references`.
pub fn score_many(db: &Database, queries: &[f32], scores: &mut Vec<f32>) {
    let m = queries.len() / db.dim;
    scores.resize(m * db.len(), 0.0);
    gemm_nt(m, db.len(), db.dim, queries, &db.descriptors, scores);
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
