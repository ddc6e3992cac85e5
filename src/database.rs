//! The reference database: every reference frame's descriptor plus where it came from,
//! and the identity of the pipeline that produced them, in one tensor file.
//!
//! Descriptors are stored as half-precision floats: matching one query reads the whole
//! database, so it is bound by memory bandwidth, and halving the bytes halves the
//! time (and the file and memory size). Unit-length descriptors lose about 1e-3 of
//! relative precision per element, well below the score gaps that decide a match.
//! For matching, a database can also be held as 8-bit integers with a scale per
//! reference ([`Storage::I8`]): half the bytes again; the score error stays around
//! 1e-4 (the quantisation error is spread over tens of thousands of elements). Files
//! are always written in half precision.

use std::path::Path;

use half::f16;
use half::slice::HalfFloatSliceExt;

use crate::error::Result;
use crate::tensorfile::{Kind, Tensor, TensorFile};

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
    F16(Vec<f16>),
    I8 { values: Vec<i8>, scales: Vec<f32> },
}

impl Default for Rows {
    fn default() -> Self {
        Rows::F16(Vec::new())
    }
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
        let n = self.len();
        let rows = std::mem::take(&mut self.descriptors);
        let mut row = vec![0f32; self.dim];
        self.descriptors = match storage {
            Storage::F16 => Rows::F16(Vec::with_capacity(n * self.dim)),
            Storage::I8 => Rows::I8 { values: Vec::with_capacity(n * self.dim), scales: Vec::with_capacity(n) },
        };
        for i in 0..n {
            widen(&rows, self.dim, i, &mut row);
            append(&mut self.descriptors, &row);
        }
    }

    /// Appends one reference.
    pub fn push(&mut self, descriptor: &[f32], frame_index: i64, stamp_ns: i64, name: &str) {
        assert_eq!(descriptor.len(), self.dim);
        append(&mut self.descriptors, descriptor);
        self.frame_indices.push(frame_index);
        self.stamps_ns.push(stamp_ns);
        self.names.push(name.to_string());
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

    /// Writes the database file (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        let n = self.len();
        let mut f = TensorFile::default();
        let mut half = self.clone();
        half.set_storage(Storage::F16);
        let Rows::F16(h) = &half.descriptors else { unreachable!("converted to f16") };
        let bits: Vec<u16> = h.iter().map(|v| v.to_bits()).collect();
        let names = self.names.join("\n").into_bytes();
        f.metadata.insert("camal.checksum".into(), checksum(&bits, &self.frame_indices, &self.stamps_ns, &names));
        f.tensors.insert("descriptors".into(), Tensor::F16 { shape: vec![n, self.dim], data: bits });
        f.tensors.insert("frame_indices".into(), Tensor::I64 { shape: vec![n], data: self.frame_indices.clone() });
        f.tensors.insert("stamps_ns".into(), Tensor::I64 { shape: vec![n], data: self.stamps_ns.clone() });
        f.tensors.insert("names".into(), Tensor::U8 { shape: vec![names.len()], data: names });
        f.metadata.insert("camal.kind".into(), "database".into());
        f.metadata.insert("camal.identity".into(), self.identity.clone());
        f.metadata.insert("camal.settings".into(), self.settings.clone());
        f.metadata.insert("camal.source".into(), self.source.clone());
        f.metadata.insert("camal.version".into(), env!("CARGO_PKG_VERSION").into());
        f.write(path)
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

    /// Loads a database file, checking it is internally consistent.
    pub fn load(path: &Path) -> Result<Database> {
        let kind = Kind::Database;
        let mut f = TensorFile::read(path, kind)?;
        if f.metadata.get("camal.kind").map(String::as_str) != Some("database") {
            return Err(kind.error(path, "not a camal reference database (metadata camal.kind is not \"database\")"));
        }
        let (shape, descriptors) = match f.tensors.remove("descriptors") {
            Some(Tensor::F16 { shape, data }) if shape.len() == 2 => {
                (shape, data.into_iter().map(f16::from_bits).collect::<Vec<_>>())
            }
            Some(Tensor::F32 { shape, data }) if shape.len() == 2 => {
                let mut h = vec![f16::ZERO; data.len()];
                h.convert_from_f32_slice(&data);
                (shape, h)
            }
            Some(t) => {
                return Err(
                    kind.error(path, format!("descriptors should be a 2-d f16 tensor, found shape {:?}", t.shape()))
                )
            }
            None => return Err(kind.error(path, "missing tensor \"descriptors\"")),
        };
        if shape[0] * shape[1] != descriptors.len() {
            return Err(kind.error(path, "descriptor tensor size does not match its shape"));
        }
        let frame_indices = f.take_i64("frame_indices", path, kind)?;
        let stamps_ns = f.take_i64("stamps_ns", path, kind)?;
        let names = match f.tensors.remove("names") {
            Some(Tensor::U8 { data, .. }) => {
                String::from_utf8(data).map_err(|_| kind.error(path, "names are not UTF-8"))?
            }
            _ => return Err(kind.error(path, "missing tensor \"names\"")),
        };
        let names_joined = names;
        let names: Vec<String> =
            if shape[0] == 0 { Vec::new() } else { names_joined.split('\n').map(str::to_string).collect() };
        let n = shape[0];
        if frame_indices.len() != n || stamps_ns.len() != n || names.len() != n {
            return Err(kind.error(
                path,
                format!(
                    "{n} descriptors but {} frame indices, {} stamps, {} names",
                    frame_indices.len(),
                    stamps_ns.len(),
                    names.len()
                ),
            ));
        }
        let bits: Vec<u16> = descriptors.iter().map(|v| v.to_bits()).collect();
        match f.metadata.get("camal.checksum") {
            Some(c) if *c == checksum(&bits, &frame_indices, &stamps_ns, names_joined.as_bytes()) => {}
            Some(_) => {
                return Err(kind.error(
                    path,
                    "its contents do not match its checksum (the file was modified or damaged): rebuild it with `camal index`",
                ))
            }
            None => return Err(kind.error(path, "it has no checksum (an older or foreign file): rebuild it with `camal index`")),
        }
        drop(bits);
        let dim = shape[1];
        let mut row = vec![0f32; dim];
        for (i, h) in descriptors.chunks_exact(dim.max(1)).enumerate() {
            h.convert_to_f32_slice(&mut row);
            Self::check_descriptor(&row).map_err(|why| kind.error(path, format!("reference {i}: {why}")))?;
        }
        Ok(Database {
            dim,
            descriptors: Rows::F16(descriptors),
            frame_indices,
            stamps_ns,
            names,
            identity: f.meta("camal.identity", path, kind)?.to_string(),
            settings: f.metadata.get("camal.settings").cloned().unwrap_or_default(),
            source: f.metadata.get("camal.source").cloned().unwrap_or_default(),
        })
    }
}

/// SHA-256 over everything a database file holds but its metadata.
fn checksum(bits: &[u16], frame_indices: &[i64], stamps_ns: &[i64], names: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(bytemuck::cast_slice::<u16, u8>(bits));
    h.update(bytemuck::cast_slice::<i64, u8>(frame_indices));
    h.update(bytemuck::cast_slice::<i64, u8>(stamps_ns));
    h.update(names);
    format!("sha256:{:x}", h.finalize())
}

/// Appends one row to `rows` in their precision.
fn append(rows: &mut Rows, row: &[f32]) {
    match rows {
        Rows::F16(h) => {
            let at = h.len();
            h.resize(at + row.len(), f16::ZERO);
            h[at..].convert_from_f32_slice(row);
        }
        Rows::I8 { values, scales } => {
            let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            let scale = if max > 0.0 { max / 127.0 } else { 1.0 };
            values.extend(row.iter().map(|&v| (v / scale).round().clamp(-127.0, 127.0) as i8));
            scales.push(scale);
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
        let mut bytes = std::fs::read(&path).unwrap();
        let at = bytes.len() - 200;
        bytes[at] ^= 0x10;
        std::fs::write(&path, &bytes).unwrap();
        let e = Database::load(&path).unwrap_err().to_string();
        assert!(e.contains("db.camaldb") && e.contains("checksum"), "{e}");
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
