//! The reference database: every reference frame's descriptor plus where it came from,
//! and the identity of the pipeline that produced them, in one safetensors file.
//!
//! Descriptors are stored as half-precision floats or as 8-bit integers with a scale
//! per reference ([`Storage`]): matching one query reads the whole database, so it is
//! bound by memory bandwidth, and fewer bytes are less time (and file and memory).
//! Unit-length descriptors lose about 1e-3 of relative precision per element in half
//! precision, 1e-4 of score in 8 bits, well below the score gaps that decide a match.
//!
//! A database is opened by mapping the file ([`Database::open`]): opening takes
//! milliseconds whatever its size, and resident memory grows only with the rows that
//! are touched. Integrity is checked in two layers: a SHA-256 over the small tables
//! (names, stamps, the CRC table) at open, and a CRC-32 per block of rows, checked
//! with the rows' finiteness and length when a block is first used
//! ([`Database::verify_rows`]) or all at once ([`Database::verify`], which
//! [`Database::load`] does). Files are written atomically and never modified in
//! place, so a mapping never sees a file change under it.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use half::f16;
use half::slice::HalfFloatSliceExt;
use safetensors::tensor::{Dtype, SafeTensors};

use crate::error::{Error, Result};
pub use crate::tensorfile::Slab;
use crate::tensorfile::{slab, Kind};

/// The file format this version writes.
const FORMAT: &str = "3";

/// Rows per CRC block: small enough that checking a block on first use costs
/// microseconds (a re-ranked candidate's block), large enough for a small table.
pub const CRC_ROWS: usize = 64;

/// How a database holds its descriptors in memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Storage {
    /// Half precision (the file format).
    #[default]
    F16,
    /// 8-bit integers, one f32 scale per reference: `v = scale * q`.
    I8,
}

/// The descriptor rows (`len x dim`, row-major, unit length).
#[derive(Debug, Clone)]
pub enum Rows {
    F16(Slab<f16>),
    I8 { values: Slab<i8>, scales: Slab<f32> },
}

impl Default for Rows {
    fn default() -> Self {
        Rows::F16(Slab::Owned(Vec::new()))
    }
}

/// Which blocks of rows have been checked against their CRC.
#[derive(Debug, Default)]
struct Checks {
    crcs: Vec<u32>,
    done: Vec<AtomicU64>,
}

impl Clone for Checks {
    fn clone(&self) -> Self {
        Checks {
            crcs: self.crcs.clone(),
            done: self.done.iter().map(|a| AtomicU64::new(a.load(Ordering::Relaxed))).collect(),
        }
    }
}

/// The map a shard belongs to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardOf {
    /// The whole map's content id ([`Database::content_id`] before it was split).
    pub map: String,
    /// The whole map's rows.
    pub rows: usize,
}

/// One drive of a map: its rows start at `first_row` of the whole map and run to the next
/// drive's (or the map's end); `source` is the reference input it was encoded from.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Drive {
    pub first_row: usize,
    pub source: String,
}

/// Descriptors of a reference traverse, in reference order.
#[derive(Debug, Clone, Default)]
pub struct Database {
    pub dim: usize,
    pub descriptors: Rows,
    /// The frame index in its source (after any time range and stride).
    pub frame_indices: Vec<i64>,
    pub stamps_ns: Vec<i64>,
    /// Source names (file names, or `topic` for logs).
    pub names: Vec<String>,
    /// Pipeline identity (see [`crate::encoder::EncoderSettings::identity`]); matching
    /// refuses another.
    pub identity: String,
    /// The settings that produced it, as JSON, for people reading the file.
    pub settings: String,
    /// Fingerprint of the reference input it was built from (cache check).
    pub source: String,
    /// The file it was opened from (errors name it).
    pub path: Option<PathBuf>,
    /// Where its rows start in the whole map, when it is one shard of it (0 otherwise).
    pub first_row: usize,
    /// When it is one shard of a map: which map (the whole map's content id) and how
    /// many rows the map has, so an incomplete or mixed shard set is refused.
    pub shard_of: Option<ShardOf>,
    /// The identity of the codebook its descriptors were made with ("" in maps written
    /// before databases recorded it), so a match finds the map's own codebook.
    pub codebook: String,
    /// The identity of its projection ("" when none, or not recorded).
    pub projection: String,
    /// The drives its rows came from, in row order (empty in maps written before maps
    /// recorded them: one drive). Rows are the whole map's, also in a shard.
    pub drives: Vec<Drive>,
    /// Per-block CRCs of a mapped file's rows, and which blocks are checked.
    checks: Checks,
}

/// Whether the file at `path` says it is a camal database (its safetensors header's
/// `camal.kind`), whatever its name: reads the header only.
pub fn is_database_file(path: &Path) -> bool {
    use std::io::Read;
    let Ok(mut f) = std::fs::File::open(path) else { return false };
    let mut len = [0u8; 8];
    if f.read_exact(&mut len).is_err() {
        return false;
    }
    let len = u64::from_le_bytes(len);
    if len == 0 || len > (16 << 20) {
        return false;
    }
    let mut header = vec![0u8; len as usize];
    if f.read_exact(&mut header).is_err() {
        return false;
    }
    serde_json::from_slice::<serde_json::Value>(&header)
        .ok()
        .and_then(|h| h.get("__metadata__")?.get("camal.kind")?.as_str().map(|k| k == "database"))
        .unwrap_or(false)
}

impl Database {
    /// An empty database for descriptors of `dim` floats.
    pub fn new(dim: usize, identity: String, settings: String) -> Self {
        Database { dim, identity, settings, ..Default::default() }
    }

    /// How many references.
    pub fn len(&self) -> usize {
        self.frame_indices.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// How the descriptors are held.
    pub fn storage(&self) -> Storage {
        match self.descriptors {
            Rows::F16(_) => Storage::F16,
            Rows::I8 { .. } => Storage::I8,
        }
    }

    /// Converts the descriptors to `storage` (from half precision: converting i8 back
    /// does not restore the lost bits).
    pub fn set_storage(&mut self, storage: Storage) {
        if storage == self.storage() {
            return;
        }
        // The rows are rebuilt in memory: the file's CRCs no longer describe them.
        self.checks = Checks::default();
        let n = self.len();
        let rows = std::mem::take(&mut self.descriptors);
        let mut row = vec![0f32; self.dim];
        self.descriptors = match storage {
            Storage::F16 => Rows::F16(Slab::Owned(Vec::with_capacity(n * self.dim))),
            Storage::I8 => Rows::I8 {
                values: Slab::Owned(Vec::with_capacity(n * self.dim)),
                scales: Slab::Owned(Vec::with_capacity(n)),
            },
        };
        for i in 0..n {
            widen(&rows, self.dim, i, &mut row);
            append(&mut self.descriptors, &row);
        }
    }

    /// Appends one reference.
    pub fn push(&mut self, descriptor: &[f32], frame_index: i64, stamp_ns: i64, name: &str) {
        assert_eq!(descriptor.len(), self.dim);
        self.checks = Checks::default();
        append(&mut self.descriptors, descriptor);
        self.frame_indices.push(frame_index);
        self.stamps_ns.push(stamp_ns);
        self.names.push(name.to_string());
    }

    /// Whether it holds its rows (a shard set's catalogue names the references only).
    pub fn has_rows(&self) -> bool {
        let n = self.len() * self.dim;
        match &self.descriptors {
            Rows::F16(h) => h.len() == n,
            Rows::I8 { values, scales } => values.len() == n && scales.len() == self.len(),
        }
    }

    /// The half-precision descriptors as a `references x dim` matrix view (None when
    /// held as 8-bit integers).
    pub fn descriptors_f16(&self) -> Option<ndarray::ArrayView2<'_, f16>> {
        match &self.descriptors {
            Rows::F16(h) => ndarray::ArrayView2::from_shape((self.len(), self.dim), h).ok(),
            Rows::I8 { .. } => None,
        }
    }

    /// The position in the reference traverse of database row `row` (rows skip the
    /// frames that could not be decoded; positions do not).
    pub fn frame_index(&self, row: usize) -> usize {
        self.frame_indices.get(row).map_or(row, |&i| i.max(0) as usize)
    }

    /// Frames in the reference traverse, skipped ones included (the last position + 1).
    pub fn traverse_len(&self) -> usize {
        self.frame_indices.iter().map(|&i| i.max(0) as usize + 1).max().unwrap_or(0).max(self.len())
    }

    /// One reference's descriptor as f32.
    pub fn descriptor_f32(&self, i: usize) -> Vec<f32> {
        let mut v = vec![0f32; self.dim];
        widen(&self.descriptors, self.dim, i, &mut v);
        v
    }

    /// Bytes one reference takes in memory.
    pub fn bytes_per_reference(&self) -> usize {
        match self.descriptors {
            Rows::F16(_) => 2 * self.dim,
            Rows::I8 { .. } => self.dim + 4,
        }
    }

    /// A database of rows `range` of this one (for shards), owned.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Database {
        let mut d = Database::new(self.dim, self.identity.clone(), self.settings.clone());
        d.source = self.source.clone();
        d.codebook = self.codebook.clone();
        d.projection = self.projection.clone();
        d.drives = self.drives.clone();
        d.descriptors = match &self.descriptors {
            Rows::F16(h) => Rows::F16(Slab::Owned(h[range.start * self.dim..range.end * self.dim].to_vec())),
            Rows::I8 { values, scales } => Rows::I8 {
                values: Slab::Owned(values[range.start * self.dim..range.end * self.dim].to_vec()),
                scales: Slab::Owned(scales[range.clone()].to_vec()),
            },
        };
        d.frame_indices = self.frame_indices[range.clone()].to_vec();
        d.stamps_ns = self.stamps_ns[range.clone()].to_vec();
        d.names = self.names[range].to_vec();
        d
    }

    /// Writes the database file (atomically), in its storage. The rows are written
    /// from where they are (memory or a mapping), never copied: saving a 1 GB map
    /// needs no second gigabyte.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut staged = crate::files::Staged::default();
        self.save_staged(path, &mut staged)?;
        staged.commit()
    }

    /// Writes the database file as part of `staged`: in place when `staged` commits.
    pub fn save_staged(&self, path: &Path, staged: &mut crate::files::Staged) -> Result<()> {
        use safetensors::tensor::TensorView;
        let n = self.len();
        let names = encode_names(&self.names)?;
        let crcs: Vec<i64> = block_crcs(&self.descriptors, self.dim, n).into_iter().map(i64::from).collect();
        let mut meta = std::collections::HashMap::new();
        meta.insert(
            "camal.checksum".to_string(),
            checksum(&crcs, &self.frame_indices, &self.stamps_ns, &names, n, self.dim, &self.placement()),
        );
        meta.insert("camal.kind".into(), "database".into());
        meta.insert("camal.format".into(), FORMAT.into());
        meta.insert("camal.identity".into(), self.identity.clone());
        meta.insert("camal.settings".into(), self.settings.clone());
        meta.insert("camal.source".into(), self.source.clone());
        meta.insert("camal.first_row".into(), self.first_row.to_string());
        if let Some(s) = &self.shard_of {
            meta.insert("camal.shard_of".into(), s.map.clone());
            meta.insert("camal.map_rows".into(), s.rows.to_string());
        }
        meta.insert("camal.codebook".into(), self.codebook.clone());
        meta.insert("camal.projection".into(), self.projection.clone());
        if !self.drives.is_empty() {
            meta.insert("camal.drives".into(), drives_json(&self.drives));
        }
        meta.insert("camal.version".into(), env!("CARGO_PKG_VERSION").into());
        let bad = |e: safetensors::SafeTensorError| Error::Encode { what: "database", reason: e.to_string() };
        let mut views: Vec<(&str, TensorView<'_>)> = Vec::new();
        match &self.descriptors {
            Rows::F16(h) => views.push((
                "descriptors",
                TensorView::new(Dtype::F16, vec![n, self.dim], bytemuck::cast_slice(h)).map_err(bad)?,
            )),
            Rows::I8 { values, scales } => {
                views.push((
                    "descriptors_i8",
                    TensorView::new(Dtype::I8, vec![n, self.dim], bytemuck::cast_slice(values)).map_err(bad)?,
                ));
                views
                    .push(("scales", TensorView::new(Dtype::F32, vec![n], bytemuck::cast_slice(scales)).map_err(bad)?));
            }
        }
        fn i64s(v: &[i64]) -> std::result::Result<TensorView<'_>, safetensors::SafeTensorError> {
            TensorView::new(Dtype::I64, vec![v.len()], bytemuck::cast_slice(v))
        }
        views.push(("crc32", i64s(&crcs).map_err(bad)?));
        views.push(("frame_indices", i64s(&self.frame_indices).map_err(bad)?));
        views.push(("stamps_ns", i64s(&self.stamps_ns).map_err(bad)?));
        views.push(("names", TensorView::new(Dtype::U8, vec![names.len()], &names).map_err(bad)?));
        let tmp = staged.stage(path);
        std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        // safetensors writes a temporary file of its own (mode 0600) and renames it onto
        // ours: give the database the mode every other output gets (0666 less the umask).
        let mode = std::fs::metadata(&tmp).map(|m| m.permissions());
        safetensors::serialize_to_file(views, Some(meta), &tmp).map_err(|e| Error::Output {
            path: path.to_path_buf(),
            reason: format!("cannot write the database: {e}"),
        })?;
        if let Ok(mode) = mode {
            std::fs::set_permissions(&tmp, mode).map_err(|e| Error::io(&tmp, e))?;
        }
        Ok(())
    }

    /// Checks a descriptor before it joins the database: finite, and unit length (or
    /// all zero), as the encoder makes them. One bad row would otherwise become every
    /// query's best match.
    pub fn check_descriptor(d: &[f32]) -> std::result::Result<(), String> {
        if let Some(i) = d.iter().position(|v| !v.is_finite()) {
            return Err(format!("element {i} is {}", d[i]));
        }
        let norm2: f64 = d.iter().map(|&v| v as f64 * v as f64).sum();
        // Half precision keeps the norm within about 1e-3.
        if norm2 != 0.0 && (norm2 - 1.0).abs() > 1e-2 {
            return Err(format!("its squared norm is {norm2:.4}, not 1"));
        }
        Ok(())
    }

    /// Opens a database file and checks every row ([`Database::open`] then
    /// [`Database::verify`]): for matching that reads every row anyway.
    pub fn load(path: &Path) -> Result<Database> {
        let db = Self::open(path)?;
        db.verify()?;
        Ok(db)
    }

    /// Opens a database file by mapping it: the structure, sizes and the checksum of
    /// the small tables are checked now; the rows' CRCs when they are first used
    /// ([`Database::verify_rows`]).
    pub fn open(path: &Path) -> Result<Database> {
        let kind = Kind::Database;
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: camal writes databases atomically (a new file renamed over the old)
        // and never changes one in place; the mapping is read-only. A file truncated
        // by another program while mapped is outside what any reader can defend.
        let map = Arc::new(unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?);
        let bytes: &[u8] = &map;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| kind.error(path, format!("{e} (the file is truncated or is not a safetensors file)")))?;
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| kind.error(path, e.to_string()))?;
        let meta = meta.metadata().clone().unwrap_or_default();
        if meta.get("camal.kind").map(String::as_str) != Some("database") {
            return Err(kind.error(path, "not a camal reference database (metadata camal.kind is not \"database\")"));
        }
        if meta.get("camal.format").map(String::as_str) != Some(FORMAT) {
            let format = meta.get("camal.format").map_or("1", String::as_str);
            let writer =
                meta.get("camal.version").map_or_else(|| "an older camal".to_string(), |v| format!("camal {v}"));
            let newer = format.parse::<u32>().ok().zip(FORMAT.parse::<u32>().ok()).is_some_and(|(f, ours)| f > ours);
            let reason = if newer {
                format!(
                    "it was written by {writer} in database format {format}, newer than this camal ({}) reads \
                     (format {FORMAT}): open it with that camal or a newer one, or rebuild the map with this one \
                     (`camal index`)",
                    env!("CARGO_PKG_VERSION")
                )
            } else {
                format!(
                    "it was written by {writer} in database format {format}; this camal ({}) reads format \
                     {FORMAT}: rebuild it with `camal index`",
                    env!("CARGO_PKG_VERSION")
                )
            };
            return Err(kind.error(path, reason));
        }
        let base = bytes.as_ptr() as usize;
        let mapped = |name: &str, dtype: Dtype, size: usize| -> Result<(Vec<usize>, usize, usize)> {
            let t = st.tensor(name).map_err(|_| kind.error(path, format!("missing tensor {name:?}")))?;
            if t.dtype() != dtype {
                return Err(kind.error(path, format!("tensor {name:?} is {:?}, not {dtype:?}", t.dtype())));
            }
            let offset = t.data().as_ptr() as usize - base;
            Ok((t.shape().to_vec(), offset, t.data().len() / size))
        };
        let owned_i64 = |name: &str| -> Result<Vec<i64>> {
            let (_, off, len) = mapped(name, Dtype::I64, 8)?;
            Ok(bytemuck::pod_collect_to_vec(&bytes[off..off + len * 8]))
        };
        let frame_indices = owned_i64("frame_indices")?;
        let stamps_ns = owned_i64("stamps_ns")?;
        let crcs64 = owned_i64("crc32")?;
        let (_, off, len) = mapped("names", Dtype::U8, 1)?;
        let names_bytes = &bytes[off..off + len];
        let (descriptors, shape) = if st.names().contains(&"descriptors_i8") {
            let (shape, off, len) = mapped("descriptors_i8", Dtype::I8, 1)?;
            let (_, soff, slen) = mapped("scales", Dtype::F32, 4)?;
            (Rows::I8 { values: slab(&map, off, len), scales: slab(&map, soff, slen) }, shape)
        } else {
            let (shape, off, len) = mapped("descriptors", Dtype::F16, 2)?;
            (Rows::F16(slab(&map, off, len)), shape)
        };
        if shape.len() != 2 {
            return Err(kind.error(path, format!("descriptors should be a 2-d tensor, found shape {shape:?}")));
        }
        let (n, dim) = (shape[0], shape[1]);
        let scales_ok = match &descriptors {
            Rows::I8 { scales, .. } => scales.len() == n,
            Rows::F16(_) => true,
        };
        if frame_indices.len() != n || stamps_ns.len() != n || !scales_ok {
            return Err(kind.error(
                path,
                format!("{n} descriptors but {} frame indices, {} stamps", frame_indices.len(), stamps_ns.len()),
            ));
        }
        if crcs64.len() != n.div_ceil(CRC_ROWS) || crcs64.iter().any(|&c| !(0..=u32::MAX as i64).contains(&c)) {
            return Err(kind.error(path, "its CRC table does not match its rows: rebuild it with `camal index`"));
        }
        let first_row: usize = match meta.get("camal.first_row") {
            None => 0,
            Some(r) => r.parse().map_err(|_| kind.error(path, format!("its first row {r:?} is not a number")))?,
        };
        let shard_of = match (meta.get("camal.shard_of"), meta.get("camal.map_rows").and_then(|r| r.parse().ok())) {
            (Some(map), Some(rows)) => Some(ShardOf { map: map.clone(), rows }),
            _ => None,
        };
        let get = |key: &str| meta.get(key).cloned().unwrap_or_default();
        let identity = meta
            .get("camal.identity")
            .cloned()
            .ok_or_else(|| kind.error(path, "missing metadata key \"camal.identity\""))?;
        let source = get("camal.source");
        let (codebook, projection) = (get("camal.codebook"), get("camal.projection"));
        let drives_text = get("camal.drives");
        let placed = placement(&identity, &source, first_row, shard_of.as_ref(), &codebook, &projection, &drives_text);
        match meta.get("camal.checksum") {
            Some(c) if *c == checksum(&crcs64, &frame_indices, &stamps_ns, names_bytes, n, dim, &placed) => {}
            _ => {
                return Err(kind.error(
                    path,
                    "its contents do not match its checksum (the file was modified or damaged): rebuild it with `camal index`",
                ))
            }
        }
        // Parsed once the checksum has vouched for them.
        let names: Vec<String> = serde_json::from_slice(names_bytes)
            .map_err(|e| kind.error(path, format!("its table of names does not read ({e})")))?;
        if names.len() != n {
            return Err(kind.error(path, format!("{n} descriptors but {} names", names.len())));
        }
        let drives: Vec<Drive> = if drives_text.is_empty() {
            Vec::new()
        } else {
            serde_json::from_str(&drives_text)
                .map_err(|e| kind.error(path, format!("its table of drives does not read ({e})")))?
        };
        let map_rows = shard_of.as_ref().map_or(first_row + n, |s| s.rows);
        if drives.first().is_some_and(|d| d.first_row != 0)
            || drives.windows(2).any(|w| w[0].first_row >= w[1].first_row)
            || drives.iter().skip(1).any(|d| d.first_row >= map_rows)
        {
            return Err(kind.error(path, "its table of drives is not in row order within the map"));
        }
        let crcs: Vec<u32> = crcs64.iter().map(|&c| c as u32).collect();
        let done = (0..crcs.len().div_ceil(64)).map(|_| AtomicU64::new(0)).collect();
        Ok(Database {
            drives,
            dim,
            descriptors,
            frame_indices,
            stamps_ns,
            names,
            identity,
            settings: get("camal.settings"),
            source,
            path: Some(path.to_path_buf()),
            first_row,
            shard_of,
            codebook,
            projection,
            checks: Checks { crcs, done },
        })
    }

    /// The references of a map held as `shards` (consecutive, in order), without their
    /// rows: what outputs need to name answers. Its rows must not be read.
    pub fn catalog(shards: &[&Database]) -> Database {
        let first = shards[0];
        let mut c = Database::new(first.dim, first.identity.clone(), first.settings.clone());
        c.source = first.source.clone();
        c.codebook = first.codebook.clone();
        c.projection = first.projection.clone();
        c.first_row = first.first_row;
        c.drives = first.drives.clone();
        for s in shards {
            c.frame_indices.extend_from_slice(&s.frame_indices);
            c.stamps_ns.extend_from_slice(&s.stamps_ns);
            c.names.extend(s.names.iter().cloned());
        }
        c
    }

    /// An identity of the contents (the checksum its file carries): an index records
    /// it, so a stale index is refused.
    pub fn content_id(&self) -> String {
        let n = self.len();
        let crcs: Vec<i64> = if self.checks.crcs.len() == n.div_ceil(CRC_ROWS) && n > 0 {
            self.checks.crcs.iter().map(|&c| i64::from(c)).collect()
        } else {
            block_crcs(&self.descriptors, self.dim, n).into_iter().map(i64::from).collect()
        };
        // Names are plain strings: their JSON always encodes.
        let names = encode_names(&self.names).unwrap_or_default();
        checksum(&crcs, &self.frame_indices, &self.stamps_ns, &names, n, self.dim, &self.placement())
    }

    /// What places these rows: the pipeline, the drives, and where in its map a shard
    /// sits. The checksum covers it, so a shard cannot be moved by editing its header.
    fn placement(&self) -> String {
        placement(
            &self.identity,
            &self.source,
            self.first_row,
            self.shard_of.as_ref(),
            &self.codebook,
            &self.projection,
            &if self.drives.is_empty() { String::new() } else { drives_json(&self.drives) },
        )
    }

    /// The first rows (of this database) of its drives after the first: where the
    /// sequence stage must not step across.
    pub fn drive_starts(&self) -> Vec<usize> {
        let (a, b) = (self.first_row, self.first_row + self.len());
        self.drives.iter().filter(|d| d.first_row > a && d.first_row < b).map(|d| d.first_row - a).collect()
    }

    /// Every drive of the map (one when none is recorded) with its rows (in the whole
    /// map): `(drive, rows)`.
    pub fn drive_rows(&self) -> Vec<(Drive, std::ops::Range<usize>)> {
        let end = self.shard_of.as_ref().map_or(self.first_row + self.len(), |s| s.rows);
        if self.drives.is_empty() {
            return vec![(Drive { first_row: 0, source: String::new() }, 0..end)];
        }
        let ends = self.drives.iter().skip(1).map(|d| d.first_row).chain(std::iter::once(end));
        self.drives.iter().zip(ends).map(|(d, e)| (d.clone(), d.first_row..e)).collect()
    }

    /// Appends every row of `other` (same dimensions), its frames placed after this
    /// traverse's (positions offset by [`Database::traverse_len`]), as a new drive.
    pub fn extend(&mut self, other: &Database) {
        if self.drives.is_empty() {
            self.drives.push(Drive { first_row: 0, source: String::new() });
        }
        let first = self.first_row + self.len();
        let mut added: Vec<Drive> =
            other.drives.iter().map(|d| Drive { first_row: first + d.first_row, ..d.clone() }).collect();
        if added.is_empty() {
            added.push(Drive { first_row: first, source: String::new() });
        }
        if !other.is_empty() {
            self.drives.extend(added);
        }
        let offset = self.traverse_len() as i64;
        let mut row = vec![0f32; self.dim];
        for i in 0..other.len() {
            widen(&other.descriptors, other.dim, i, &mut row);
            self.push(&row, other.frame_indices[i] + offset, other.stamps_ns[i], &other.names[i]);
        }
    }

    /// Checks every row (CRC, finite, unit length).
    pub fn verify(&self) -> Result<()> {
        self.verify_rows(0..self.len())
    }

    /// Checks the blocks holding rows `range` that have not been checked yet: their
    /// CRC against the file's table, and every row finite and of unit length. Rows
    /// built in memory (not opened from a file) need no check.
    pub fn verify_rows(&self, range: std::ops::Range<usize>) -> Result<()> {
        if self.checks.crcs.is_empty() || range.is_empty() {
            return Ok(());
        }
        let (first, last) = (range.start / CRC_ROWS, (range.end - 1) / CRC_ROWS);
        let mut row = vec![0f32; self.dim];
        for b in first..=last.min(self.checks.crcs.len() - 1) {
            let (word, bit) = (&self.checks.done[b / 64], 1u64 << (b % 64));
            if word.load(Ordering::Acquire) & bit != 0 {
                continue;
            }
            let rows = b * CRC_ROWS..((b + 1) * CRC_ROWS).min(self.len());
            let path = self.path.clone().unwrap_or_default();
            if block_crc(&self.descriptors, self.dim, rows.clone()) != self.checks.crcs[b] {
                return Err(Error::Database {
                    path,
                    reason: format!(
                        "rows {}..{} do not match their CRC (the file was modified or damaged): rebuild it with `camal index`",
                        rows.start, rows.end
                    ),
                });
            }
            for i in rows {
                widen(&self.descriptors, self.dim, i, &mut row);
                Self::check_descriptor(&row)
                    .map_err(|why| Error::Database { path: path.clone(), reason: format!("reference {i}: {why}") })?;
            }
            word.fetch_or(bit, Ordering::AcqRel);
        }
        Ok(())
    }
}

/// CRC-32 of the bytes of rows `rows` (and their scales).
fn block_crc(rows: &Rows, dim: usize, range: std::ops::Range<usize>) -> u32 {
    let mut h = crc32fast::Hasher::new();
    match rows {
        Rows::F16(v) => h.update(bytemuck::cast_slice(&v[range.start * dim..range.end * dim])),
        Rows::I8 { values, scales } => {
            h.update(bytemuck::cast_slice(&values[range.start * dim..range.end * dim]));
            h.update(bytemuck::cast_slice(&scales[range]));
        }
    }
    h.finalize()
}

fn block_crcs(rows: &Rows, dim: usize, n: usize) -> Vec<u32> {
    (0..n.div_ceil(CRC_ROWS)).map(|b| block_crc(rows, dim, b * CRC_ROWS..((b + 1) * CRC_ROWS).min(n))).collect()
}

/// The names table: a JSON array, so that any name (a file name may hold a newline)
/// reads back as it was written.
fn encode_names(names: &[String]) -> Result<Vec<u8>> {
    serde_json::to_vec(names).map_err(|e| Error::Encode { what: "database", reason: e.to_string() })
}

fn placement(
    identity: &str,
    source: &str,
    first_row: usize,
    shard_of: Option<&ShardOf>,
    codebook: &str,
    projection: &str,
    drives: &str,
) -> String {
    let of = shard_of.map_or_else(String::new, |s| format!("{}/{}", s.map, s.rows));
    // Maps written before drives were recorded keep their checksum.
    if drives.is_empty() {
        serde_json::json!([identity, source, first_row, of, codebook, projection]).to_string()
    } else {
        serde_json::json!([identity, source, first_row, of, codebook, projection, drives]).to_string()
    }
}

/// The drives table as the file's metadata holds it.
fn drives_json(drives: &[Drive]) -> String {
    serde_json::to_string(drives).unwrap_or_default()
}

/// SHA-256 over the small tables a database file holds (the CRC table covers the
/// rows), its shape and its placement.
fn checksum(
    crcs: &[i64],
    frame_indices: &[i64],
    stamps_ns: &[i64],
    names: &[u8],
    n: usize,
    dim: usize,
    placed: &str,
) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(format!("{n}x{dim}").as_bytes());
    h.update(placed.as_bytes());
    h.update(bytemuck::cast_slice::<i64, u8>(crcs));
    h.update(bytemuck::cast_slice::<i64, u8>(frame_indices));
    h.update(bytemuck::cast_slice::<i64, u8>(stamps_ns));
    h.update(names);
    format!("sha256:{:x}", h.finalize())
}

/// Appends one row to `rows` in their precision.
fn append(rows: &mut Rows, row: &[f32]) {
    match rows {
        Rows::F16(h) => {
            let h = h.to_mut();
            let at = h.len();
            h.resize(at + row.len(), f16::ZERO);
            h[at..].convert_from_f32_slice(row);
        }
        Rows::I8 { values, scales } => {
            let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            let scale = if max > 0.0 { max / 127.0 } else { 1.0 };
            values.to_mut().extend(row.iter().map(|&v| (v / scale).round().clamp(-127.0, 127.0) as i8));
            scales.to_mut().push(scale);
        }
    }
}

/// Row `i` of `rows` (`dim` wide) as f32 into `out`.
pub fn widen(rows: &Rows, dim: usize, i: usize, out: &mut [f32]) {
    match rows {
        Rows::F16(h) => h[i * dim..(i + 1) * dim].convert_to_f32_slice(out),
        Rows::I8 { values, scales } => {
            let s = scales[i];
            for (o, &q) in out.iter_mut().zip(&values[i * dim..(i + 1) * dim]) {
                *o = s * q as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensorfile::TensorFile;

    fn unit(dim: usize, seed: usize) -> Vec<f32> {
        let v: Vec<f32> = (0..dim).map(|i| ((i * 31 + seed * 17) % 13) as f32 - 6.0).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    fn saved(rows: &[Vec<f32>]) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("db.camaldb");
        let mut db = Database::new(rows[0].len(), "id".into(), "{}".into());
        for (i, r) in rows.iter().enumerate() {
            // Rows are pushed unchecked here, as a damaged or foreign writer would.
            append(&mut db.descriptors, r);
            db.frame_indices.push(i as i64);
            db.stamps_ns.push(i as i64 * 100);
            db.names.push("t".into());
        }
        db.save(&path).unwrap();
        (dir, path)
    }

    #[test]
    fn a_database_round_trips_and_a_flipped_byte_is_refused() {
        let (_d, path) = saved(&[unit(64, 1), unit(64, 2), unit(64, 3)]);
        let db = Database::load(&path).unwrap();
        assert_eq!(db.len(), 3);
        assert!(matches!(&db.descriptors, Rows::F16(h) if h.is_mapped()), "opened by mapping");
        let good = std::fs::read(&path).unwrap();
        // A flip anywhere past the header, in any tensor, is caught at open or by
        // the rows' check; never a panic.
        let header = 8 + u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
        for at in (header..good.len()).step_by(37) {
            let mut bytes = good.clone();
            bytes[at] ^= 0x10;
            std::fs::write(&path, &bytes).unwrap();
            let e = Database::load(&path).unwrap_err().to_string();
            assert!(e.contains("db.camaldb") && (e.contains("checksum") || e.contains("CRC")), "byte {at}: {e}");
        }
    }

    #[test]
    fn a_truncated_or_foreign_file_is_a_clear_error() {
        let (_d, path) = saved(&[unit(64, 1), unit(64, 2)]);
        let good = std::fs::read(&path).unwrap();
        for len in [0, 7, 20, good.len() / 2, good.len() - 1] {
            std::fs::write(&path, &good[..len]).unwrap();
            let e = Database::open(&path).unwrap_err().to_string();
            assert!(e.contains("db.camaldb") && e.contains("reference database"), "{len} bytes: {e}");
        }
        let mut f = TensorFile::default();
        f.metadata.insert("camal.kind".into(), "codebook".into());
        f.write(&path).unwrap();
        let e = Database::open(&path).unwrap_err().to_string();
        assert!(e.contains("not a camal reference database"), "{e}");
    }

    /// Rows are checked block by block when first used: a damaged block is refused,
    /// the others still serve.
    #[test]
    fn damaged_rows_are_found_when_their_block_is_used() {
        let rows: Vec<Vec<f32>> = (0..3 * CRC_ROWS).map(|i| unit(64, i)).collect();
        let (_d, path) = saved(&rows);
        let mut bytes = std::fs::read(&path).unwrap();
        let db = Database::open(&path).unwrap();
        let Rows::F16(h) = &db.descriptors else { panic!("f16") };
        // Row 2 * CRC_ROWS + 1, element 5, in the file.
        let Slab::Mapped { offset, .. } = h else { panic!("mapped") };
        let at = offset + 2 * ((2 * CRC_ROWS + 1) * 64 + 5);
        drop(db);
        bytes[at] ^= 0x01;
        std::fs::write(&path, &bytes).unwrap();
        let db = Database::open(&path).unwrap();
        db.verify_rows(0..2 * CRC_ROWS).unwrap();
        let e = db.verify_rows(2 * CRC_ROWS + 1..2 * CRC_ROWS + 2).unwrap_err().to_string();
        assert!(e.contains("CRC") && e.contains("db.camaldb"), "{e}");
        assert!(db.verify().is_err());
    }

    #[test]
    fn eight_bit_storage_is_written_and_mapped() {
        let rows: Vec<Vec<f32>> = (0..10).map(|i| unit(64, i)).collect();
        let mut db = Database::new(64, "id".into(), "{}".into());
        for (i, r) in rows.iter().enumerate() {
            db.push(r, i as i64, 0, "x");
        }
        db.set_storage(Storage::I8);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("i8.camaldb");
        db.save(&path).unwrap();
        let back = Database::load(&path).unwrap();
        assert_eq!(back.storage(), Storage::I8);
        assert_eq!(back.descriptor_f32(7), db.descriptor_f32(7));
        assert_eq!(back.bytes_per_reference(), 68);
    }

    #[test]
    fn non_finite_or_non_unit_descriptors_are_refused() {
        let mut nan = unit(64, 1);
        nan[5] = f32::NAN;
        let (_d, path) = saved(&[unit(64, 0), nan]);
        let e = Database::load(&path).unwrap_err().to_string();
        assert!(e.contains("reference 1") && e.contains("NaN"), "{e}");
        let long: Vec<f32> = unit(64, 2).iter().map(|v| v * 2.0).collect();
        let (_d, path) = saved(&[long]);
        let e = Database::load(&path).unwrap_err().to_string();
        assert!(e.contains("reference 0") && e.contains("norm"), "{e}");
        assert!(Database::check_descriptor(&unit(64, 3)).is_ok());
        assert!(Database::check_descriptor(&[0.0; 8]).is_ok(), "an all-zero VLAD is harmless");
    }
}
