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
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::tensorfile::{Kind, Tensor, TensorFile};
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
        let (coarse, _) = km.train(&train, dim, String::new())?;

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
                km.train(&sub, dsub, String::new()).map(|(cb, _)| cb.centers)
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

    /// Codes `x`'s residual from centre `l` into `code`.
    fn encode(&self, x: &[f32], l: usize, residual: &mut [f32], acc: &mut [f32; KSUB], code: &mut [u8]) {
        let c = &self.coarse.centers[l * self.dim..(l + 1) * self.dim];
        residual.iter_mut().zip(x).zip(c).for_each(|((r, x), c)| *r = x - c);
        for (j, (sub, byte)) in residual.chunks_exact(self.dsub).zip(code.iter_mut()).enumerate() {
            self.sub_dots(j, sub, acc);
            let norms = &self.pq_norms[j * KSUB..(j + 1) * KSUB];
            // |r - C_k|^2 - |r|^2; lowest index on ties.
            let mut best = (0, f32::INFINITY);
            for (k, (&a, &n)) in acc.iter().zip(norms).enumerate() {
                let d = n - 2.0 * a;
                if d < best.1 {
                    best = (k, d);
                }
            }
            *byte = best.0 as u8;
        }
    }

    /// `out[k] = v . C_j[k]` for sub-space `j`, accumulated over components in a fixed
    /// order (deterministic scores), 256 codewords wide so it vectorises.
    #[inline]
    fn sub_dots(&self, j: usize, v: &[f32], out: &mut [f32; KSUB]) {
        let t = &self.pq_t[j * self.dsub * KSUB..(j + 1) * self.dsub * KSUB];
        out.fill(0.0);
        for (&vd, row) in v.iter().zip(t.chunks_exact(KSUB)) {
            out.iter_mut().zip(row).for_each(|(o, &c)| *o += vd * c);
        }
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

    /// Saves as a tensor file (atomically): `coarse` [lists, dim], `pq` [m, 256, dsub],
    /// `offsets` \[lists + 1\], `rows` \[n\], `codes` \[n, m\]; metadata `camal.kind` =
    /// "index", `camal.params`, `camal.database` and a SHA-256 over all of it.
    pub fn save(&self, path: &Path) -> Result<()> {
        let (lists, m) = (self.lists(), self.pq_bytes);
        let mut offsets = Vec::with_capacity(lists + 1);
        offsets.push(0i64);
        let mut rows = Vec::with_capacity(self.entries);
        let mut codes = Vec::with_capacity(self.entries * m);
        for (r, c) in self.rows.iter().zip(&self.codes) {
            rows.extend(r.iter().map(|&r| r as i64));
            codes.extend_from_slice(c);
            offsets.push(rows.len() as i64);
        }
        let mut f = TensorFile::default();
        let t = &mut f.tensors;
        t.insert("coarse".into(), Tensor::F32 { shape: vec![lists, self.dim], data: self.coarse.centers.clone() });
        t.insert("pq".into(), Tensor::F32 { shape: vec![m, KSUB, self.dsub], data: self.pq.clone() });
        t.insert("offsets".into(), Tensor::I64 { shape: vec![lists + 1], data: offsets });
        t.insert("rows".into(), Tensor::I64 { shape: vec![rows.len()], data: rows });
        t.insert("codes".into(), Tensor::U8 { shape: vec![self.entries, m], data: codes });
        let meta = &mut f.metadata;
        meta.insert("camal.kind".into(), "index".into());
        meta.insert("camal.version".into(), env!("CARGO_PKG_VERSION").into());
        meta.insert(
            "camal.params".into(),
            serde_json::to_string(&self.params)
                .map_err(|e| Error::Encode { what: "index parameters", reason: e.to_string() })?,
        );
        meta.insert("camal.database".into(), self.database.clone());
        let sum = checksum(&f);
        f.metadata.insert("camal.checksum".into(), sum);
        f.write(path)
    }

    /// Loads an index file, checking its checksum and every shape, offset, row and
    /// code bound, so a damaged file is an error naming it, never a panic later.
    pub fn load(path: &Path) -> Result<Index> {
        let kind = Kind::Index;
        let err = |reason: String| kind.error(path, reason);
        let mut f = TensorFile::read(path, kind)?;
        match f.metadata.get("camal.kind").map(String::as_str) {
            Some("index") => {}
            other => {
                return Err(err(format!("not a camal index (metadata camal.kind is {other:?}, not \"index\")")));
            }
        }
        match f.metadata.get("camal.checksum") {
            Some(c) if *c == checksum(&f) => {}
            Some(_) => {
                return Err(err(
                    "its contents do not match its checksum (the file was modified or damaged): rebuild it".into(),
                ))
            }
            None => return Err(err("it has no checksum (an older or foreign file): rebuild it".into())),
        }
        let params: IndexParams = serde_json::from_str(f.meta("camal.params", path, kind)?)
            .map_err(|e| err(format!("metadata camal.params is not valid: {e}")))?;
        let database = f.meta("camal.database", path, kind)?.to_string();

        let (shape, centres) = f.take_f32("coarse", 2, path, kind)?;
        let (lists, dim) = (shape[0], shape[1]);
        if lists == 0 || dim == 0 || centres.len() != lists * dim {
            return Err(err(format!("coarse centres have shape {shape:?} ({} values)", centres.len())));
        }
        let (shape, pq) = f.take_f32("pq", 3, path, kind)?;
        let (m, dsub) = (shape[0], shape[2]);
        if m == 0 || shape[1] != KSUB || m * dsub != dim || pq.len() != m * KSUB * dsub {
            return Err(err(format!(
                "PQ codebooks have shape {shape:?} ({} values), expected [m, {KSUB}, {dim} / m]",
                pq.len()
            )));
        }
        if params.lists != lists || params.pq_bytes != m {
            return Err(err(format!(
                "its parameters say {} lists of {} bytes but its tensors hold {lists} lists of {m} bytes",
                params.lists, params.pq_bytes
            )));
        }
        if centres.iter().chain(&pq).any(|v| !v.is_finite()) {
            return Err(err("its quantisers hold non-finite values".into()));
        }
        let offsets = f.take_i64("offsets", path, kind)?;
        let rows = f.take_i64("rows", path, kind)?;
        let n = rows.len();
        let codes = match f.tensors.remove("codes") {
            Some(Tensor::U8 { shape, data }) if shape == [n, m] && data.len() == n * m => data,
            Some(t) => {
                return Err(err(format!("codes should be u8 of shape [{n}, {m}], found shape {:?}", t.shape())));
            }
            None => return Err(err("missing tensor \"codes\"".into())),
        };
        if offsets.len() != lists + 1
            || offsets[0] != 0
            || offsets[lists] != n as i64
            || offsets.windows(2).any(|w| w[0] > w[1])
        {
            return Err(err(format!(
                "list offsets are inconsistent ({} offsets for {lists} lists and {n} entries, or not ascending)",
                offsets.len()
            )));
        }

        let mut index = Index::from_parts(dim, params, centres, pq, database);
        for l in 0..lists {
            let (a, b) = (offsets[l] as usize, offsets[l + 1] as usize);
            let mut list = Vec::with_capacity(b - a);
            for &r in &rows[a..b] {
                let r = u32::try_from(r).map_err(|_| err(format!("list {l} holds row {r}, outside 0..2^32")))?;
                if list.last().is_some_and(|&p| p >= r) {
                    return Err(err(format!("list {l} is not sorted by row (row {r} after {})", list[list.len() - 1])));
                }
                list.push(r);
            }
            index.rows[l] = list;
            // Any byte is a valid code: there are exactly 256 codewords.
            index.codes[l] = codes[a * m..b * m].to_vec();
        }
        let mut all: Vec<u32> = index.rows.iter().flatten().copied().collect();
        all.sort_unstable();
        if let Some(w) = all.windows(2).find(|w| w[0] == w[1]) {
            return Err(err(format!("row {} is in more than one list", w[0])));
        }
        for r in all {
            match index.ranges.last_mut() {
                Some(last) if last.1 == r as u64 => last.1 += 1,
                _ => index.ranges.push((r as u64, r as u64 + 1)),
            }
        }
        index.entries = n;
        Ok(index)
    }
}

/// (score desc, row asc): the total order candidates are ranked by.
#[inline]
fn rank(a: &(f32, u32), b: &(f32, u32)) -> std::cmp::Ordering {
    b.0.total_cmp(&a.0).then(a.1.cmp(&b.1))
}

/// `sum_m table[m][code[m]]`, in four independent accumulators (a single one would
/// serialise on the add latency) combined in a fixed order.
#[inline]
fn adc(table: &[[f32; KSUB]], code: &[u8]) -> f32 {
    let mut acc = [0f32; 4];
    let (tc, cc) = (table.chunks_exact(4), code.chunks_exact(4));
    let (tr, cr) = (tc.remainder(), cc.remainder());
    for (t, c) in tc.zip(cc) {
        for i in 0..4 {
            acc[i] += t[i][c[i] as usize];
        }
    }
    for (t, &c) in tr.iter().zip(cr) {
        acc[0] += t[c as usize];
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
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

/// SHA-256 over every tensor (name, dtype, shape, bytes) and every metadata entry but
/// the checksum itself, in sorted order: any changed byte of the file either breaks
/// its parse or changes this.
fn checksum(f: &TensorFile) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    let mut field = |b: &[u8]| {
        h.update((b.len() as u64).to_le_bytes());
        h.update(b);
    };
    let mut names: Vec<&String> = f.tensors.keys().collect();
    names.sort();
    for name in names {
        let t = &f.tensors[name];
        let (dtype, bytes): (&[u8], &[u8]) = match t {
            Tensor::F32 { data, .. } => (b"F32", bytemuck::cast_slice(data)),
            Tensor::F16 { data, .. } => (b"F16", bytemuck::cast_slice(data)),
            Tensor::I64 { data, .. } => (b"I64", bytemuck::cast_slice(data)),
            Tensor::U8 { data, .. } => (b"U8", data),
            Tensor::I8 { data, .. } => (b"I8", data),
        };
        field(name.as_bytes());
        field(dtype);
        let shape: Vec<u8> = t.shape().iter().flat_map(|&d| (d as u64).to_le_bytes()).collect();
        field(&shape);
        field(bytes);
    }
    let mut meta: Vec<(&String, &String)> = f.metadata.iter().filter(|(k, _)| *k != "camal.checksum").collect();
    meta.sort();
    for (k, v) in meta {
        field(k.as_bytes());
        field(v.as_bytes());
    }
    format!("sha256:{:x}", h.finalize())
}

#[cfg(test)]
mod tests {
    use std::sync::OnceLock;
    use std::time::Instant;

    use rand::Rng;

    use super::*;
    use crate::simd::dot;

    const N: usize = 20_000;
    const DIM: usize = 64;
    const QUERIES: usize = 100;

    fn gauss(rng: &mut ChaCha8Rng) -> f32 {
        let (u, v): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    }

    fn normalise(x: &mut [f32]) {
        let n = dot(x, x).sqrt();
        x.iter_mut().for_each(|v| *v /= n);
    }

    /// `n` unit vectors around `clusters` random unit centres, with noise of norm
    /// about `noise` before normalisation.
    fn clustered(n: usize, dim: usize, clusters: usize, noise: f32, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut centres = vec![0f32; clusters * dim];
        for c in centres.chunks_exact_mut(dim) {
            c.iter_mut().for_each(|v| *v = gauss(&mut rng));
            normalise(c);
        }
        let scale = noise / (dim as f32).sqrt();
        let mut out = vec![0f32; n * dim];
        for x in out.chunks_exact_mut(dim) {
            let c = rng.random_range(0..clusters);
            for (v, &cv) in x.iter_mut().zip(&centres[c * dim..(c + 1) * dim]) {
                *v = cv + scale * gauss(&mut rng);
            }
            normalise(x);
        }
        out
    }

    struct Fixture {
        data: Vec<f32>,
        queries: Vec<f32>,
        index: Index,
    }

    /// One trained and filled index shared by the tests (training is the slow part).
    fn fixture() -> &'static Fixture {
        static F: OnceLock<Fixture> = OnceLock::new();
        F.get_or_init(|| {
            let mut all = clustered(N + QUERIES, DIM, 300, 0.6, 1);
            let queries = all.split_off(N * DIM);
            let t = Instant::now();
            let mut index = Index::train(&all, DIM, &IndexParams { pq_bytes: 16, ..Default::default() }).unwrap();
            let trained = t.elapsed();
            index.add(&all, 0).unwrap();
            eprintln!(
                "fixture: {} lists, trained in {trained:.2?}, added in {:.2?}",
                index.lists(),
                t.elapsed() - trained
            );
            Fixture { data: all, queries, index }
        })
    }

    /// Exact top `k` rows of `data` by inner product with `q`, (score desc, row asc).
    fn exact_top(data: &[f32], dim: usize, q: &[f32], k: usize) -> Vec<u32> {
        let mut all: Vec<(f32, u32)> = data.chunks_exact(dim).enumerate().map(|(i, x)| (dot(q, x), i as u32)).collect();
        all.sort_unstable_by(rank);
        all.iter().take(k).map(|p| p.1).collect()
    }

    /// The candidates re-ranked exactly, top `k` rows.
    fn rerank(data: &[f32], dim: usize, q: &[f32], cands: &[(u32, f32)], k: usize) -> Vec<u32> {
        let mut s: Vec<(f32, u32)> =
            cands.iter().map(|&(r, _)| (dot(q, &data[r as usize * dim..(r as usize + 1) * dim]), r)).collect();
        s.sort_unstable_by(rank);
        s.iter().take(k).map(|p| p.1).collect()
    }

    fn recall(f: &Fixture, index: &Index, params: &SearchParams) -> (f64, usize) {
        let (mut scratch, mut out) = (SearchScratch::default(), Vec::new());
        let (mut hits, mut returned) = (0, 0);
        for q in f.queries.chunks_exact(DIM) {
            index.search(q, params, &mut scratch, &mut out);
            returned = returned.max(out.len());
            assert!(out.windows(2).all(|w| rank(&(w[0].1, w[0].0), &(w[1].1, w[1].0)).is_lt()), "not sorted");
            let truth = exact_top(&f.data, DIM, q, 10);
            let got = rerank(&f.data, DIM, q, &out, 10);
            hits += truth.iter().filter(|t| got.contains(t)).count();
        }
        (hits as f64 / (10 * QUERIES) as f64, returned)
    }

    fn bits(v: &[(u32, f32)]) -> Vec<(u32, u32)> {
        v.iter().map(|&(r, s)| (r, s.to_bits())).collect()
    }

    fn all_results(index: &Index, queries: &[f32], params: &SearchParams) -> Vec<Vec<(u32, u32)>> {
        let (mut scratch, mut out) = (SearchScratch::default(), Vec::new());
        queries
            .chunks_exact(index.dim())
            .map(|q| {
                index.search(q, params, &mut scratch, &mut out);
                bits(&out)
            })
            .collect()
    }

    #[test]
    fn recall_after_exact_rerank() {
        let f = fixture();
        assert_eq!(f.index.len(), N);
        assert_eq!(f.index.list_sizes().iter().sum::<usize>(), N);
        let (r, returned) = recall(f, &f.index, &SearchParams { nprobe: 16, candidates: 200 });
        eprintln!("recall@10 after re-rank, nprobe 16, 200 candidates: {r:.3}");
        assert!(r >= 0.95, "recall {r}");
        assert_eq!(returned, 200);
        // With no more candidates than the re-rank keeps, recall is the PQ estimate's
        // own ranking quality: this catches a broken table or code even where the
        // coarse lists alone would find the neighbours.
        let (r, _) = recall(f, &f.index, &SearchParams { nprobe: 16, candidates: 10 });
        eprintln!("recall@10 of the PQ estimate alone: {r:.3}");
        assert!(r >= 0.5, "recall {r} with 10 candidates");
        let (r, returned) = recall(f, &f.index, &SearchParams { nprobe: f.index.lists(), candidates: N });
        assert_eq!(r, 1.0);
        assert_eq!(returned, N);
    }

    #[test]
    fn search_edge_cases() {
        let f = fixture();
        let (mut scratch, mut out) = (SearchScratch::default(), vec![(7, 7.0)]);
        let q = &f.queries[..DIM];
        f.index.search(q, &SearchParams { nprobe: 0, candidates: 10 }, &mut scratch, &mut out);
        assert!(out.is_empty());
        f.index.search(q, &SearchParams { nprobe: 4, candidates: 0 }, &mut scratch, &mut out);
        assert!(out.is_empty());
        f.index.empty_like().search(q, &SearchParams::default(), &mut scratch, &mut out);
        assert!(out.is_empty());
        // nprobe beyond the lists is all lists.
        f.index.search(q, &SearchParams { nprobe: usize::MAX, candidates: 3 }, &mut scratch, &mut out);
        assert_eq!(out.len(), 3);
    }

    #[test]
    fn pq_reconstruction() {
        let f = fixture();
        let mut mean = vec![0f64; DIM];
        for x in f.data.chunks_exact(DIM) {
            mean.iter_mut().zip(x).for_each(|(m, &v)| *m += v as f64 / N as f64);
        }
        let var: f64 = f
            .data
            .chunks_exact(DIM)
            .map(|x| x.iter().zip(&mean).map(|(&v, m)| (v as f64 - m).powi(2)).sum::<f64>())
            .sum::<f64>()
            / N as f64;
        let mse: f64 = f
            .data
            .chunks_exact(DIM)
            .enumerate()
            .map(|(i, x)| crate::simd::sq_dist(x, &f.index.decode(i as u32).unwrap()) as f64)
            .sum::<f64>()
            / N as f64;
        eprintln!("PQ reconstruction: mse {mse:.4}, data variance {var:.4}");
        assert!(mse < 0.1 * var, "mse {mse} variance {var}");
        assert!(f.index.decode(N as u32).is_none());

        // A vector that is exactly a centre plus codewords codes to itself, when its
        // nearest centre is that centre.
        let mut again = f.index.empty_like();
        let decoded: Vec<f32> = (0..200).flat_map(|r| f.index.decode(r).unwrap()).collect();
        again.add(&decoded, 0).unwrap();
        let list_of = |ix: &Index, row: u32| ix.rows.iter().position(|r| r.contains(&row));
        let mut same = 0;
        for (r, y) in decoded.chunks_exact(DIM).enumerate() {
            if list_of(&again, r as u32) == list_of(&f.index, r as u32) {
                same += 1;
                assert_eq!(again.decode(r as u32).unwrap(), y, "row {r}");
            }
        }
        assert!(same >= 100, "only {same} of 200 reconstructions kept their list");
    }

    #[test]
    fn batching_does_not_matter() {
        let f = fixture();
        let cut = 7_000;
        let mut two = f.index.empty_like();
        two.add(&f.data[cut * DIM..], cut as u32).unwrap();
        two.add(&f.data[..cut * DIM], 0).unwrap();
        assert_eq!(two.len(), N);
        assert_eq!(two.rows, f.index.rows);
        assert_eq!(two.codes, f.index.codes);
        let p = SearchParams { nprobe: 16, candidates: 100 };
        assert_eq!(all_results(&two, &f.queries, &p), all_results(&f.index, &f.queries, &p));

        // A row already present is refused, leaving the index as it was.
        let e = two.add(&f.data[..2 * DIM], N as u32 - 1).unwrap_err().to_string();
        assert!(e.contains("overlap"), "{e}");
        assert_eq!(two.len(), N);
        assert_eq!(two.rows, f.index.rows);
    }

    #[test]
    fn shards_merge_exactly() {
        let f = fixture();
        let half = N / 2;
        let (mut a, mut b) = (f.index.empty_like(), f.index.empty_like());
        a.add(&f.data[..half * DIM], 0).unwrap();
        b.add(&f.data[half * DIM..], half as u32).unwrap();
        for p in [SearchParams { nprobe: 16, candidates: 200 }, SearchParams { nprobe: 3, candidates: 7 }] {
            let (ra, rb) = (all_results(&a, &f.queries, &p), all_results(&b, &f.queries, &p));
            let whole = all_results(&f.index, &f.queries, &p);
            for ((ra, rb), whole) in ra.into_iter().zip(rb).zip(whole) {
                let mut merged: Vec<(u32, u32)> = ra.into_iter().chain(rb).collect();
                merged.sort_by(|x, y| rank(&(f32::from_bits(x.1), x.0), &(f32::from_bits(y.1), y.0)));
                merged.truncate(p.candidates);
                assert_eq!(merged, whole);
            }
        }
    }

    #[test]
    fn params_are_checked() {
        let data = clustered(300, 30, 4, 0.5, 3);
        let e = Index::train(&data, 30, &IndexParams { pq_bytes: 8, ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("pq_bytes 8") && e.contains("divide"), "{e}");
        let e = Index::train(&data[..100 * 30], 30, &IndexParams { pq_bytes: 10, ..Default::default() })
            .unwrap_err()
            .to_string();
        assert!(e.contains("256"), "{e}");
        let e = Index::train(&data[..31], 30, &IndexParams::default()).unwrap_err().to_string();
        assert!(e.contains("dimension 30"), "{e}");
        // More vectors than train_rows: trained on a sample, lists clamped to it.
        let ix = Index::train(&data, 30, &IndexParams { pq_bytes: 10, train_rows: 260, ..Default::default() }).unwrap();
        assert_eq!(ix.lists(), 260 / 39);
        let mut ix2 = ix.empty_like();
        let e = ix2.add(&data[..29], 0).unwrap_err().to_string();
        assert!(e.contains("dimension 30"), "{e}");
        let mut bad = data[..60].to_vec();
        bad[40] = f32::NAN;
        let e = ix2.add(&bad, 10).unwrap_err().to_string();
        assert!(e.contains("row 11"), "{e}");
        let e = ix2.add(&data[..60], u32::MAX).unwrap_err().to_string();
        assert!(e.contains("32 bits"), "{e}");
        assert!(ix2.is_empty());
    }

    /// A small index for the file tests (they load it many times).
    fn small() -> Index {
        let data = clustered(2_000, 32, 20, 0.5, 7);
        let mut ix = Index::train(&data, 32, &IndexParams { lists: 8, pq_bytes: 8, ..Default::default() }).unwrap();
        ix.add(&data, 0).unwrap();
        ix.database = "sha256:feed".into();
        ix
    }

    #[test]
    fn save_load_round_trip() {
        let f = fixture();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.index");
        let mut ix = f.index.clone();
        ix.database = "sha256:0123".into();
        ix.save(&path).unwrap();
        let back = Index::load(&path).unwrap();
        assert_eq!(back.database, ix.database);
        assert_eq!(back.params(), ix.params());
        assert_eq!((back.len(), back.dim(), back.lists(), back.pq_bytes()), (N, DIM, ix.lists(), 16));
        assert_eq!(back.bytes(), ix.bytes());
        assert_eq!(back.bytes_per_entry(), 20);
        assert_eq!(back.decode(123), ix.decode(123));
        for p in [SearchParams { nprobe: 16, candidates: 200 }, SearchParams::default()] {
            assert_eq!(all_results(&back, &f.queries, &p), all_results(&ix, &f.queries, &p));
        }
        // Loaded, it still refuses rows it holds and takes new ones.
        let mut back = back;
        assert!(back.add(&f.data[..DIM], 5).is_err());
        back.add(&f.data[..DIM], N as u32).unwrap();

        let empty = small().empty_like();
        empty.save(&path).unwrap();
        let e = Index::load(&path).unwrap();
        assert!(e.is_empty());
        assert_eq!(e.lists(), 8);
    }

    fn load_error(path: &Path) -> String {
        let e = Index::load(path).expect_err("a damaged file must not load").to_string();
        let name = path.file_name().unwrap().to_str().unwrap();
        assert!(e.contains(name), "{e}");
        e
    }

    #[test]
    fn damaged_files_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.index");
        small().save(&good).unwrap();
        let bytes = std::fs::read(&good).unwrap();
        Index::load(&good).unwrap();

        let path = dir.path().join("truncated.index");
        for len in [0, 7, 8, 100, bytes.len() / 2, bytes.len() - 1] {
            std::fs::write(&path, &bytes[..len]).unwrap();
            load_error(&path);
        }

        // Every header byte and a spread of data bytes: each flip is caught.
        let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let path = dir.path().join("flipped.index");
        let mut flipped = bytes.clone();
        for at in (0..header).chain((header..bytes.len()).step_by(97)) {
            flipped[at] ^= 0x01;
            std::fs::write(&path, &flipped).unwrap();
            let e = load_error(&path);
            assert!(e.contains("index"), "{e}");
            flipped[at] = bytes[at];
        }

        let path = dir.path().join("codebook.safetensors");
        Codebook::new(2, 32, vec![0.5; 64], String::new()).save(&path).unwrap();
        let e = load_error(&path);
        assert!(e.contains("not a camal index"), "{e}");
        load_error(&dir.path().join("missing.index"));
    }

    /// Files with a valid checksum but inconsistent contents (a foreign writer, or a
    /// bug) are still refused: every bound is checked.
    #[test]
    fn inconsistent_files_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.index");
        small().save(&good).unwrap();
        let path = dir.path().join("inconsistent.index");
        type Edit = Box<dyn Fn(&mut TensorFile)>;
        let edits: Vec<(&str, Edit)> = vec![
            (
                "offsets",
                Box::new(|f| {
                    if let Some(Tensor::I64 { data, .. }) = f.tensors.get_mut("offsets") {
                        data[3] = 1 << 40;
                    }
                }),
            ),
            (
                "outside",
                Box::new(|f| {
                    if let Some(Tensor::I64 { data, .. }) = f.tensors.get_mut("rows") {
                        data[0] = -1;
                    }
                }),
            ),
            (
                "sorted",
                Box::new(|f| {
                    if let Some(Tensor::I64 { data, .. }) = f.tensors.get_mut("rows") {
                        data.swap(0, 1);
                    }
                }),
            ),
            (
                "codes",
                Box::new(|f| {
                    f.tensors.insert("codes".into(), Tensor::U8 { shape: vec![3, 8], data: vec![0; 24] });
                }),
            ),
            (
                "PQ",
                Box::new(|f| {
                    f.tensors.insert("pq".into(), Tensor::F32 { shape: vec![8, 255, 4], data: vec![0.0; 8 * 255 * 4] });
                }),
            ),
            (
                "parameters",
                Box::new(|f| {
                    let p = IndexParams { lists: 9, pq_bytes: 8, ..Default::default() };
                    f.metadata.insert("camal.params".into(), serde_json::to_string(&p).unwrap());
                }),
            ),
            (
                "non-finite",
                Box::new(|f| {
                    if let Some(Tensor::F32 { data, .. }) = f.tensors.get_mut("coarse") {
                        data[5] = f32::INFINITY;
                    }
                }),
            ),
        ];
        for (what, edit) in edits {
            let mut f = TensorFile::read(&good, Kind::Index).unwrap();
            edit(&mut f);
            let sum = checksum(&f);
            f.metadata.insert("camal.checksum".into(), sum);
            f.write(&path).unwrap();
            let e = load_error(&path);
            assert!(e.contains(what), "{what}: {e}");
        }
    }

    /// Scale check, run by hand:
    /// `cargo test --release --lib index::tests::scale -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn scale() {
        let (n, dim, queries) = (200_000, 512, 200);
        let t = Instant::now();
        let mut all = clustered(n + queries, dim, 4_000, 0.8, 11);
        let qs = all.split_off(n * dim);
        eprintln!("data in {:.1?}", t.elapsed());
        let t = Instant::now();
        let mut ix = Index::train(&all, dim, &IndexParams::default()).unwrap();
        eprintln!("trained {} lists x {} bytes in {:.1?}", ix.lists(), ix.pq_bytes(), t.elapsed());
        let t = Instant::now();
        ix.add(&all, 0).unwrap();
        eprintln!("added {n} in {:.1?}, {} MB", t.elapsed(), ix.bytes() >> 20);
        let f = Fixture { data: all, queries: qs, index: ix };
        for p in [
            SearchParams::default(),
            SearchParams { nprobe: 16, candidates: 256 },
            SearchParams { nprobe: 64, candidates: 512 },
        ] {
            let (mut scratch, mut out) = (SearchScratch::default(), Vec::new());
            let t = Instant::now();
            for q in f.queries.chunks_exact(dim) {
                f.index.search(q, &p, &mut scratch, &mut out);
            }
            let per = t.elapsed() / queries as u32;
            let (mut hits, mut total) = (0, 0);
            for q in f.queries.chunks_exact(dim) {
                f.index.search(q, &p, &mut scratch, &mut out);
                let truth = exact_top(&f.data, dim, q, 10);
                let got = rerank(&f.data, dim, q, &out, 10);
                hits += truth.iter().filter(|t| got.contains(t)).count();
                total += 10;
            }
            eprintln!("{p:?}: {per:.2?} per query (one thread), recall@10 {:.3}", hits as f64 / total as f64);
        }
    }
}
