//! The matcher stage (METHOD.md 1.6): cosine scores of a query against every
//! reference (descriptors are unit length, so a dot product), best K kept.
//!
//! One query is a matrix-vector product, bound by memory bandwidth: its kernels
//! (F16C for half-precision rows, integer multiply-adds for 8-bit ones) widen the
//! database rows in registers as they stream in. Queries known in advance are scored
//! in blocks as GEMMs, which is what makes batched matching compute-bound.

use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

use std::sync::Arc;

use crate::database::{Database, Rows};
use crate::index::{Index, SearchParams, SearchScratch};
use crate::projection::Projection;

#[cfg(test)]
use crate::gemm::{SPAN, TILE};

/// One candidate: reference index and score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    pub reference: usize,
    pub score: f32,
}

/// Dot product of an f16 row and an f32 query through a small buffer: the portable
/// path (with F16C, [`dot2_f16`] widens in registers).
fn dot_f16(row: &[half::f16], query: &[f32]) -> f32 {
    let mut buf = [0f32; 512];
    let mut acc = 0f32;
    for (r, q) in row.chunks(512).zip(query.chunks(512)) {
        let b = &mut buf[..r.len()];
        r.convert_to_f32_slice(b);
        acc += crate::simd::dot(b, q);
    }
    acc
}

/// Scores one query against the database into `scores` (len = references): one pass
/// over the database, split across threads, two references at a time so each query
/// load from cache serves two database rows.
pub fn score_one(db: &Database, query: &[f32], scores: &mut Vec<f32>) {
    scores.resize(db.len(), 0.0);
    let dim = db.dim;
    let pairs = scores.par_chunks_mut(2).with_min_len(4).enumerate();
    match &db.descriptors {
        Rows::F16(h) => pairs.for_each(|(p, s)| {
            let i = 2 * p;
            let r0 = &h[i * dim..(i + 1) * dim];
            // A lone last row goes through the same kernel as a pair, so a row's score
            // does not depend on its neighbours (shards of a map give the same bits).
            let r1 = if s.len() == 2 { &h[(i + 1) * dim..(i + 2) * dim] } else { r0 };
            let (a, b) = dot2_f16(r0, r1, query);
            s[0] = a;
            if s.len() == 2 {
                s[1] = b;
            }
        }),
        Rows::I8 { values, scales } => {
            // The query as 16-bit integers too (relative error 1.5e-5), so a pair of
            // rows is integer multiply-adds: twice the elements per instruction of
            // widening to f32.
            QUERY16.with_borrow_mut(|q16| {
                let qs = quantise_i16(query, q16);
                let q16 = &*q16;
                pairs.for_each(|(p, s)| {
                    let i = 2 * p;
                    let r0 = &values[i * dim..(i + 1) * dim];
                    let r1 = if s.len() == 2 { &values[(i + 1) * dim..(i + 2) * dim] } else { r0 };
                    let (a, b) = dot2_i8(r0, r1, q16);
                    s[0] = a * scales[i] * qs;
                    if s.len() == 2 {
                        s[1] = b * scales[i + 1] * qs;
                    }
                });
            });
        }
    }
}

thread_local! {
    /// The current query in 16 bits, reused from query to query.
    static QUERY16: std::cell::RefCell<Vec<i16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `q16 = round(query / scale)` with `scale = max |query| / 32767`; returns the scale.
fn quantise_i16(query: &[f32], q16: &mut Vec<i16>) -> f32 {
    let max = query.iter().fold(0f32, |m, v| m.max(v.abs()));
    let scale = if max > 0.0 { max / 32767.0 } else { 1.0 };
    q16.clear();
    q16.extend(query.iter().map(|&v| (v / scale).round().clamp(-32767.0, 32767.0) as i16));
    scale
}

/// Two dot products of 8-bit rows against the same 16-bit query (unscaled).
fn dot2_i8(r0: &[i8], r1: &[i8], query: &[i16]) -> (f32, f32) {
    let n = r0.len().min(r1.len()).min(query.len());
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    let (whole, mut s0, mut s1) = if !crate::cpu::simd() {
        (0, 0f32, 0f32)
    } else {
        use std::arch::x86_64::*;
        // Each 32-bit lane gains at most 2 * 127 * 32767 per step, so flush to f32
        // every 128 steps, before 2^31.
        const FLUSH: usize = 128;
        let whole = n / 16 * 16;
        // SAFETY: every load reads 16 elements at an offset below `whole <= n`,
        // inside all three slices; AVX2 is enabled at compile time (the cfg above).
        let (a, b) = unsafe {
            let (p0, p1, q) = (r0.as_ptr(), r1.as_ptr(), query.as_ptr());
            let (mut f0, mut f1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
            for start in (0..whole).step_by(16 * FLUSH) {
                let (mut a0, mut a1) = (_mm256_setzero_si256(), _mm256_setzero_si256());
                for i in (start..whole.min(start + 16 * FLUSH)).step_by(16) {
                    let qv = _mm256_loadu_si256(q.add(i) as *const __m256i);
                    let w0 = _mm256_cvtepi8_epi16(_mm_loadu_si128(p0.add(i) as *const __m128i));
                    let w1 = _mm256_cvtepi8_epi16(_mm_loadu_si128(p1.add(i) as *const __m128i));
                    a0 = _mm256_add_epi32(a0, _mm256_madd_epi16(w0, qv));
                    a1 = _mm256_add_epi32(a1, _mm256_madd_epi16(w1, qv));
                }
                f0 = _mm256_add_ps(f0, _mm256_cvtepi32_ps(a0));
                f1 = _mm256_add_ps(f1, _mm256_cvtepi32_ps(a1));
            }
            let mut lanes = [0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), f0);
            let a: f32 = lanes.iter().sum();
            _mm256_storeu_ps(lanes.as_mut_ptr(), f1);
            (a, lanes.iter().sum::<f32>())
        };
        (whole, a, b)
    };
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    let (whole, mut s0, mut s1) = (0, 0f32, 0f32);
    for i in whole..n {
        s0 += r0[i] as f32 * query[i] as f32;
        s1 += r1[i] as f32 * query[i] as f32;
    }
    (s0, s1)
}

/// Two dot products against the same query.
fn dot2_f16(r0: &[half::f16], r1: &[half::f16], query: &[f32]) -> (f32, f32) {
    #[cfg(all(target_arch = "x86_64", target_feature = "f16c", target_feature = "fma"))]
    if crate::cpu::simd() {
        use std::arch::x86_64::*;
        let n = r0.len().min(r1.len()).min(query.len());
        let whole = n / 16 * 16;
        // SAFETY: every load reads 8 elements at an offset below `whole <= n`, inside
        // all three slices; F16C and FMA are enabled at compile time (the cfg above).
        let (mut s0, mut s1) = unsafe {
            let (p0, p1, q) = (r0.as_ptr() as *const __m128i, r1.as_ptr() as *const __m128i, query.as_ptr());
            let mut acc = [_mm256_setzero_ps(); 4];
            for i in (0..whole).step_by(16) {
                let (qa, qb) = (_mm256_loadu_ps(q.add(i)), _mm256_loadu_ps(q.add(i + 8)));
                acc[0] = _mm256_fmadd_ps(_mm256_cvtph_ps(_mm_loadu_si128(p0.add(i / 8))), qa, acc[0]);
                acc[1] = _mm256_fmadd_ps(_mm256_cvtph_ps(_mm_loadu_si128(p0.add(i / 8 + 1))), qb, acc[1]);
                acc[2] = _mm256_fmadd_ps(_mm256_cvtph_ps(_mm_loadu_si128(p1.add(i / 8))), qa, acc[2]);
                acc[3] = _mm256_fmadd_ps(_mm256_cvtph_ps(_mm_loadu_si128(p1.add(i / 8 + 1))), qb, acc[3]);
            }
            let mut lanes = [0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), _mm256_add_ps(acc[0], acc[1]));
            let a: f32 = lanes.iter().sum();
            _mm256_storeu_ps(lanes.as_mut_ptr(), _mm256_add_ps(acc[2], acc[3]));
            (a, lanes.iter().sum::<f32>())
        };
        for i in whole..n {
            s0 += r0[i].to_f32() * query[i];
            s1 += r1[i].to_f32() * query[i];
        }
        return (s0, s1);
    }
    (dot_f16(r0, query), dot_f16(r1, query))
}

/// Scores `queries` (`m x dim`) against the database: `m x references`, row-major,
/// as GEMMs on tiles of rows widened in cache ([`crate::gemm::widened_products`]).
pub fn score_many(db: &Database, queries: &[f32], scores: &mut Vec<f32>) {
    let (dim, refs) = (db.dim, db.len());
    let m = queries.len() / dim.max(1);
    scores.resize(m * refs, 0.0);
    if m == 0 || refs == 0 {
        return;
    }
    // Reference-major while blocks are scored, so each block owns a contiguous run.
    let mut by_ref = vec![0f32; refs * m];
    let widen = |r: usize, d0: usize, row: &mut [f32]| {
        let (at, w) = (r * dim + d0, row.len());
        match &db.descriptors {
            Rows::F16(h) => h[at..at + w].convert_to_f32_slice(row),
            Rows::I8 { values, scales } => {
                for (o, &q) in row.iter_mut().zip(&values[at..at + w]) {
                    *o = scales[r] * q as f32;
                }
            }
        }
    };
    crate::gemm::widened_products(m, refs, dim, queries, &widen, &mut by_ref);
    crate::simd::transpose(&by_ref, refs, m, scores);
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

/// Queries are matched in blocks of this many by default: one pass over the database
/// per block instead of per query (the database is far larger than the caches), while
/// memory stays bounded whatever the length of the query log.
pub const BLOCK: usize = 32;

/// One query matched by a [`BlockMatcher`]: what the caller attached to it, its scores
/// against every reference, and the best candidates.
#[derive(Debug)]
pub struct Matched<'a, T> {
    pub tag: T,
    /// Scores against every reference (empty when an index chose the candidates).
    pub scores: &'a [f32],
    /// With an index: the candidates it found, re-ranked by exact score, best first.
    pub candidates: &'a [Candidate],
    /// The best `top_k` references, best first.
    pub top: &'a [Candidate],
    /// This query's share of the block's matching time.
    pub ms: f64,
    /// The query's descriptor as the database's rows are (projected when they are), for
    /// scoring more rows exactly.
    pub query: &'a [f32],
}

/// What a [`BlockMatcher`] scores its queries against: one of three modes.
#[derive(Debug, Default)]
pub enum Search {
    /// Every reference of the database given to `push` and `flush`, exactly (one GEMM
    /// per block of queries).
    #[default]
    Exact,
    /// The candidates an approximate index finds, re-ranked exactly.
    Index(Arc<Index>, SearchParams),
    /// A map held as shards (the database given to `push` and `flush` then only names
    /// the references: see [`Database::catalog`]): with `params`, searched by their
    /// indexes ([`search_shards`]), else scored in full, shard by shard.
    Shards { shards: Vec<Shard>, params: Option<SearchParams> },
}

/// The matcher stage of a stream: queries arrive one by one and are scored in blocks
/// (GEMMs) against the database, then handed on in arrival order with their scores and
/// top candidates. Buffers are reused from block to block.
#[derive(Debug)]
pub struct BlockMatcher<T> {
    block_size: usize,
    /// Full descriptors are projected, a block at a time, before they are scored.
    projection: Option<Arc<Projection>>,
    projected: Vec<f32>,
    scratch: Vec<f32>,
    search: Search,
    found: Vec<Vec<Candidate>>,
    top_k: usize,
    block: Vec<f32>,
    tags: Vec<T>,
    scores: Vec<f32>,
    order: Vec<u32>,
    top: Vec<Candidate>,
}

impl<T> BlockMatcher<T> {
    /// A matcher keeping `top_k` candidates, scoring `block_size` queries at a time.
    pub fn new(top_k: usize, block_size: usize) -> Self {
        let block_size = block_size.max(1);
        BlockMatcher {
            block_size,
            projection: None,
            projected: Vec::new(),
            scratch: Vec::new(),
            search: Search::Exact,
            found: Vec::new(),
            top_k: top_k.max(1),
            block: Vec::new(),
            tags: Vec::with_capacity(block_size),
            scores: Vec::new(),
            order: Vec::new(),
            top: Vec::new(),
        }
    }

    /// Queries arrive as full descriptors and are projected before scoring (the
    /// database holds projected ones).
    pub fn with_projection(mut self, projection: Option<Arc<Projection>>) -> Self {
        self.projection = projection;
        self
    }

    /// What queries are scored against (default: every reference, exactly).
    pub fn with_search(mut self, search: Search) -> Self {
        self.search = search;
        self
    }

    /// Queries waiting for their block.
    pub fn pending(&self) -> usize {
        self.tags.len()
    }

    /// Adds a query; when the block is full, scores it and calls `done` for each of
    /// its queries in order.
    pub fn push<E: From<crate::Error>>(
        &mut self,
        db: &Database,
        descriptor: &[f32],
        tag: T,
        done: &mut impl FnMut(Matched<'_, T>) -> Result<(), E>,
    ) -> Result<(), E> {
        self.block.extend_from_slice(descriptor);
        self.tags.push(tag);
        if self.tags.len() >= self.block_size {
            self.flush(db, done)?;
        }
        Ok(())
    }

    /// Scores the queries waiting (a partial block at the end of a stream).
    pub fn flush<E: From<crate::Error>>(
        &mut self,
        db: &Database,
        done: &mut impl FnMut(Matched<'_, T>) -> Result<(), E>,
    ) -> Result<(), E> {
        if self.tags.is_empty() {
            return Ok(());
        }
        let t = std::time::Instant::now();
        let queries = match &self.projection {
            Some(p) => {
                p.apply(&self.block, &mut self.projected, &mut self.scratch);
                &self.projected
            }
            None => &self.block,
        };
        let m = self.tags.len();
        let searched = match &self.search {
            Search::Shards { shards, params: Some(params) } => {
                Some(search_each(&mut self.found, queries, db.dim, m, &|q, scratch, cands, out| {
                    search_shards(shards, q, params, scratch, cands, out)
                }))
            }
            Search::Index(index, params) => {
                Some(search_each(&mut self.found, queries, db.dim, m, &|q, scratch, cands, out| {
                    index.search(q, params, scratch, cands);
                    rerank(db, q, cands, out)
                }))
            }
            Search::Shards { shards, params: None } => {
                // Full rows, shard by shard into their columns: the same scores as one
                // database of every row.
                let total: usize = shards.iter().map(|s| s.db.len()).sum();
                self.scores.resize(m * total, 0.0);
                let mut part = Vec::new();
                let mut col = 0;
                for s in shards {
                    score_many(&s.db, queries, &mut part);
                    let n = s.db.len();
                    for q in 0..m {
                        self.scores[q * total + col..q * total + col + n].copy_from_slice(&part[q * n..(q + 1) * n]);
                    }
                    col += n;
                }
                None
            }
            Search::Exact => {
                score_many(db, queries, &mut self.scores);
                None
            }
        };
        let candidates_only = searched.is_some();
        if let Some(result) = searched {
            self.scores.clear();
            if let Err(e) = result {
                self.block.clear();
                self.tags.clear();
                return Err(e.into());
            }
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / m as f64;
        let refs = db.len();
        let dim = queries.len() / m;
        let mut first_error = None;
        for (i, tag) in self.tags.drain(..).enumerate() {
            if first_error.is_some() {
                continue;
            }
            let query = &queries[i * dim..(i + 1) * dim];
            let result = if candidates_only {
                let c = &self.found[i];
                done(Matched { tag, scores: &[], candidates: c, top: &c[..self.top_k.min(c.len())], ms, query })
            } else {
                let row = &self.scores[i * refs..(i + 1) * refs];
                top_k(row, self.top_k, &mut self.order, &mut self.top);
                done(Matched { tag, scores: row, candidates: &[], top: &self.top, ms, query })
            };
            if let Err(e) = result {
                first_error = Some(e);
            }
        }
        self.block.clear();
        first_error.map_or(Ok(()), Err)
    }
}

/// The search's answer for each of the `m` queries of a block (`dim` wide) into
/// `found`, queries in parallel; the first error is returned.
#[allow(clippy::type_complexity)]
fn search_each(
    found: &mut Vec<Vec<Candidate>>,
    queries: &[f32],
    dim: usize,
    m: usize,
    search: &(dyn Fn(&[f32], &mut SearchScratch, &mut Vec<(u32, f32)>, &mut Vec<Candidate>) -> crate::Result<()>
          + Sync),
) -> crate::Result<()> {
    found.resize_with(m, Vec::new);
    found[..m]
        .par_iter_mut()
        .enumerate()
        .map_init(
            || (SearchScratch::default(), Vec::new()),
            |(scratch, cands), (i, out)| search(&queries[i * dim..(i + 1) * dim], scratch, cands, out),
        )
        .collect::<Vec<_>>()
        .into_iter()
        .find(Result::is_err)
        .unwrap_or(Ok(()))
}

/// Exact scores of an index's candidates (database rows) against `query`, best first,
/// ties to the lower row: the same kernel as a full scan, so a candidate scores the
/// same bits either way and shards merge exactly. Each candidate's block of rows is
/// checked against the file's CRC the first time it is used.
pub fn rerank(db: &Database, query: &[f32], candidates: &[(u32, f32)], out: &mut Vec<Candidate>) -> crate::Result<()> {
    out.clear();
    for &(r, _) in candidates {
        let r = r as usize;
        if r >= db.len() {
            continue;
        }
        out.push(Candidate { reference: r, score: exact_score(db, query, r)? });
    }
    out.sort_unstable_by(|a, b| b.score.total_cmp(&a.score).then(a.reference.cmp(&b.reference)));
    Ok(())
}

/// Exact scores of database rows against `query`, in the order given (the kernel of
/// [`rerank`], so they are the candidates' scores bit for bit); rows out of range, or
/// of a database without its rows (a shard set's catalogue), score NaN.
pub fn score_rows(db: &Database, query: &[f32], rows: &[usize], out: &mut Vec<f32>) -> crate::Result<()> {
    out.clear();
    for &r in rows {
        out.push(if r < db.len() && db.has_rows() { exact_score(db, query, r)? } else { f32::NAN });
    }
    Ok(())
}

/// One row's exact score, its block checked against the file's CRC the first time.
fn exact_score(db: &Database, query: &[f32], r: usize) -> crate::Result<f32> {
    let dim = db.dim;
    db.verify_rows(r..r + 1)?;
    Ok(match &db.descriptors {
        Rows::F16(h) => {
            let row = &h[r * dim..(r + 1) * dim];
            dot2_f16(row, row, query).0
        }
        Rows::I8 { values, scales } => {
            let row = &values[r * dim..(r + 1) * dim];
            QUERY16.with_borrow_mut(|q16| {
                let qs = quantise_i16(query, q16);
                dot2_i8(row, row, q16).0 * scales[r] * qs
            })
        }
    })
}

/// One shard of a map: a database of consecutive rows of it (from `first_row` on) and,
/// optionally, its index. A map's shards share their index's quantisers.
#[derive(Debug)]
pub struct Shard {
    pub db: Database,
    pub index: Option<Arc<Index>>,
}

/// Searches a map held as shards with indexes, and answers exactly as one index of
/// the whole map would: each shard's approximate candidates (their estimated scores do
/// not depend on the other rows) are merged, the best `params.candidates` of them all
/// kept, and those re-ranked exactly from the shard that holds each. References in
/// `out` are rows of the whole map (counted from the first shard's first row).
pub fn search_shards(
    shards: &[Shard],
    query: &[f32],
    params: &SearchParams,
    scratch: &mut SearchScratch,
    found: &mut Vec<(u32, f32)>,
    out: &mut Vec<Candidate>,
) -> crate::Result<()> {
    let base = shards.first().map_or(0, |s| s.db.first_row);
    let mut all: Vec<(usize, f32)> = Vec::new();
    for s in shards {
        let Some(ix) = &s.index else { continue };
        ix.search(query, params, scratch, found);
        let offset = s.db.first_row - base;
        all.extend(found.iter().map(|&(r, a)| (r as usize + offset, a)));
    }
    all.sort_unstable_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    all.truncate(params.candidates);
    out.clear();
    let mut one = Vec::new();
    for (row, _) in all {
        let k = shards.partition_point(|s| s.db.first_row - base <= row) - 1;
        let s = &shards[k];
        let local = row - (s.db.first_row - base);
        rerank(&s.db, query, &[(local as u32, 0.0)], &mut one)?;
        out.extend(one.iter().map(|c| Candidate { reference: row, score: c.score }));
    }
    out.sort_unstable_by(|a, b| b.score.total_cmp(&a.score).then(a.reference.cmp(&b.reference)));
    Ok(())
}

/// Merges per-shard answers (each best first, references already global) into the
/// best `k` of them all, ties to the lower reference: what one database holding
/// every shard's rows would answer.
pub fn merge(shards: &[&[Candidate]], k: usize) -> Vec<Candidate> {
    let mut all: Vec<Candidate> = shards.iter().flat_map(|s| s.iter().copied()).collect();
    all.sort_unstable_by(|a, b| b.score.total_cmp(&a.score).then(a.reference.cmp(&b.reference)));
    all.truncate(k);
    all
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Batched scores equal single-query scores, on sizes that are not multiples of
    /// the blocks (references, dimensions) and on a single query.
    #[test]
    fn batched_scores_equal_single_query_scores() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for (refs, dim, m) in [(300, 3000, 5), (1, 17, 1), (TILE + 1, SPAN * 2 + 3, 3), (7, 5000, 1)] {
            let mut db = Database::new(dim, String::new(), String::new());
            let mut v = vec![0f32; dim];
            for i in 0..refs {
                v.iter_mut().for_each(|x| *x = rng.random_range(-1.0..1.0));
                db.push(&v, i as i64, i as i64, "");
            }
            let queries: Vec<f32> = (0..m * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            check(&db, &queries, m);
            // 8-bit storage: the same agreement, and scores close to half precision
            // (the quantisation error, relative to the row and query norms).
            let mut half = Vec::new();
            score_one(&db, &queries[..dim], &mut half);
            db.set_storage(crate::database::Storage::I8);
            check(&db, &queries, m);
            let mut i8s = Vec::new();
            score_one(&db, &queries[..dim], &mut i8s);
            // Rounding to steps of max/127 (max about 1) is uniform noise of
            // 1 / (127 sqrt 12) per element; times |query| = sqrt(dim / 3) for
            // uniform(-1, 1) entries, and five standard deviations.
            let tol = 5.0 / (127.0 * 12f32.sqrt()) * (dim as f32 / 3.0).sqrt() + 1e-3;
            for (a, b) in half.iter().zip(&i8s) {
                assert!((a - b).abs() <= tol, "{refs}x{dim}: i8 {b} vs f16 {a}");
            }
        }
    }

    fn check(db: &Database, queries: &[f32], m: usize) {
        let (refs, dim) = (db.len(), db.dim);
        let mut many = Vec::new();
        score_many(db, queries, &mut many);
        assert_eq!(many.len(), m * refs);
        let mut one = Vec::new();
        for q in 0..m {
            score_one(db, &queries[q * dim..(q + 1) * dim], &mut one);
            let query = &queries[q * dim..(q + 1) * dim];
            for (r, (a, b)) in many[q * refs..(q + 1) * refs].iter().zip(&one).enumerate() {
                assert!((a - b).abs() <= 1e-3 * (dim as f32).sqrt(), "{refs}x{dim} q {q} r {r}: {a} vs {b}");
                // And the single-query kernel (SIMD or portable) against the stored row
                // in float64.
                let exact: f64 = db.descriptor_f32(r).iter().zip(query).map(|(&x, &y)| x as f64 * y as f64).sum();
                assert!(
                    (*b as f64 - exact).abs() <= 1e-3 * (dim as f64).sqrt(),
                    "{refs}x{dim} q {q} r {r}: {b} vs float64 {exact}"
                );
            }
        }
    }
}
