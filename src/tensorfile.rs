//! Reading and writing named tensors with string metadata, in the safetensors format.
//!
//! Models, codebooks and reference databases are all safetensors files: loading one is
//! a header parse plus a memcpy per tensor, never per-element parsing.

use std::collections::HashMap;
use std::marker::PhantomData;
use std::path::Path;
use std::sync::Arc;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::{Error, Result};

/// Elements held in memory, or mapped from a tensor file.
#[derive(Clone)]
pub enum Slab<T> {
    Owned(Vec<T>),
    Mapped { map: Arc<memmap2::Mmap>, offset: usize, len: usize, of: PhantomData<T> },
}

impl<T> std::fmt::Debug for Slab<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Slab::Owned(v) => write!(f, "Owned({} elements)", v.len()),
            Slab::Mapped { len, .. } => write!(f, "Mapped({len} elements)"),
        }
    }
}

impl<T: bytemuck::Pod> std::ops::Deref for Slab<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        match self {
            Slab::Owned(v) => v,
            // Offset, length and alignment were checked when the slab was made.
            Slab::Mapped { map, offset, len, .. } => {
                bytemuck::cast_slice(&map[*offset..*offset + len * std::mem::size_of::<T>()])
            }
        }
    }
}

impl<T: bytemuck::Pod> Slab<T> {
    /// The elements as a vector to change (a mapped slab is copied first).
    pub(crate) fn to_mut(&mut self) -> &mut Vec<T> {
        if let Slab::Mapped { .. } = self {
            *self = Slab::Owned(self.to_vec());
        }
        match self {
            Slab::Owned(v) => v,
            Slab::Mapped { .. } => unreachable!("converted above"),
        }
    }

    /// Whether the elements live in a mapped file.
    #[cfg(test)]
    pub(crate) fn is_mapped(&self) -> bool {
        matches!(self, Slab::Mapped { .. })
    }
}

/// A slab over `len` elements at `offset` of `map`, or an owned copy where the file
/// does not align them for `T`.
pub(crate) fn slab<T: bytemuck::Pod>(map: &Arc<memmap2::Mmap>, offset: usize, len: usize) -> Slab<T> {
    let size = std::mem::size_of::<T>();
    match bytemuck::try_cast_slice::<u8, T>(&map[offset..offset + len * size]) {
        Ok(_) => Slab::Mapped { map: map.clone(), offset, len, of: PhantomData },
        Err(_) => Slab::Owned(bytemuck::pod_collect_to_vec(&map[offset..offset + len * size])),
    }
}

/// An owned tensor read from, or to be written to, a tensor file.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Tensor {
    F32 {
        shape: Vec<usize>,
        data: Vec<f32>,
    },
    F16 {
        shape: Vec<usize>,
        data: Vec<u16>,
    },
    I64 {
        shape: Vec<usize>,
        data: Vec<i64>,
    },
    U8 {
        shape: Vec<usize>,
        data: Vec<u8>,
    },
    /// Signed bytes, carried as their bits.
    I8 {
        shape: Vec<usize>,
        data: Vec<u8>,
    },
}

impl Tensor {
    /// The tensor's shape.
    pub(crate) fn shape(&self) -> &[usize] {
        match self {
            Tensor::F32 { shape, .. }
            | Tensor::F16 { shape, .. }
            | Tensor::I64 { shape, .. }
            | Tensor::U8 { shape, .. }
            | Tensor::I8 { shape, .. } => shape,
        }
    }

    fn dtype(&self) -> Dtype {
        match self {
            Tensor::F32 { .. } => Dtype::F32,
            Tensor::F16 { .. } => Dtype::F16,
            Tensor::I64 { .. } => Dtype::I64,
            Tensor::U8 { .. } => Dtype::U8,
            Tensor::I8 { .. } => Dtype::I8,
        }
    }

    fn bytes(&self) -> &[u8] {
        match self {
            Tensor::F32 { data, .. } => bytemuck::cast_slice(data),
            Tensor::F16 { data, .. } => bytemuck::cast_slice(data),
            Tensor::I64 { data, .. } => bytemuck::cast_slice(data),
            Tensor::U8 { data, .. } | Tensor::I8 { data, .. } => data,
        }
    }
}

/// The contents of one tensor file: tensors by name plus string metadata.
#[derive(Debug, Default, Clone)]
pub(crate) struct TensorFile {
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

/// Which kind of file is being read, so errors say "not a valid codebook" rather than
/// a generic parse failure.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Kind {
    Model,
    Codebook,
    Projection,
    Database,
    /// An approximate nearest-neighbour index of a database; reported as a database
    /// error (it is part of one) whose reason starts with "index".
    Index,
}

impl Kind {
    /// Builds the error variant for this kind of file.
    pub(crate) fn error(self, path: &Path, reason: impl Into<String>) -> Error {
        let path = path.to_path_buf();
        let reason = reason.into();
        match self {
            Kind::Model => Error::Model { path, reason },
            Kind::Codebook => Error::Codebook { path, reason },
            Kind::Projection => Error::Projection { path, reason },
            Kind::Database => Error::Database { path, reason },
            Kind::Index => Error::Database { path, reason: format!("index: {reason}") },
        }
    }
}

impl TensorFile {
    /// Reads a tensor file from disk.
    pub(crate) fn read(path: &Path, kind: Kind) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, path, kind)
    }

    /// Parses a tensor file already in memory; `path` names it in errors.
    pub(crate) fn from_bytes(bytes: &[u8], path: &Path, kind: Kind) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| kind.error(path, e.to_string()))?;
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| kind.error(path, e.to_string()))?;
        let mut tensors = HashMap::new();
        for (name, view) in st.iter() {
            let shape = view.shape().to_vec();
            let raw = view.data();
            let tensor = match view.dtype() {
                Dtype::F32 => Tensor::F32 { shape, data: bytemuck::pod_collect_to_vec(raw) },
                Dtype::F16 => Tensor::F16 { shape, data: bytemuck::pod_collect_to_vec(raw) },
                Dtype::I64 => Tensor::I64 { shape, data: bytemuck::pod_collect_to_vec(raw) },
                Dtype::U8 => Tensor::U8 { shape, data: raw.to_vec() },
                Dtype::I8 => Tensor::I8 { shape, data: raw.to_vec() },
                other => return Err(kind.error(path, format!("tensor {name:?} has unsupported dtype {other:?}"))),
            };
            tensors.insert(name.to_string(), tensor);
        }
        Ok(TensorFile { tensors, metadata: meta.metadata().clone().unwrap_or_default() })
    }

    /// Serialises to safetensors bytes.
    pub(crate) fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut views = Vec::with_capacity(self.tensors.len());
        for (name, t) in &self.tensors {
            let view = TensorView::new(t.dtype(), t.shape().to_vec(), t.bytes())
                .map_err(|e| Error::Encode { what: "tensor file", reason: format!("tensor {name}: {e}") })?;
            views.push((name.clone(), view));
        }
        safetensors::serialize(views, Some(self.metadata.clone()))
            .map_err(|e| Error::Encode { what: "tensor file", reason: e.to_string() })
    }

    /// Writes atomically (temporary file then rename), so an interrupted write never
    /// leaves a half-written database that a later run would trust.
    pub(crate) fn write(&self, path: &Path) -> Result<()> {
        crate::files::write_atomic(path, &self.to_bytes()?)
    }

    /// Takes an f32 tensor out, checking its rank.
    pub(crate) fn take_f32(
        &mut self,
        name: &str,
        rank: usize,
        path: &Path,
        kind: Kind,
    ) -> Result<(Vec<usize>, Vec<f32>)> {
        match self.tensors.remove(name) {
            Some(Tensor::F32 { shape, data }) if shape.len() == rank => Ok((shape, data)),
            Some(t) => {
                Err(kind
                    .error(path, format!("tensor {name:?} should be f32 of rank {rank}, found shape {:?}", t.shape())))
            }
            None => Err(kind.error(path, format!("missing tensor {name:?}"))),
        }
    }

    /// Takes an i64 tensor out.
    pub(crate) fn take_i64(&mut self, name: &str, path: &Path, kind: Kind) -> Result<Vec<i64>> {
        match self.tensors.remove(name) {
            Some(Tensor::I64 { data, .. }) => Ok(data),
            Some(t) => Err(kind.error(path, format!("tensor {name:?} should be i64, found shape {:?}", t.shape()))),
            None => Err(kind.error(path, format!("missing tensor {name:?}"))),
        }
    }

    /// A metadata value, or an error naming the missing key.
    pub(crate) fn meta(&self, key: &str, path: &Path, kind: Kind) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| kind.error(path, format!("missing metadata key {key:?}")))
    }
}
