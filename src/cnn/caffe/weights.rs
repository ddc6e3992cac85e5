//! The caffemodel. Only the convolutions' layers are kept, still encoded, when the file
//! is read (the fully connected layers hold most of its bytes); each is decoded when the
//! network builder asks for it and checked against the shape the prototxt implies, so
//! weights that do not fit the prototxt fail with a message naming the layer.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use prost::bytes::Bytes;
use prost::Message as _;
use sha2::Sha256;

use super::proto::{self, BlobProto};
use super::{hash_part, CaffeModel, CaffeNet};
use crate::cnn::WeightSource;
use crate::error::{Error, Result};

/// Where the Caffe weights come from, for the message shown when they are missing.
pub const WEIGHTS_HELP: &str = "Caffe weights are not bundled with camal. HybridNet and AMOSNet \
(HybridNet.caffemodel, AMOSNet.caffemodel) come from the pretrained-model downloads of the VPR-Bench \
repository (github.com/MubarizZaffar/VPR-Bench); AlexNet-Places365 (alexnet_places365.caffemodel) from \
the MIT Places365 release (github.com/CSAILVision/places365). Put the file in the model folder, or point \
[model] dir or --model-dir at the folder that holds it";

/// One layer's encoded parameters in a caffemodel.
#[derive(Clone)]
struct EncodedLayer {
    legacy: bool,
    bytes: Bytes,
}

/// The weights of a caffemodel: the encoded layers camal may need (the convolutions),
/// decoded on demand.
#[derive(Clone)]
pub(super) struct CaffeWeights {
    path: PathBuf,
    layers: HashMap<String, EncodedLayer>,
    /// Every layer name in the file, in order, for messages.
    names: Vec<String>,
}

impl std::fmt::Debug for CaffeWeights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CaffeWeights").field("path", &self.path).field("layers", &self.names.len()).finish()
    }
}

impl CaffeWeights {
    /// Reads a caffemodel, hashing it into `hash`, and keeps the layers `net` convolves with.
    pub(super) fn load(path: &Path, net: &CaffeNet, hash: &mut Sha256) -> Result<CaffeWeights> {
        let bytes = std::fs::read(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::Missing {
                path: path.to_path_buf(),
                what: format!("Caffe weights (.caffemodel) not found. {WEIGHTS_HELP}"),
            },
            _ => Error::io(path, e),
        })?;
        hash_part(hash, &bytes);
        let bad = |reason: String| Error::Model { path: path.to_path_buf(), reason };
        let index = proto::NetIndex::decode(Bytes::from(bytes))
            .map_err(|e| bad(format!("not a Caffe model (binary NetParameter), or truncated: {e}")))?;
        let wanted: std::collections::HashSet<&str> = net.convs.values().map(|c| c.layer.as_str()).collect();
        let mut layers = HashMap::new();
        let mut names = Vec::new();
        let all = index.layer.iter().map(|b| (false, b)).chain(index.layers.iter().map(|b| (true, b)));
        for (legacy, b) in all {
            let name = if legacy {
                let h = proto::V1LayerHead::decode(b.clone()).map_err(|e| bad(format!("a layer is damaged: {e}")))?;
                if h.name.is_none() && h.v0.is_some() {
                    return Err(bad(
                        "is in Caffe's pre-2014 V0 format; upgrade it with Caffe's upgrade_net_proto_binary".into(),
                    ));
                }
                h.name.unwrap_or_default()
            } else {
                let h = proto::LayerHead::decode(b.clone()).map_err(|e| bad(format!("a layer is damaged: {e}")))?;
                h.name.unwrap_or_default()
            };
            if wanted.contains(name.as_str()) && !layers.contains_key(&name) {
                // Copied out so that the rest of the file (mostly the fully connected
                // layers) is freed.
                layers.insert(name.clone(), EncodedLayer { legacy, bytes: Bytes::copy_from_slice(b) });
            }
            names.push(name);
        }
        if names.is_empty() {
            return Err(bad("holds no layers: not a Caffe model (binary NetParameter)".into()));
        }
        Ok(CaffeWeights { path: path.to_path_buf(), layers, names })
    }

    /// The blobs of a Caffe layer.
    fn blobs(&self, layer: &str) -> Result<Vec<BlobProto>> {
        let bad = |reason: String| Error::Model { path: self.path.clone(), reason };
        let Some(l) = self.layers.get(layer) else {
            let mut shown: Vec<&str> = self.names.iter().map(String::as_str).take(20).collect();
            if self.names.len() > 20 {
                shown.push("...");
            }
            return Err(bad(format!(
                "has no weights for layer {layer:?} (its layers: {}); is the file truncated, or from another model?",
                shown.join(", ")
            )));
        };
        let blobs = if l.legacy {
            proto::V1LayerBlobs::decode(l.bytes.clone()).map(|m| m.blobs)
        } else {
            proto::LayerBlobs::decode(l.bytes.clone()).map(|m| m.blobs)
        };
        blobs.map_err(|e| bad(format!("layer {layer:?} is damaged: {e}")))
    }
}

impl CaffeModel {
    /// A convolution's weight and bias, checked against the prototxt.
    fn conv(&self, name: &str) -> Result<Decoded> {
        let c = self.net.convs.get(name).ok_or_else(|| Error::Layer {
            layer: name.to_string(),
            reason: "no convolution of that name in the prototxt".into(),
        })?;
        let shape = c.shape.to_vec();
        let Some(w) = &self.weights else {
            let n = shape.iter().product();
            return Ok((shape, vec![0.0; n], vec![0.0; c.shape[0]]));
        };
        let bad = |reason: String| Error::Model { path: w.path.clone(), reason };
        let blobs = w.blobs(&c.layer)?;
        let need = if c.bias { 2 } else { 1 };
        if blobs.len() < need {
            return Err(bad(format!(
                "layer {:?} has {} parameter blobs; the prototxt ({}) needs {need} (weights{})",
                c.layer,
                blobs.len(),
                self.prototxt.display(),
                if c.bias { " and bias" } else { "" }
            )));
        }
        let (ws, wd) = blobs[0].values().map_err(|e| bad(format!("layer {:?} weights: {e}", c.layer)))?;
        if ws != shape {
            return Err(bad(format!(
                "layer {:?} has weights of shape {ws:?}, but the prototxt ({}) makes them {shape:?}: are they from the same model?",
                c.layer,
                self.prototxt.display()
            )));
        }
        let bias = if c.bias {
            let (bs, bd) = blobs[1].values().map_err(|e| bad(format!("layer {:?} bias: {e}", c.layer)))?;
            // Legacy blobs store a bias as 1 x 1 x 1 x O.
            let squeezed: Vec<usize> = bs.iter().copied().skip_while(|&d| d == 1).collect();
            let squeezed = if squeezed.is_empty() { vec![1] } else { squeezed };
            if squeezed != [c.shape[0]] {
                return Err(bad(format!(
                    "layer {:?} has a bias of shape {bs:?}, but the prototxt ({}) makes it [{}]",
                    c.layer,
                    self.prototxt.display(),
                    c.shape[0]
                )));
            }
            bd
        } else {
            Vec::new()
        };
        Ok((shape, wd, bias))
    }
}

/// A convolution's weight shape, weight and bias.
type Decoded = (Vec<usize>, Vec<f32>, Vec<f32>);

/// Feeds the network builder: `NAME.weight` / `NAME.bias` for camal layer NAME, decoded
/// from the Caffe layer that convolution came from.
pub(super) struct Source<'a> {
    pub(super) model: &'a CaffeModel,
    /// The last convolution decoded: its name, weight shape, weight and bias.
    pub(super) cached: Option<(String, Decoded)>,
    pub(super) error: Option<Error>,
}

impl WeightSource for Source<'_> {
    fn get(&mut self, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
        let (layer, bias) = match (name.strip_suffix(".weight"), name.strip_suffix(".bias")) {
            (Some(l), _) => (l, false),
            (_, Some(l)) => (l, true),
            _ => return None,
        };
        if self.cached.as_ref().is_none_or(|c| c.0 != layer) {
            match self.model.conv(layer) {
                Ok(d) => self.cached = Some((layer.to_string(), d)),
                Err(e) => {
                    self.error.get_or_insert(e);
                    return None;
                }
            }
        }
        let (_, (s, w, b)) = self.cached.as_ref()?;
        if bias {
            Some((vec![b.len()], b.clone()))
        } else {
            Some((s.clone(), w.clone()))
        }
    }
}
