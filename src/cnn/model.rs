//! Model files: a network description plus its weights in one safetensors file, and
//! the default model embedded in the binary.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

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
    file: TensorFile,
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

    /// Loads `"default"` as the embedded model, anything else as a path.
    pub fn open(name_or_path: &str, base: &Path) -> Result<Model> {
        if name_or_path == DEFAULT_MODEL_NAME {
            Self::embedded()
        } else {
            let p = PathBuf::from(name_or_path);
            Self::load(&if p.is_absolute() { p } else { base.join(p) })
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
            file,
        })
    }

    /// Builds the network for this input size, computing only what `outputs` need.
    pub fn network(&self, height: usize, width: usize, outputs: &[String]) -> Result<Network> {
        let mut src = FileWeights(&self.file);
        Network::build(&self.spec, &mut src, height, width, outputs).map_err(|e| match e {
            Error::Invalid(reason) => Error::Model { path: PathBuf::from(&self.source), reason },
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
