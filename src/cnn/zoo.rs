//! Network definitions built in code, for benchmarks and tests that must run without
//! model files: the CaffeNet trunk of HybridNet / AMOSNet / AlexNet-Places365 (as in
//! their `deploy.prototxt`, to conv4), with seeded random weights.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};

use super::spec::{Activation, ChannelOrder, InputSpec, LayerSpec, NetworkSpec, Op, Padding};
use super::WeightSource;

fn conv(name: &str, input: &str, out: usize, k: usize, s: usize, p: usize, groups: usize) -> LayerSpec {
    LayerSpec {
        name: name.into(),
        inputs: vec![input.into()],
        op: Op::Conv {
            out_channels: out,
            kernel: [k, k],
            stride: [s, s],
            padding: Padding::Explicit([p; 4]),
            groups,
            bias: true,
            batch_norm: None,
            activation: Activation::Relu,
        },
    }
}

fn pool(name: &str, input: &str) -> LayerSpec {
    LayerSpec {
        name: name.into(),
        inputs: vec![input.into()],
        op: Op::MaxPool { kernel: [3, 3], stride: [2, 2], padding: [0, 0], ceil_mode: true },
    }
}

fn lrn(name: &str, input: &str) -> LayerSpec {
    LayerSpec {
        name: name.into(),
        inputs: vec![input.into()],
        op: Op::Lrn { local_size: 5, alpha: 1e-4, beta: 0.75, k: 1.0 },
    }
}

/// HybridNet's architecture to conv4 (conv3 and conv4 are 384 x 13 x 13 at 227 x 227),
/// with HybridNet's per-channel mean (B, G, R).
pub fn hybridnet() -> NetworkSpec {
    NetworkSpec {
        name: "hybridnet-architecture".into(),
        input: InputSpec {
            height: 227,
            width: 227,
            channel_order: ChannelOrder::Bgr,
            mean: [121.5, 122.4, 121.3],
            std: [1.0; 3],
        },
        layers: vec![
            conv("conv1", "input", 96, 11, 4, 0, 1),
            pool("pool1", "conv1"),
            lrn("norm1", "pool1"),
            conv("conv2", "norm1", 256, 5, 1, 2, 2),
            pool("pool2", "conv2"),
            lrn("norm2", "pool2"),
            conv("conv3", "norm2", 384, 3, 1, 1, 1),
            conv("conv4", "conv3", 384, 3, 1, 1, 2),
        ],
    }
}

/// Seeded random weights for a spec's convolutions: He-style scale, so activations
/// stay in the several-units range Caffe models have, plus small positive biases.
pub struct RandomWeights {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl RandomWeights {
    pub fn new(spec: &NetworkSpec, seed: u64) -> RandomWeights {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut tensors = HashMap::new();
        let mut channels: HashMap<String, usize> = HashMap::new();
        channels.insert("input".into(), 3);
        for l in &spec.layers {
            let c_in = l.inputs.iter().map(|i| channels.get(i).copied().unwrap_or(0)).sum::<usize>();
            let c_first = channels.get(&l.inputs[0]).copied().unwrap_or(0);
            let out = match &l.op {
                Op::Conv { out_channels, kernel, groups, .. } => {
                    let fan_in = c_first / groups * kernel[0] * kernel[1];
                    let scale = (2.0 / fan_in as f32).sqrt() * 1.7;
                    let n = out_channels * fan_in;
                    let w: Vec<f32> = (0..n).map(|_| rng.random_range(-scale..scale)).collect();
                    tensors.insert(
                        format!("{}.weight", l.name),
                        (vec![*out_channels, c_first / groups, kernel[0], kernel[1]], w),
                    );
                    let b: Vec<f32> = (0..*out_channels).map(|_| rng.random_range(0.0..0.5)).collect();
                    tensors.insert(format!("{}.bias", l.name), (vec![*out_channels], b));
                    *out_channels
                }
                Op::Concat => c_in,
                _ => c_first,
            };
            channels.insert(l.name.clone(), out);
        }
        RandomWeights { tensors }
    }
}

impl RandomWeights {
    /// A camal model file holding `spec` and these weights, so other tools (the peer
    /// benchmark) can run the very network `camal bench` times.
    pub(crate) fn model_file(&self, spec: &NetworkSpec, provenance: &str) -> crate::tensorfile::TensorFile {
        let mut f = crate::tensorfile::TensorFile::default();
        for (name, (shape, data)) in &self.tensors {
            f.tensors.insert(name.clone(), crate::tensorfile::Tensor::F32 { shape: shape.clone(), data: data.clone() });
        }
        f.metadata.insert("camal.format".into(), "1".into());
        f.metadata.insert("camal.network".into(), serde_json::to_string(spec).expect("a spec serialises"));
        f.metadata.insert("camal.provenance".into(), provenance.into());
        f
    }
}

/// The seed `camal bench` gives [`RandomWeights`] for the HybridNet architecture.
pub const BENCH_SEED: u64 = 1;

impl WeightSource for RandomWeights {
    fn get(&mut self, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
        self.tensors.get(name).cloned()
    }
}
