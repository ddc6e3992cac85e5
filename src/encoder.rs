//! The encoder: CNN, regions and VLAD for one frame, with the per-stage times the
//! paper reports (M_f, M_e, M_v). One encoder per worker thread; its buffers are
//! reused frame after frame.

use std::sync::Arc;
use std::time::Instant;

use crate::cnn::preprocess::rgb_to_tensor;
use crate::cnn::spec::InputSpec;
use crate::cnn::{Model, Network, Shape, Workspace};
use crate::config::{EncoderSettings, LayerSetting};
use crate::error::{Error, Result};
use crate::regions::{LayerRegions, RegionExtractor};
use crate::vlad::{Codebook, VladEncoder};

/// Everything encoders share: the built network and the region settings.
#[derive(Debug)]
pub struct EncoderSpec {
    pub network: Network,
    pub input: InputSpec,
    pub layers: Vec<LayerSetting>,
    layer_ids: Vec<usize>,
    /// Regions per layer.
    pub n: usize,
    /// Channels of the region layers: the dimension of a regional descriptor.
    pub dim: usize,
    pub model_identity: String,
}

impl EncoderSpec {
    /// Builds the network for `layers` at `input_size` (the model's own if None).
    pub fn new(
        model: &Model,
        layers: &[LayerSetting],
        n: usize,
        input_size: Option<[usize; 2]>,
    ) -> Result<EncoderSpec> {
        let mut input = model.spec.input.clone();
        if let Some([h, w]) = input_size {
            input.height = h;
            input.width = w;
        }
        let names: Vec<String> = layers.iter().map(|l| l.name.clone()).collect();
        let network = model.network(input.height, input.width, &names)?;
        let layer_ids = names.iter().map(|n| network.layer_id(n)).collect::<Result<Vec<_>>>()?;
        let shapes: Vec<Shape> = layer_ids.iter().map(|&id| network.shape_of(id)).collect();
        let dim = shapes[0].c;
        if let Some((l, s)) = layers.iter().zip(&shapes).find(|(_, s)| s.c != dim) {
            return Err(Error::Invalid(format!(
                "layer {:?} has {} channels but {:?} has {dim}: the layers of one pipeline must have the same channel count",
                l.name, s.c, layers[0].name
            )));
        }
        Ok(EncoderSpec {
            network,
            input,
            layers: layers.to_vec(),
            layer_ids,
            n,
            dim,
            model_identity: model.identity.clone(),
        })
    }

    /// Rows per frame: N per layer.
    pub fn rows(&self) -> usize {
        self.n * self.layers.len()
    }

    /// Shape of each region layer.
    pub fn layer_shapes(&self) -> Vec<Shape> {
        self.layer_ids.iter().map(|&id| self.network.shape_of(id)).collect()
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

/// Milliseconds spent in each stage for one frame.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct StageTimes {
    pub decode: f64,
    pub cnn: f64,
    pub regions: f64,
    pub vlad: f64,
}

/// One worker's encoder.
#[derive(Debug)]
pub struct Encoder {
    spec: Arc<EncoderSpec>,
    ws: Workspace,
    extractor: RegionExtractor,
    layers: Vec<LayerRegions>,
    rows: Vec<f32>,
    vlad: VladEncoder,
    threads: usize,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl Encoder {
    pub fn new(spec: Arc<EncoderSpec>) -> Encoder {
        let ws = spec.network.workspace();
        let layers = vec![LayerRegions::default(); spec.layers.len()];
        Encoder {
            spec,
            ws,
            extractor: RegionExtractor::new(),
            layers,
            rows: Vec::new(),
            vlad: VladEncoder::new(),
            threads: rayon::current_num_threads(),
        }
    }

    /// Sets how many threads this encoder's CNN may use (fewer when several encoders
    /// run side by side).
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    pub fn spec(&self) -> &EncoderSpec {
        &self.spec
    }

    /// Runs CNN and regions on an RGB8 image; the stacked regional descriptors
    /// (`rows() x dim`) are then in [`Encoder::rows`].
    pub fn regions(&mut self, rgb: &[u8], width: usize, height: usize, times: &mut StageTimes) {
        let t = Instant::now();
        rgb_to_tensor(rgb, width, height, &self.spec.input, self.ws.input_mut());
        self.spec.network.forward(&mut self.ws, self.threads);
        times.cnn = ms(t);

        let t = Instant::now();
        let spec = &self.spec;
        self.rows.clear();
        for (i, (&id, l)) in spec.layer_ids.iter().zip(&spec.layers).enumerate() {
            let shape = spec.network.shape_of(id);
            self.extractor.extract(self.ws.value(id), shape, l.scale, spec.n, &mut self.layers[i]);
            self.rows.extend_from_slice(&self.layers[i].descriptors);
        }
        times.regions = ms(t);
    }

    /// The stacked regional descriptors of the last frame.
    pub fn rows(&self) -> &[f32] {
        &self.rows
    }

    /// The selected regions of each layer for the last frame.
    pub fn layer_regions(&self) -> &[LayerRegions] {
        &self.layers
    }

    /// The activations of region layer `i` for the last frame (CHW).
    pub fn activations(&self, i: usize) -> &[f32] {
        self.ws.value(self.spec.layer_ids[i])
    }

    /// Encodes an RGB8 image to its VLAD descriptor in `out` (`codebook.descriptor_len()`).
    pub fn encode(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        codebook: &Codebook,
        out: &mut [f32],
        times: &mut StageTimes,
    ) {
        self.regions(rgb, width, height, times);
        let t = Instant::now();
        self.vlad.encode(codebook, &self.rows, out);
        times.vlad = ms(t);
    }
}
