//! Model files: a network description plus its weights in one safetensors file, the
//! default model embedded in the binary, and Caffe models (prototxt + caffemodel + mean
//! file, see [`super::caffe`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use sha2::{Digest, Sha256};

use super::caffe::{has_ext, CaffeFiles, CaffeModel};
use super::spec::NetworkSpec;
use super::{Network, WeightSource};
use crate::error::{Error, Result};
use crate::tensorfile::{Kind, Tensor, TensorFile};

/// The default model's bytes: EfficientNet-Lite0 (ImageNet) cut after block 10's
/// depthwise convolution. See `models/README.md` for its provenance.
pub const DEFAULT_MODEL: &[u8] = include_bytes!("../../models/efficientnet-lite0-b10.safetensors");

/// The name pipelines use for the embedded model.
pub const DEFAULT_MODEL_NAME: &str = "default";

/// A loaded model: description, weights and identity.
#[derive(Debug, Clone)]
pub struct Model {
    pub spec: NetworkSpec,
    pub provenance: String,
    /// `sha256:<hex>` of the model file, recorded in databases and codebooks so results
    /// of different models are never mixed.
    pub identity: String,
    /// Where it came from: a path, or "embedded default".
    pub source: String,
    weights: Weights,
}

/// Where a model's weights live.
#[derive(Debug, Clone)]
enum Weights {
    File(TensorFile),
    Caffe(Arc<CaffeModel>),
}

/// The model a pipeline or command line names.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelRef {
    /// `"default"`, a camal model file, or a Caffe `.prototxt` / `.caffemodel` / folder
    /// whose other files are found beside it.
    Named(String),
    /// The files of a Caffe model, named one by one.
    Caffe(CaffeFiles),
}

impl std::fmt::Display for ModelRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelRef::Named(s) => f.write_str(s),
            ModelRef::Caffe(c) => c.fmt(f),
        }
    }
}

impl From<&str> for ModelRef {
    fn from(s: &str) -> Self {
        ModelRef::Named(s.to_string())
    }
}

impl From<String> for ModelRef {
    fn from(s: String) -> Self {
        ModelRef::Named(s)
    }
}

impl From<&String> for ModelRef {
    fn from(s: &String) -> Self {
        ModelRef::Named(s.clone())
    }
}

impl From<&ModelRef> for ModelRef {
    fn from(m: &ModelRef) -> Self {
        m.clone()
    }
}

impl Model {
    /// The model compiled into the binary.
    pub fn embedded() -> Result<Model> {
        Self::from_bytes(DEFAULT_MODEL, Path::new("<embedded default model>"))
    }

    /// Loads a camal model file (`.safetensors` with `camal.network` metadata).
    pub fn load(path: &Path) -> Result<Model> {
        let bytes = std::fs::read(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::Model {
                path: path.to_path_buf(),
                reason: "file not found (use model = \"default\" for the embedded model, or convert one with tools/convert_model.py)".into(),
            },
            _ => Error::io(path, e),
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Loads `"default"` as the embedded model, a `.prototxt`, `.caffemodel` or folder
    /// as a Caffe model (its weights and mean file found beside it), anything else as a
    /// camal model file; relative paths start at `base`.
    pub fn open(model: impl Into<ModelRef>, base: &Path) -> Result<Model> {
        let name_or_path = match model.into() {
            ModelRef::Caffe(files) => return Self::caffe(&files, base),
            ModelRef::Named(s) => s,
        };
        if name_or_path == DEFAULT_MODEL_NAME {
            return Self::embedded();
        }
        let p = PathBuf::from(&name_or_path);
        let p = if p.is_absolute() { p } else { base.join(p) };
        if has_ext(&p, "prototxt") || has_ext(&p, "caffemodel") || p.is_dir() {
            let files = CaffeFiles::discover(&p)?;
            let dir = files.prototxt.parent().unwrap_or(Path::new(".")).display().to_string();
            if files.weights.is_none() {
                return Err(Error::Model {
                    path: dir.into(),
                    reason: format!(
                        "no .caffemodel beside {} ({})",
                        files.prototxt.display(),
                        super::caffe::WEIGHTS_HELP
                    ),
                });
            }
            if files.mean.is_none() {
                return Err(Error::Model {
                    path: dir.into(),
                    reason: format!(
                        "no mean file (.npy or .binaryproto) beside {}; name one (or [B, G, R] values) in a pipeline's [model] mean",
                        files.prototxt.display()
                    ),
                });
            }
            // The discovered paths already start at `base`.
            return Self::caffe(&files, Path::new(""));
        }
        Self::load(&p)
    }

    /// Loads a Caffe model from its files (relative paths start at `dir`); without
    /// weights, the architecture with zero weights.
    pub fn caffe(files: &CaffeFiles, dir: &Path) -> Result<Model> {
        let m = CaffeModel::open(files, dir)?;
        Ok(Model {
            spec: m.net.spec.clone(),
            provenance: m.provenance.clone(),
            identity: m.identity.clone(),
            source: m.source(),
            weights: Weights::Caffe(Arc::new(m)),
        })
    }

    /// The layers of the model's definition that camal does not compute, as
    /// `(name, Caffe layer type)` (Caffe's fully connected head, for example).
    pub fn not_computed(&self) -> Vec<(String, String)> {
        match &self.weights {
            Weights::Caffe(m) => m.net.not_computed.iter().map(|n| (n.name.clone(), n.kind.clone())).collect(),
            Weights::File(_) => Vec::new(),
        }
    }

    fn from_bytes(bytes: &[u8], path: &Path) -> Result<Model> {
        let file = TensorFile::from_bytes(bytes, path, Kind::Model)?;
        let json = file.meta("camal.network", path, Kind::Model)?;
        let spec: NetworkSpec = serde_json::from_str(json)
            .map_err(|e| Kind::Model.error(path, format!("bad camal.network description: {e}")))?;
        let identity = format!("sha256:{:x}", Sha256::digest(bytes));
        Ok(Model {
            spec,
            provenance: file.metadata.get("camal.provenance").cloned().unwrap_or_default(),
            identity,
            source: path.display().to_string(),
            weights: Weights::File(file),
        })
    }

    /// The files the model was read from (none for the embedded one).
    pub fn files(&self) -> Vec<PathBuf> {
        match &self.weights {
            Weights::Caffe(m) => std::iter::once(m.prototxt.clone()).chain(m.weights_path.clone()).collect(),
            Weights::File(_) => {
                let p = PathBuf::from(&self.source);
                if p.is_file() {
                    vec![p]
                } else {
                    Vec::new()
                }
            }
        }
    }

    /// Builds the network for this input size, computing only what `outputs` need.
    pub fn network(&self, height: usize, width: usize, outputs: &[String]) -> Result<Network> {
        let file = match &self.weights {
            Weights::File(f) => f,
            Weights::Caffe(m) => return m.network(&self.spec, height, width, outputs),
        };
        let mut src = FileWeights(file);
        Network::build(&self.spec, &mut src, height, width, outputs).map_err(|e| match e {
            e @ Error::Layer { .. } => Error::Model { path: PathBuf::from(&self.source), reason: e.to_string() },
            e => e,
        })
    }
}

struct FileWeights<'a>(&'a TensorFile);

impl WeightSource for FileWeights<'_> {
    fn get(&mut self, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
        match self.0.tensors.get(name)? {
            Tensor::F32 { shape, data } => Some((shape.clone(), data.clone())),
            _ => None,
        }
    }
}
