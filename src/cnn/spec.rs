//! The declarative description of a network: what a model file stores beside its
//! weights, and what a Caffe prototxt is translated into.

use serde::{Deserialize, Serialize};

/// A whole network: its input convention and its layers in topological order.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NetworkSpec {
    pub name: String,
    pub input: InputSpec,
    pub layers: Vec<LayerSpec>,
}

/// How an RGB image in 0..255 becomes the network's input tensor:
/// `x[c] = (pixel[order[c]] - mean[c]) / std[c]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    pub height: usize,
    pub width: usize,
    pub channel_order: ChannelOrder,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// Channel order of the input tensor.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ChannelOrder {
    Rgb,
    Bgr,
}

/// One layer: a name (the weights' prefix), the names of its inputs, and its operation.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LayerSpec {
    pub name: String,
    pub inputs: Vec<String>,
    #[serde(flatten)]
    pub op: Op,
}

/// Element-wise activation.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    #[default]
    None,
    Relu,
    Relu6,
}

/// Convolution padding: TensorFlow's "same" (resolved for the input size, possibly
/// asymmetric) or explicit `[top, left, bottom, right]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum Padding {
    Named(String),
    Explicit([usize; 4]),
}

impl Default for Padding {
    fn default() -> Self {
        Padding::Explicit([0; 4])
    }
}

/// Batch norm after a convolution, folded into its weights at load time.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BatchNorm {
    pub eps: f32,
}

fn one_one() -> [usize; 2] {
    [1, 1]
}
fn one() -> usize {
    1
}
fn yes() -> bool {
    true
}

/// The operations the engine runs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Op {
    /// `y = act(bn(W * x + b))`, with groups (depthwise when groups == channels).
    Conv {
        out_channels: usize,
        kernel: [usize; 2],
        #[serde(default = "one_one")]
        stride: [usize; 2],
        #[serde(default)]
        padding: Padding,
        #[serde(default = "one")]
        groups: usize,
        #[serde(default)]
        bias: bool,
        #[serde(default)]
        batch_norm: Option<BatchNorm>,
        #[serde(default)]
        activation: Activation,
    },
    /// Max pooling; `ceil_mode` is Caffe's output-size rounding.
    MaxPool {
        kernel: [usize; 2],
        stride: [usize; 2],
        #[serde(default)]
        padding: [usize; 2],
        #[serde(default = "yes")]
        ceil_mode: bool,
    },
    /// Average pooling, dividing by the window clipped to the padded input (Caffe).
    AvgPool {
        kernel: [usize; 2],
        stride: [usize; 2],
        #[serde(default)]
        padding: [usize; 2],
        #[serde(default = "yes")]
        ceil_mode: bool,
    },
    /// Caffe LRN across channels: `y = x / (k + alpha/n * sum(x^2 over n channels))^beta`.
    Lrn {
        local_size: usize,
        alpha: f32,
        beta: f32,
        #[serde(default = "one_f32")]
        k: f32,
    },
    /// A standalone activation (Caffe's in-place ReLU layers).
    Activation { activation: Activation },
    /// Element-wise sum of the inputs (residual connections).
    Add,
    /// Concatenation along channels.
    Concat,
}

fn one_f32() -> f32 {
    1.0
}

impl LayerSpec {
    /// A short human name for the operation.
    pub fn kind(&self) -> &'static str {
        match &self.op {
            Op::Conv { groups, out_channels, .. } if *groups > 1 && groups == out_channels => "depthwise conv",
            Op::Conv { .. } => "conv",
            Op::MaxPool { .. } => "max pool",
            Op::AvgPool { .. } => "avg pool",
            Op::Lrn { .. } => "lrn",
            Op::Activation { .. } => "activation",
            Op::Add => "add",
            Op::Concat => "concat",
        }
    }
}
