//! Caffe models run directly: a `deploy.prototxt` (the network), a `.caffemodel` (the
//! weights) and a mean file (`.npy` or `.binaryproto`), with no conversion step.
//!
//! The prototxt becomes a [`NetworkSpec`] whose layer names are Caffe's blob (top) names,
//! so `conv3` means what Caffe's `conv3` blob holds after the whole net has run: an
//! in-place ReLU is fused into the convolution that produced the blob ("conv3 after its
//! ReLU", as CAMAL uses it). Dropout and Split are aliases. Layers camal does not compute
//! (InnerProduct, Softmax, unknown types) are recorded with the reason, together with
//! everything that depends on them; asking for one of them is an error that names the
//! layer. Weights are read from the caffemodel only for the convolutions, matched by Caffe
//! layer name and checked against the shapes the prototxt implies.
//!
//! One file per concern: `files` finds a model's files, `prototxt` translates the
//! network, `weights` reads the caffemodel and matches it to the convolutions, `mean`
//! reads mean files, and `proto` holds the two wire formats they parse.

mod files;
mod mean;
mod proto;
mod prototxt;
mod weights;

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::spec::NetworkSpec;
use super::Network;
use crate::error::{Error, Result};
use weights::{CaffeWeights, Source};

pub use files::{has_ext, inspect_files, CaffeFiles};
pub use mean::{load_mean, Mean};
pub use prototxt::{CaffeNet, NotComputed};
pub use weights::WEIGHTS_HELP;

/// A loaded Caffe model: the translated network and, unless architecture only, its weights.
#[derive(Debug, Clone)]
pub struct CaffeModel {
    pub net: CaffeNet,
    weights: Option<CaffeWeights>,
    pub prototxt: PathBuf,
    pub weights_path: Option<PathBuf>,
    /// `sha256:<hex>` over the prototxt, the caffemodel and the mean values.
    pub identity: String,
    pub provenance: String,
}

impl CaffeModel {
    /// Loads the files (relative paths start at `dir`).
    pub fn open(files: &CaffeFiles, dir: &Path) -> Result<CaffeModel> {
        let at = |p: &Path| if p.is_absolute() { p.to_path_buf() } else { dir.join(p) };
        let prototxt = at(&files.prototxt);
        let (mut net, text) = CaffeNet::load(&prototxt)?;
        let mut hash = Sha256::new();
        hash.update(b"camal caffe model v1\0");
        hash_part(&mut hash, &text);
        let (mean, mean_from) = match &files.mean {
            None => ([0.0; 3], "none".to_string()),
            Some(Mean::Values(v)) => (*v, "given".to_string()),
            Some(Mean::File(p)) => (load_mean(&at(p))?, at(p).display().to_string()),
        };
        net.spec.input.mean = mean;
        hash.update(bytemuck::cast_slice::<f32, u8>(&mean));
        let weights_path = files.weights.as_deref().map(at);
        let weights = match &weights_path {
            Some(p) => Some(CaffeWeights::load(p, &net, &mut hash)?),
            None => {
                hash_part(&mut hash, b"architecture only");
                None
            }
        };
        let provenance = format!(
            "Caffe model: network {}, weights {}, mean (B, G, R) {:.2}, {:.2}, {:.2} from {mean_from}; \
             layers are named by their Caffe blobs (a convolution's blob is after its in-place ReLU)",
            prototxt.display(),
            weights_path
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| "none (architecture only: zero weights)".into()),
            mean[0],
            mean[1],
            mean[2],
        );
        Ok(CaffeModel {
            net,
            weights,
            prototxt,
            weights_path,
            identity: format!("sha256:{:x}", hash.finalize()),
            provenance,
        })
    }

    /// Where the model came from, for messages.
    pub fn source(&self) -> String {
        match &self.weights_path {
            Some(w) => w.display().to_string(),
            None => format!("{}, architecture only", self.prototxt.display()),
        }
    }

    /// Builds the network computing `outputs` (all layers camal computes when empty),
    /// reading only the weights those need.
    pub fn network(&self, spec: &NetworkSpec, height: usize, width: usize, outputs: &[String]) -> Result<Network> {
        for o in outputs {
            if let Some(why) = self.net.why_not(o) {
                return Err(Error::Model { path: self.prototxt.clone(), reason: why.to_string() });
            }
        }
        let mut src = Source { model: self, cached: None, error: None };
        let built = Network::build(spec, &mut src, height, width, outputs);
        if let Some(e) = src.error {
            return Err(e);
        }
        built.map_err(|e| match e {
            e @ Error::Layer { .. } => Error::Model { path: self.prototxt.clone(), reason: e.to_string() },
            e => e,
        })
    }
}

/// Length-prefixed, so that the parts of an identity cannot run into one another.
fn hash_part(hash: &mut Sha256, bytes: &[u8]) {
    hash.update((bytes.len() as u64).to_le_bytes());
    hash.update(bytes);
}
