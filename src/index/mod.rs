//! Approximate nearest-neighbour candidates for large maps: an inverted file over
//! product-quantised residuals (IVF-ADC, Jégou, Douze and Schmid 2011), by inner
//! product.
//!
//! Layout. A coarse k-means quantiser cuts descriptor space into `lists` cells and
//! every database vector `x` joins the list of its nearest centre `c(x)`. The residual
//! `r = x - c(x)` is split into `pq_bytes` sub-vectors of `dim / pq_bytes` components;
//! each is replaced by the nearest of 256 codewords trained for its sub-space, one
//! byte. A list entry is then the database row (u32) and those bytes: `pq_bytes + 4`
//! bytes instead of `4 * dim`.
//!
//! Search. A query probes the `nprobe` lists whose centres are nearest to it (the
//! lists its own neighbours were most likely assigned to: nearest by Euclidean
//! distance, as assignment is, i.e. largest `q.c - |c|^2 / 2`) and scores every
//! entry there by the asymmetric estimate (exact query, quantised database).
//!
//! The inner-product residual trick: `q.x = q.c + q.r` and `q.r = sum_m q_m.r_m`, so
//! with the table `T_m[k] = q_m.C_m[k]` the estimate is `q.c_l + sum_m T_m[code_m]`.
//! For L2 the table would depend on the list (`|q - c - r|^2` couples `q - c` with `r`)
//! and have to be rebuilt for every probed list; for inner product it is built once
//! per query (`pq_bytes x 256` small dots) and `q.c_l` is a by-product of ranking the
//! lists. The scan is `pq_bytes` table loads and adds per entry.
//!
//! Determinism. An entry's score depends only on the query, the quantisers and its own
//! code, summed in a fixed order, and the candidates are the best by (score desc, row
//! asc), a total order. Hence shards made with [`Index::empty_like`] return candidate
//! lists that merge exactly into the single index's, and the order or batching in
//! which vectors were added does not matter (lists are kept sorted by row).
//!
//! The index only proposes candidates; the caller re-ranks them with the exact
//! vectors, so PQ error costs recall only when a true neighbour falls out of the
//! candidate list.

use std::borrow::Cow;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::vlad::{Codebook, KMeans};

/// Codewords per sub-quantiser: a code is one byte.
const KSUB: usize = 256;

/// Rows per coarse-assignment GEMM: large enough to keep the kernel efficient, small
/// enough that the `rows x lists` score matrix stays in the tens of MB.
const ASSIGN_BATCH: usize = 4096;

/// k-means stopping tolerance, relative to the data variance (as [`KMeans`]).
const TOLERANCE: f64 = 1e-4;

/// Build settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IndexParams {
    /// Coarse lists; 0 = automatic (about `4 * sqrt(n)` for `n` sample vectors,
    /// clamped to [1, 4096] and to the training rows / 39 so every centre is trained
    /// on enough vectors).
    pub lists: usize,
    /// PQ sub-quantisers, one byte each (8..=64 typical); must divide `dim`.
    pub pq_bytes: usize,
    /// At most this many training vectors (sampled with `seed` if more are given).
    pub train_rows: usize,
    /// k-means iterations (coarse and PQ).
    pub iterations: usize,
    pub seed: u64,
}

impl Default for IndexParams {
    fn default() -> Self {
        IndexParams { lists: 0, pq_bytes: 64, train_rows: 65_536, iterations: 20, seed: 0x5eed }
    }
}

/// Search settings: more lists and candidates = more recall, more time.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SearchParams {
    /// Lists scanned per query.
    pub nprobe: usize,
    /// Candidates returned per query (for the caller's exact re-rank).
    pub candidates: usize,
}

impl Default for SearchParams {
    fn default() -> Self {
        SearchParams { nprobe: 32, candidates: 256 }
    }
}

/// Per-query buffers, so that steady-state search does not allocate.
#[derive(Debug, Default, Clone)]
pub struct SearchScratch {
    coarse: Vec<f32>,
    order: Vec<u32>,
    table: Vec<[f32; KSUB]>,
    best: Vec<(f32, u32)>,
}

/// An IVF-PQ index of database rows (see the module documentation).
#[derive(Clone)]
pub struct Index {
    dim: usize,
    pq_bytes: usize,
    dsub: usize,
    /// As trained, with `lists` resolved.
    params: IndexParams,
    /// `lists x dim` centres (and their transpose for GEMM assignment).
    coarse: Codebook,
    /// `|c_l|^2 / 2`: turns `q.c_l` into the Euclidean ranking of lists.
    coarse_half_norms: Vec<f32>,
    /// `pq_bytes x 256 x dsub`.
    pq: Vec<f32>,
    /// `pq_bytes x dsub x 256`: encoding and the ADC table then vectorise across the
    /// 256 codewords.
    pq_t: Vec<f32>,
    /// `pq_bytes x 256` squared codeword norms, for nearest-codeword encoding.
    pq_norms: Vec<f32>,
    /// Per list: database rows, ascending.
    rows: Vec<Vec<u32>>,
    /// Per list: `pq_bytes` code bytes per entry, in the order of `rows`.
    codes: Vec<Vec<u8>>,
    /// Row ranges present, half-open, sorted, merged: a row added twice is refused.
    ranges: Vec<(u64, u64)>,
    entries: usize,
    /// Identity of the database this index indexes (set by the caller; saved).
    pub database: String,
}

impl std::fmt::Debug for Index {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Index")
            .field("dim", &self.dim)
            .field("lists", &self.lists())
            .field("pq_bytes", &self.pq_bytes)
            .field("entries", &self.entries)
            .field("database", &self.database)
            .finish_non_exhaustive()
    }
}

fn usage(reason: String) -> Error {
    Error::Usage(format!("index: {reason}"))
}

impl Index {
    /// Trains the coarse quantiser (k-means on the vectors) and a residual PQ (k-means
    /// per sub-space on the residuals `x - c(x)`) on `sample` (`t x dim`, row-major).
    /// The index has no entries yet.
    pub fn train(sample: &[f32], dim: usize, params: &IndexParams) -> Result<Index> {
        let m = params.pq_bytes;
        if dim == 0 || sample.len() % dim != 0 {
            return Err(usage(format!("{} training values are not whole vectors of dimension {dim}", sample.len())));
        }
        if m == 0 || dim % m != 0 {
            return Err(usage(format!(
                "pq_bytes {m} must divide the dimension {dim} (each code byte covers dim / pq_bytes components)"
            )));
        }
        if params.train_rows == 0 {
            return Err(usage("train_rows must be at least 1".into()));
        }
        if let Some(i) = sample.iter().position(|v| !v.is_finite()) {
            return Err(usage(format!("training vector {} holds a non-finite value", i / dim)));
        }
        let given = sample.len() / dim;
        let train: Cow<[f32]> = if given > params.train_rows {
            let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
            let mut pick = rand::seq::index::sample(&mut rng, given, params.train_rows).into_vec();
            // Sorted, so the sample reads memory in order and does not depend on the
            // sampler's output order.
            pick.sort_unstable();
            Cow::Owned(pick.iter().flat_map(|&i| &sample[i * dim..(i + 1) * dim]).copied().collect())
        } else {
            Cow::Borrowed(sample)
        };
        let t = train.len() / dim;
        if t < KSUB {
            return Err(usage(format!("training needs at least {KSUB} vectors (one per PQ codeword), got {t}")));
        }
        let lists = if params.lists == 0 {
            ((4.0 * (given as f64).sqrt()).round() as usize).clamp(1, 4096).min(t / 39).max(1)
        } else {
            params.lists
        };
        if lists > t {
            return Err(usage(format!("{lists} lists need at least as many training vectors, got {t}")));
        }
        let iterations = params.iterations.max(1);
        let km = KMeans { words: lists, max_iterations: iterations, tolerance: TOLERANCE, seed: params.seed };
        let (coarse, _) = km.train_with_progress(&train, dim, String::new(), &mut still_wanted).map_err(stopped)?;

        let mut residuals = train.into_owned();
        let (mut scratch, mut assign) = (crate::vlad::AssignScratch::default(), Vec::new());
        for chunk in residuals.chunks_mut(ASSIGN_BATCH * dim) {
            coarse.assign(chunk, &mut scratch, &mut assign);
            for (x, &l) in chunk.chunks_exact_mut(dim).zip(&assign) {
                let c = &coarse.centers[l as usize * dim..(l as usize + 1) * dim];
                x.iter_mut().zip(c).for_each(|(x, c)| *x -= c);
            }
        }
        drop(scratch);

        let dsub = dim / m;
        let books: Vec<Result<Vec<f32>>> = (0..m)
            .into_par_iter()
            .map(|j| {
                let sub: Vec<f32> =
                    residuals.chunks_exact(dim).flat_map(|r| &r[j * dsub..(j + 1) * dsub]).copied().collect();
                // Distinct seeds per sub-space, so sub-spaces with similar statistics
                // do not start from the same rows.
                let seed = params.seed ^ (j as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
                let km = KMeans { words: KSUB, max_iterations: iterations, tolerance: TOLERANCE, seed };
                km.train_with_progress(&sub, dsub, String::new(), &mut still_wanted)
                    .map(|(cb, _)| cb.centers)
                    .map_err(stopped)
            })
            .collect();
        let mut pq = Vec::with_capacity(m * KSUB * dsub);
        for b in books {
            pq.extend_from_slice(&b?);
        }
        let params = IndexParams { lists, iterations, ..*params };
        Ok(Index::from_parts(dim, params, coarse.centers, pq, String::new()))
    }

    /// An index with these quantisers and no entries.
    fn from_parts(dim: usize, params: IndexParams, centres: Vec<f32>, pq: Vec<f32>, database: String) -> Index {
        let (lists, m) = (params.lists, params.pq_bytes);
        let dsub = dim / m;
        let coarse = Codebook::new(lists, dim, centres, String::new());
        let coarse_half_norms = coarse.centers.chunks_exact(dim).map(|c| 0.5 * crate::simd::dot(c, c)).collect();
        let mut pq_t = vec![0.0; pq.len()];
        for j in 0..m {
            let book = &pq[j * KSUB * dsub..(j + 1) * KSUB * dsub];
            crate::simd::transpose(book, KSUB, dsub, &mut pq_t[j * KSUB * dsub..(j + 1) * KSUB * dsub]);
        }
        let pq_norms = pq.chunks_exact(dsub).map(|c| crate::simd::dot(c, c)).collect();
        Index {
            dim,
            pq_bytes: m,
            dsub,
            params,
            coarse,
            coarse_half_norms,
            pq,
            pq_t,
            pq_norms,
            rows: vec![Vec::new(); lists],
            codes: vec![Vec::new(); lists],
            ranges: Vec::new(),
            entries: 0,
            database,
        }
    }

    /// A copy with the same quantisers and no entries: every shard of a map shares
    /// the quantisers so that per-shard searches merge exactly into the single-index
    /// search.
    pub fn empty_like(&self) -> Index {
        Index {
            dim: self.dim,
            pq_bytes: self.pq_bytes,
            dsub: self.dsub,
            params: self.params,
            coarse: self.coarse.clone(),
            coarse_half_norms: self.coarse_half_norms.clone(),
            pq: self.pq.clone(),
            pq_t: self.pq_t.clone(),
            pq_norms: self.pq_norms.clone(),
            rows: vec![Vec::new(); self.lists()],
            codes: vec![Vec::new(); self.lists()],
            ranges: Vec::new(),
            entries: 0,
            database: self.database.clone(),
        }
    }

    /// Adds `vectors` (`b x dim`) as database rows `first_row, first_row + 1, ...`.
    /// Batches may come in any order of rows; a row already in the index is refused.
    pub fn add(&mut self, vectors: &[f32], first_row: u32) -> Result<()> {
        let (dim, m) = (self.dim, self.pq_bytes);
        if vectors.len() % dim != 0 {
            return Err(usage(format!("{} values are not whole vectors of dimension {dim}", vectors.len())));
        }
        let b = vectors.len() / dim;
        if b == 0 {
            return Ok(());
        }
        let (start, end) = (first_row as u64, first_row as u64 + b as u64);
        if end > u32::MAX as u64 + 1 {
            return Err(usage(format!("rows {start}..{end} do not fit in 32 bits")));
        }
        if let Some(i) = vectors.iter().position(|v| !v.is_finite()) {
            return Err(usage(format!("row {} holds a non-finite value", start + (i / dim) as u64)));
        }
        if let Some((s, e)) = self.overlap(start, end) {
            return Err(usage(format!("rows {start}..{end} overlap rows {s}..{e} already in the index")));
        }

        let mut lists = Vec::with_capacity(b);
        let (mut scratch, mut part) = (crate::vlad::AssignScratch::default(), Vec::new());
        for chunk in vectors.chunks(ASSIGN_BATCH * dim) {
            self.coarse.assign(chunk, &mut scratch, &mut part);
            lists.extend_from_slice(&part);
        }
        drop(scratch);
        let mut codes = vec![0u8; b * m];
        codes.par_chunks_mut(m).zip(vectors.par_chunks(dim)).zip(lists.par_iter()).for_each_init(
            || (vec![0f32; dim], [0f32; KSUB]),
            |(residual, acc), ((code, x), &l)| self.encode(x, l as usize, residual, acc, code),
        );

        let mut unsorted = vec![false; self.lists()];
        for (i, (&l, code)) in lists.iter().zip(codes.chunks_exact(m)).enumerate() {
            let (l, row) = (l as usize, first_row + i as u32);
            if self.rows[l].last().is_some_and(|&r| r > row) {
                unsorted[l] = true;
            }
            self.rows[l].push(row);
            self.codes[l].extend_from_slice(code);
        }
        self.rows.par_iter_mut().zip(self.codes.par_iter_mut()).zip(unsorted.par_iter()).for_each(
            |((rows, codes), &unsorted)| {
                if unsorted {
                    sort_list(rows, codes, m);
                }
            },
        );
        self.insert_range(start, end);
        self.entries += b;
        Ok(())
    }

    /// The first present row range that intersects `start..end`.
    fn overlap(&self, start: u64, end: u64) -> Option<(u64, u64)> {
        let i = self.ranges.partition_point(|r| r.1 <= start);
        self.ranges.get(i).copied().filter(|r| r.0 < end)
    }

    /// Records `start..end` as present (it overlaps nothing present), merging touching
    /// ranges so that contiguous batches keep the list short.
    fn insert_range(&mut self, start: u64, end: u64) {
        let i = self.ranges.partition_point(|r| r.1 < start);
        let j = self.ranges.partition_point(|r| r.0 <= end);
        let merged = if i < j { (start.min(self.ranges[i].0), end.max(self.ranges[j - 1].1)) } else { (start, end) };
        self.ranges.splice(i..j, [merged]);
    }

    /// Entries (database rows indexed).
    pub fn len(&self) -> usize {
        self.entries
    }

    pub fn is_empty(&self) -> bool {
        self.entries == 0
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn lists(&self) -> usize {
        self.params.lists
    }

    pub fn pq_bytes(&self) -> usize {
        self.pq_bytes
    }

    /// The settings it was trained with (`lists` resolved).
    pub fn params(&self) -> &IndexParams {
        &self.params
    }

    /// Entries in each list (for balance diagnostics).
    pub fn list_sizes(&self) -> Vec<usize> {
        self.rows.iter().map(Vec::len).collect()
    }

    /// Bytes one entry takes: its code and its row id.
    pub fn bytes_per_entry(&self) -> usize {
        self.pq_bytes + 4
    }

    /// Bytes the index holds in all: entries plus quantisers.
    pub fn bytes(&self) -> usize {
        let floats =
            2 * self.coarse.centers.len() + self.coarse_half_norms.len() + 2 * self.pq.len() + self.pq_norms.len();
        self.entries * self.bytes_per_entry() + 4 * floats
    }

    /// The approximate top `params.candidates` rows by estimated inner product
    /// `q.c_l + sum_m T_m[code_m]` over the `nprobe` lists nearest `query`, sorted by
    /// score descending, ties by row ascending, as `(row, score)`.
    ///
    /// # Panics
    /// If `query` is not `dim` long (a caller bug, not a data error).
    pub fn search(&self, query: &[f32], params: &SearchParams, scratch: &mut SearchScratch, out: &mut Vec<(u32, f32)>) {
        out.clear();
        assert_eq!(query.len(), self.dim, "query length must be the index dimension");
        let lists = self.lists();
        let (k, nprobe) = (params.candidates, params.nprobe.min(lists));
        if k == 0 || nprobe == 0 || self.entries == 0 {
            return;
        }
        let SearchScratch { coarse, order, table, best } = scratch;
        coarse.clear();
        coarse.extend(self.coarse.centers.chunks_exact(self.dim).map(|c| crate::simd::dot(query, c)));
        order.clear();
        order.extend(0..lists as u32);
        if nprobe < lists {
            let half = &self.coarse_half_norms;
            let near = |l: u32| coarse[l as usize] - half[l as usize];
            order.select_nth_unstable_by(nprobe - 1, |&a, &b| near(b).total_cmp(&near(a)).then(a.cmp(&b)));
        }
        table.resize(self.pq_bytes, [0.0; KSUB]);
        for (j, (t, q)) in table.iter_mut().zip(query.chunks_exact(self.dsub)).enumerate() {
            self.sub_dots(j, q, t);
        }

        // Bounded selection: collect up to 2k, then keep the best k and raise the
        // threshold to the k-th score; nothing below it can enter the final k.
        let cap = k.saturating_mul(2).max(16);
        best.clear();
        let mut threshold = f32::NEG_INFINITY;
        for &l in &order[..nprobe] {
            let (l, base) = (l as usize, coarse[l as usize]);
            for (&row, code) in self.rows[l].iter().zip(self.codes[l].chunks_exact(self.pq_bytes)) {
                let score = base + adc(table, code);
                // NaN scores (a NaN query) are kept rather than silently dropped.
                if score >= threshold || score.is_nan() {
                    best.push((score, row));
                    if best.len() >= cap {
                        best.select_nth_unstable_by(k - 1, rank);
                        best.truncate(k);
                        threshold = best[k - 1].0;
                    }
                }
            }
        }
        best.sort_unstable_by(rank);
        best.truncate(k);
        out.extend(best.iter().map(|&(s, r)| (r, s)));
    }

    /// Reconstruction of one entry's vector (`c_l` + PQ decode); `None` if `row` is
    /// not in the index.
    pub fn decode(&self, row: u32) -> Option<Vec<f32>> {
        self.overlap(row as u64, row as u64 + 1)?;
        let (l, i) =
            self.rows.iter().enumerate().find_map(|(l, rows)| rows.binary_search(&row).ok().map(|i| (l, i)))?;
        let (dim, m, dsub) = (self.dim, self.pq_bytes, self.dsub);
        let code = &self.codes[l][i * m..(i + 1) * m];
        let c = &self.coarse.centers[l * dim..(l + 1) * dim];
        let mut out = c.to_vec();
        for (j, (o, &k)) in out.chunks_exact_mut(dsub).zip(code).enumerate() {
            let w = &self.pq[(j * KSUB + k as usize) * dsub..(j * KSUB + k as usize + 1) * dsub];
            o.iter_mut().zip(w).for_each(|(o, w)| *o += w);
        }
        Some(out)
    }
}

/// (score desc, row asc): the total order candidates are ranked by.
#[inline]
fn rank(a: &(f32, u32), b: &(f32, u32)) -> std::cmp::Ordering {
    b.0.total_cmp(&a.0).then(a.1.cmp(&b.1))
}

/// Sorts one list's entries by row.
fn sort_list(rows: &mut Vec<u32>, codes: &mut Vec<u8>, m: usize) {
    let mut perm: Vec<u32> = (0..rows.len() as u32).collect();
    perm.sort_unstable_by_key(|&i| rows[i as usize]);
    let new_rows = perm.iter().map(|&i| rows[i as usize]).collect();
    let mut new_codes = Vec::with_capacity(codes.len());
    for &i in &perm {
        new_codes.extend_from_slice(&codes[i as usize * m..(i as usize + 1) * m]);
    }
    *rows = new_rows;
    *codes = new_codes;
}

mod file;
#[cfg(test)]
use file::checksum;
mod pq;

use pq::adc;

#[cfg(test)]
mod tests;

/// Whether the index's k-means goes on: not after a signal (training takes minutes at
/// a million references).
fn still_wanted(_: usize) -> bool {
    !crate::pipeline::INTERRUPTED.load(std::sync::atomic::Ordering::Relaxed)
}

fn stopped(e: Error) -> Error {
    match e {
        Error::InterruptedBefore { .. } => Error::InterruptedBefore { doing: "training the index" },
        e => e,
    }
}
