//! The index file: a tensor file with the quantisers, lists and codes, checked by a
//! SHA-256 over all of it.

use std::path::Path;

use super::*;
use crate::tensorfile::{Kind, Tensor, TensorFile};

impl Index {
    /// Saves as a tensor file (atomically): `coarse` [lists, dim], `pq` [m, 256, dsub],
    /// `offsets` \[lists + 1\], `rows` \[n\], `codes` \[n, m\]; metadata `camal.kind` =
    /// "index", `camal.params`, `camal.database` and a SHA-256 over all of it.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut staged = crate::files::Staged::default();
        self.save_staged(path, &mut staged)?;
        staged.commit()
    }

    /// Writes the index file as part of `staged`: in place when `staged` commits.
    pub fn save_staged(&self, path: &Path, staged: &mut crate::files::Staged) -> Result<()> {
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
        staged.write(path, &f.to_bytes()?)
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

/// SHA-256 over every tensor (name, dtype, shape, bytes) and every metadata entry but
/// the checksum itself, in sorted order: any changed byte of the file either breaks
/// its parse or changes this.
pub(super) fn checksum(f: &TensorFile) -> String {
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
