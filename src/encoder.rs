//! The encoder: CNN, regions and VLAD for one frame, with the per-stage times the
//! paper reports (M_f, M_e, M_v). One encoder per worker thread; its buffers are
//! reused frame after frame.

use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::cnn::preprocess::rgb_to_tensor_on;
use crate::cnn::spec::InputSpec;
use crate::cnn::{Model, Network, Shape, Workspace};
use crate::error::{Error, Result};
use crate::regions::{LayerRegions, RegionExtractor};
use crate::timing::{ms_since as ms, FrameTimes};
use crate::vlad::{Codebook, VladEncoder};

/// One layer a pipeline reads regions from (a `[[layers]]` entry of a pipeline file).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LayerSetting {
    pub name: String,
    /// Activation scale before the integer quantisation (1.0 for Caffe models).
    #[serde(default = "one")]
    pub scale: f32,
}

fn one() -> f32 {
    1.0
}

/// The settings that determine descriptors; hashed into database identities, so a
/// database is only ever matched by the pipeline that built it.
#[derive(Debug, Serialize)]
pub struct EncoderSettings<'a> {
    pub model_identity: &'a str,
    pub input_size: [usize; 2],
    pub layers: &'a [LayerSetting],
    pub n: usize,
    pub words: usize,
    pub codebook_identity: &'a str,
}

impl EncoderSettings<'_> {
    /// The settings as JSON, for people reading a database or an output log.
    pub fn json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }

    /// The SHA-256 of [`EncoderSettings::json`].
    pub fn identity(&self) -> String {
        format!("sha256:{:x}", Sha256::digest(self.json().as_bytes()))
    }
}

/// Everything encoders share: the built network and the region settings.
#[derive(Debug)]
pub struct EncoderNetwork {
    pub network: Network,
    pub input: InputSpec,
    pub layers: Vec<LayerSetting>,
    layer_ids: Vec<usize>,
    shapes: Vec<Shape>,
    /// Regions per layer.
    pub n: usize,
    /// Channels of the region layers: the dimension of a regional descriptor.
    pub dim: usize,
    pub model_identity: String,
}

impl EncoderNetwork {
    /// Builds the network for `layers` at `input_size` (the model's own if None).
    pub fn new(
        model: &Model,
        layers: &[LayerSetting],
        n: usize,
        input_size: Option<[usize; 2]>,
    ) -> Result<EncoderNetwork> {
        let mut input = model.spec.input.clone();
        if let Some([h, w]) = input_size {
            input.height = h;
            input.width = w;
        }
        let names: Vec<String> = layers.iter().map(|l| l.name.clone()).collect();
        let network = model.network(input.height, input.width, &names)?;
        Self::from_network(network, input, layers, n, model.identity.clone())
    }

    /// Wraps an already built network (e.g. one with generated weights).
    pub fn from_network(
        network: Network,
        input: InputSpec,
        layers: &[LayerSetting],
        n: usize,
        model_identity: String,
    ) -> Result<EncoderNetwork> {
        let layer_ids = layers.iter().map(|l| network.layer_id(&l.name)).collect::<Result<Vec<_>>>()?;
        let shapes: Vec<Shape> = layer_ids.iter().map(|&id| network.shape_of(id)).collect();
        let dim = shapes[0].c;
        if let Some((l, s)) = layers.iter().zip(&shapes).find(|(_, s)| s.c != dim) {
            return Err(Error::Layers(format!(
                "layer {:?} has {} channels but {:?} has {dim}: the layers of one pipeline must have the same channel count",
                l.name, s.c, layers[0].name
            )));
        }
        for (l, s) in layers.iter().zip(&shapes) {
            // Each pixel of each channel is in one region at most.
            if n > s.len() {
                return Err(Error::Layers(format!(
                    "[regions] n = {n} is more than layer {:?} can hold ({} x {} x {} = {} activations)",
                    l.name,
                    s.c,
                    s.h,
                    s.w,
                    s.len()
                )));
            }
        }
        Ok(EncoderNetwork { network, input, layers: layers.to_vec(), layer_ids, shapes, n, dim, model_identity })
    }

    /// Rows per frame: N per layer.
    pub fn rows(&self) -> usize {
        self.n * self.layers.len()
    }

    /// Value ids of the region layers in the network.
    pub fn layer_ids(&self) -> impl Iterator<Item = usize> + '_ {
        self.layer_ids.iter().copied()
    }

    /// Shape of each region layer.
    pub fn layer_shapes(&self) -> &[Shape] {
        &self.shapes
    }

    /// The CNN stage: preprocesses an RGB8 image, runs the network and copies the
    /// region layers' activations (CHW, concatenated) into `features`.
    pub fn cnn(
        &self,
        ws: &mut Workspace,
        rgb: &[u8],
        width: usize,
        height: usize,
        threads: usize,
        features: &mut Vec<f32>,
    ) {
        rgb_to_tensor_on(rgb, width, height, &self.input, ws.input_mut(), threads);
        self.network.forward(ws, threads);
        features.clear();
        for &id in &self.layer_ids {
            features.extend_from_slice(ws.value(id));
        }
    }

    /// The regions stage: the top N regions of each layer of `features` into
    /// `layers`, their descriptors stacked into `rows` (`rows() x dim`). `ex` holds an
    /// extractor per layer (grown here): on several threads the layers are extracted at
    /// once, each on its own (two layers: 0.6x the stage's time on two threads).
    pub fn regions(
        &self,
        ex: &mut Vec<RegionExtractor>,
        features: &[f32],
        layers: &mut Vec<LayerRegions>,
        rows: &mut Vec<f32>,
    ) {
        let count = self.shapes.len();
        layers.resize_with(count, LayerRegions::default);
        ex.resize_with(count, RegionExtractor::new);
        // Every row is written: resize without clearing.
        rows.resize(self.rows() * self.dim, 0.0);
        let per_layer = self.n * self.dim;
        let one = |(i, ((ex, l), out)): (usize, ((&mut RegionExtractor, &mut LayerRegions), &mut [f32]))| {
            let at: usize = self.shapes[..i].iter().map(Shape::len).sum();
            let shape = self.shapes[i];
            ex.extract(&features[at..at + shape.len()], shape, self.layers[i].scale, self.n, l, out);
        };
        if count > 1 && rayon::current_num_threads() > 1 {
            ex.par_iter_mut()
                .zip(layers.par_iter_mut())
                .zip(rows.par_chunks_exact_mut(per_layer))
                .enumerate()
                .for_each(one);
        } else {
            ex.iter_mut().zip(layers.iter_mut()).zip(rows.chunks_exact_mut(per_layer)).enumerate().for_each(one);
        }
    }

    /// The region layers' activations in `features` (as [`EncoderNetwork::cnn`] fills
    /// it), one `channels x height x width` view per layer.
    pub fn layer_views<'a>(&self, features: &'a [f32]) -> Vec<ndarray::ArrayView3<'a, f32>> {
        let mut at = 0;
        self.shapes
            .iter()
            .filter_map(|s| {
                let v = features.get(at..at + s.len())?;
                at += s.len();
                ndarray::ArrayView3::from_shape((s.c, s.h, s.w), v).ok()
            })
            .collect()
    }

    /// The settings that determine descriptors, for identities.
    pub fn settings<'a>(&'a self, words: usize, codebook_identity: &'a str) -> EncoderSettings<'a> {
        EncoderSettings {
            model_identity: &self.model_identity,
            input_size: [self.input.height, self.input.width],
            layers: &self.layers,
            n: self.n,
            words,
            codebook_identity,
        }
    }
}

/// One thread's encoder: the three stages back to back, for callers that encode a
/// single frame at a time (benchmarks, tests). The streaming pipeline runs the same
/// stage functions on separate workers.
#[derive(Debug)]
pub struct Encoder {
    spec: Arc<EncoderNetwork>,
    ws: Workspace,
    extractors: Vec<RegionExtractor>,
    features: Vec<f32>,
    layers: Vec<LayerRegions>,
    rows: Vec<f32>,
    vlad: VladEncoder,
    threads: usize,
}

impl Encoder {
    pub fn new(spec: Arc<EncoderNetwork>) -> Encoder {
        let ws = spec.network.workspace();
        Encoder {
            spec,
            ws,
            extractors: Vec::new(),
            features: Vec::new(),
            layers: Vec::new(),
            rows: Vec::new(),
            vlad: VladEncoder::new(),
            threads: rayon::current_num_threads(),
        }
    }

    /// Sets how many threads this encoder's CNN may use.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    pub fn spec(&self) -> &EncoderNetwork {
        &self.spec
    }

    /// CNN and regions on an RGB8 image; the stacked regional descriptors are then in
    /// [`Encoder::rows`].
    pub fn regions(&mut self, rgb: &[u8], width: usize, height: usize, times: &mut FrameTimes) {
        let t = Instant::now();
        self.spec.cnn(&mut self.ws, rgb, width, height, self.threads, &mut self.features);
        times.cnn = ms(t);
        let t = Instant::now();
        self.spec.regions(&mut self.extractors, &self.features, &mut self.layers, &mut self.rows);
        times.regions = ms(t);
    }

    /// How many regions the last frame's layers had before selection, all of them
    /// labelled (the reference's statistic; the regions stage labels fewer).
    pub fn all_regions(&mut self) -> usize {
        let mut at = 0;
        let mut scratch = LayerRegions::default();
        let mut descriptors = vec![0.0; self.spec.n * self.spec.dim];
        let mut total = 0;
        if self.extractors.is_empty() {
            self.extractors.push(RegionExtractor::new());
        }
        let ex = &mut self.extractors[0];
        for (shape, l) in self.spec.shapes.iter().zip(&self.spec.layers) {
            let feat = &self.features[at..at + shape.len()];
            at += shape.len();
            ex.extract_all(feat, *shape, l.scale, self.spec.n, &mut scratch, &mut descriptors);
            total += scratch.total;
        }
        total
    }

    /// The stacked regional descriptors of the last frame.
    pub fn rows(&self) -> &[f32] {
        &self.rows
    }

    /// [`Encoder::rows`] as a `rows x dim` matrix view.
    pub fn rows_view(&self) -> ndarray::ArrayView2<'_, f32> {
        let dim = self.spec.dim.max(1);
        ndarray::ArrayView2::from_shape((self.rows.len() / dim, dim), &self.rows).unwrap_or_else(|_| {
            ndarray::ArrayView2::from_shape((0, dim), &[]).expect("an empty view always has a valid shape")
        })
    }

    /// The selected regions of each layer for the last frame.
    pub fn layer_regions(&self) -> &[LayerRegions] {
        &self.layers
    }

    /// Encodes an RGB8 image to its VLAD descriptor in `out` (`codebook.descriptor_len()`).
    pub fn encode(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        codebook: &Codebook,
        out: &mut [f32],
        times: &mut FrameTimes,
    ) {
        self.regions(rgb, width, height, times);
        let t = Instant::now();
        self.vlad.encode(codebook, &self.rows, out);
        times.vlad = ms(t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cnn::zoo;

    #[test]
    fn layers_extracted_at_once_give_what_one_extractor_gives_layer_by_layer() {
        let hn = zoo::hybridnet();
        let net = Network::build(&hn, &mut zoo::RandomWeights::new(&hn, 3), 227, 227, &["conv4".to_string()]).unwrap();
        let layers =
            [LayerSetting { name: "conv3".into(), scale: 1.0 }, LayerSetting { name: "conv4".into(), scale: 1.0 }];
        let spec = EncoderNetwork::from_network(net, hn.input.clone(), &layers, 50, "random".into()).unwrap();
        let rgb: Vec<u8> = (0..64 * 48 * 3).map(|i| ((i * 7919) % 251) as u8).collect();
        let mut ws = spec.network.workspace();
        let mut features = Vec::new();
        spec.cnn(&mut ws, &rgb, 64, 48, 1, &mut features);
        // One extractor, layer after layer.
        let (mut ex, mut expect) = (RegionExtractor::new(), Vec::new());
        let (mut at, mut want) = (0, vec![0.0; spec.rows() * spec.dim]);
        for (i, (shape, out)) in spec.shapes.iter().zip(want.chunks_exact_mut(spec.n * spec.dim)).enumerate() {
            let mut l = LayerRegions::default();
            ex.extract(&features[at..at + shape.len()], *shape, layers[i].scale, spec.n, &mut l, out);
            at += shape.len();
            expect.push(l);
        }
        assert!(expect.iter().all(|l| l.total > 0), "no regions to compare");
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let (mut exs, mut got, mut rows) = (Vec::new(), Vec::new(), Vec::new());
            pool.install(|| spec.regions(&mut exs, &features, &mut got, &mut rows));
            assert_eq!(rows, want, "{threads} threads");
            assert_eq!(format!("{got:?}"), format!("{expect:?}"), "{threads} threads");
        }
    }
}
