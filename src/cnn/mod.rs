//! The CNN stage: a small inference engine for the convolutional trunks CAMAL uses.
//!
//! A [`Network`] is built from a [`NetworkSpec`] plus weights, for one input size and
//! cut after the deepest layer a pipeline reads. [`Network::forward`] runs it into a
//! [`Workspace`] that holds every intermediate buffer, so after the first frame a
//! forward pass allocates nothing; values that no later layer reads hand their
//! buffers on, so a pass works in a few buffers that stay in cache.

pub mod caffe;
mod conv;
mod depthwise;
// The kernels are public only for the numerics tests and benchmarks.
#[doc(hidden)]
pub mod direct;
mod fused;
pub mod model;
#[doc(hidden)]
pub mod ops;
mod pointwise;
pub mod preprocess;
pub mod spec;
pub mod zoo;

use std::collections::HashMap;

pub use conv::Shape;
pub use model::Model;
pub use spec::{Activation, NetworkSpec};

use crate::error::{Error, Result};
use ops::{Conv, Lrn, Pool};
use spec::{Op, Padding};

/// Where a value comes from: the network input, or a node's output.
type ValueId = usize;

#[derive(Debug, Clone)]
enum Kernel {
    Conv(Conv),
    MaxPool(Pool),
    AvgPool(Pool),
    Lrn(Lrn),
    Act(Activation),
    Add,
    Concat,
}

#[derive(Debug, Clone)]
struct Node {
    name: String,
    kind: &'static str,
    inputs: Vec<ValueId>,
    kernel: Kernel,
    shape: Shape,
    fused: Fused,
    layout: Layout,
}

/// How a node's input and output are laid out: CHW, or blocked (`[block][position][8]`)
/// where two layers that alone exchange a value both run blocked ([`pointwise`]).
#[derive(Debug, Clone, Default)]
struct Layout {
    /// This node writes its value blocked.
    output: bool,
    /// This node reads its input blocked.
    input: bool,
    /// A pointwise node that reads blocked: its weights packed for that.
    pointwise: Option<Box<pointwise::Blocked>>,
}

/// Two layers run as one, where the first one's value is read by the second alone: a
/// pointwise expansion and its depthwise convolution ([`fused`]), a blocked projection
/// and the residual sum after it ([`pointwise`]). The first one's value is never
/// written.
#[derive(Debug, Clone)]
enum Fused {
    No,
    /// This node's work is done by the next one; its value is not computed.
    IntoNext,
    /// This depthwise node also computes the expansion (the node before it), with its
    /// weights packed for the fused kernel.
    WithExpansion(Box<fused::Expansion>),
    /// This residual sum also computes the projection before it (which reads blocked,
    /// its weights packed here), adding its other input, `residual`, as each chunk of
    /// the projection is written.
    WithProjection {
        projection: Box<pointwise::Blocked>,
        residual: ValueId,
    },
}

/// Weights for a layer, looked up by the checkpoint's names (`NAME.weight`, `NAME.bias`,
/// `NAME.bn.weight`, ...).
pub trait WeightSource {
    /// Returns the named tensor's shape and data, or None when absent.
    fn get(&mut self, name: &str) -> Option<(Vec<usize>, Vec<f32>)>;
}

/// A network ready to run at one input size.
#[derive(Debug, Clone)]
pub struct Network {
    name: String,
    input: Shape,
    nodes: Vec<Node>,
    by_name: HashMap<String, ValueId>,
    scratch: usize,
    /// Which workspace buffer holds each value (`NONE`: a fused expansion's, never
    /// written), and each buffer's floats. See [`assign_buffers`].
    slots: Vec<usize>,
    buffers: Vec<usize>,
}

/// The slot of a value that has no buffer.
const NONE: usize = usize::MAX;

/// What one layer of a built network is, for `camal model inspect` style listings.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LayerInfo {
    pub name: String,
    pub kind: &'static str,
    pub shape: Shape,
    pub params: usize,
    pub flops: u64,
    /// The layer that computes this one inside its own pass (this layer's value is then
    /// not kept): a pointwise expansion fused into the depthwise layer after it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fused_into: Option<String>,
    /// Which kernel runs a convolution (see [`ops::Conv::kernel`]), for profiles.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kernel: Option<&'static str>,
}

/// TensorFlow "same" padding for one dimension: `[before, after]`.
fn same_padding(n: usize, k: usize, s: usize) -> [usize; 2] {
    let out = n.div_ceil(s);
    let total = ((out - 1) * s + k).saturating_sub(n);
    [total / 2, total - total / 2]
}

impl Network {
    /// Builds the layers of `spec` needed to compute `outputs` (all layers when empty),
    /// for an input of `height` x `width`, folding batch norm into the convolutions.
    pub fn build(
        spec: &NetworkSpec,
        weights: &mut dyn WeightSource,
        height: usize,
        width: usize,
        outputs: &[String],
    ) -> Result<Network> {
        let mut index: HashMap<&str, usize> = HashMap::new();
        for (i, l) in spec.layers.iter().enumerate() {
            index.insert(l.name.as_str(), i);
        }
        // Keep only the ancestors of the requested outputs.
        let mut needed = vec![outputs.is_empty(); spec.layers.len()];
        let mut stack = Vec::new();
        for o in outputs {
            let i = *index.get(o.as_str()).ok_or_else(|| Error::UnknownLayer {
                name: o.clone(),
                known: spec.layers.iter().map(|l| l.name.as_str()).collect::<Vec<_>>().join(", "),
            })?;
            stack.push(i);
        }
        while let Some(i) = stack.pop() {
            if needed[i] {
                continue;
            }
            needed[i] = true;
            for inp in &spec.layers[i].inputs {
                if let Some(&j) = index.get(inp.as_str()) {
                    stack.push(j);
                }
            }
        }

        let input = Shape { c: 3, h: height, w: width };
        let mut shapes: Vec<Shape> = vec![input];
        let mut by_name = HashMap::new();
        by_name.insert("input".to_string(), 0);
        let mut nodes = Vec::new();
        let mut scratch = 0;
        for (i, l) in spec.layers.iter().enumerate() {
            if !needed[i] {
                continue;
            }
            let bad = |reason: String| Error::Layer { layer: l.name.clone(), reason };
            let mut inputs = Vec::new();
            for name in &l.inputs {
                let id = *by_name.get(name).ok_or_else(|| bad(format!("input {name:?} is not an earlier layer")))?;
                inputs.push(id);
            }
            if inputs.is_empty() {
                return Err(bad("has no inputs".into()));
            }
            let x = shapes[inputs[0]];
            let (kernel, shape) = match &l.op {
                Op::Conv { out_channels, kernel, stride, padding, groups, bias, batch_norm, activation } => {
                    let conv = build_conv(
                        &l.name,
                        x,
                        *out_channels,
                        *kernel,
                        *stride,
                        padding,
                        *groups,
                        *bias,
                        *batch_norm,
                        *activation,
                        weights,
                    )
                    .map_err(bad)?;
                    scratch = scratch.max(conv.scratch_len(x));
                    let s = conv.out_shape(x);
                    (Kernel::Conv(conv), s)
                }
                Op::MaxPool { kernel, stride, padding, ceil_mode }
                | Op::AvgPool { kernel, stride, padding, ceil_mode } => {
                    let p = Pool {
                        kh: kernel[0],
                        kw: kernel[1],
                        sh: stride[0].max(1),
                        sw: stride[1].max(1),
                        ph: padding[0],
                        pw: padding[1],
                        ceil: *ceil_mode,
                    };
                    if p.kh > x.h + 2 * p.ph || p.kw > x.w + 2 * p.pw {
                        return Err(bad(format!("pooling window {}x{} larger than its input {x}", p.kh, p.kw)));
                    }
                    let s = p.out_shape(x);
                    scratch = scratch.max(p.max_scratch(x));
                    let k = if matches!(l.op, Op::MaxPool { .. }) { Kernel::MaxPool(p) } else { Kernel::AvgPool(p) };
                    (k, s)
                }
                Op::Lrn { local_size, alpha, beta, k } => {
                    (Kernel::Lrn(Lrn { size: (*local_size).max(1), alpha: *alpha, beta: *beta, k: *k }), x)
                }
                Op::Activation { activation } => (Kernel::Act(*activation), x),
                Op::Add => {
                    for &id in &inputs[1..] {
                        if shapes[id] != x {
                            return Err(bad(format!("adds {} to {x}", shapes[id])));
                        }
                    }
                    (Kernel::Add, x)
                }
                Op::Concat => {
                    let mut s = x;
                    for &id in &inputs[1..] {
                        let t = shapes[id];
                        if (t.h, t.w) != (x.h, x.w) {
                            return Err(bad(format!("concatenates {t} with {x}")));
                        }
                        s.c += t.c;
                    }
                    (Kernel::Concat, s)
                }
            };
            if shape.is_empty() {
                return Err(bad(format!("output is empty for input {x}")));
            }
            shapes.push(shape);
            by_name.insert(l.name.clone(), shapes.len() - 1);
            nodes.push(Node {
                name: l.name.clone(),
                kind: l.kind(),
                inputs,
                kernel,
                shape,
                fused: Fused::No,
                layout: Layout::default(),
            });
        }
        // Fuse each pointwise expansion into the depthwise convolution right after it,
        // where nothing else reads the expansion and it was not asked for. With no
        // outputs named, every value is kept.
        let mut readers = vec![0usize; nodes.len() + 1];
        for n in &nodes {
            for &i in &n.inputs {
                readers[i] += 1;
            }
        }
        let wanted: Vec<ValueId> = outputs.iter().filter_map(|o| by_name.get(o).copied()).collect();
        for j in 1..nodes.len() {
            let (e, value) = (j - 1, j);
            let free = !outputs.is_empty() && readers[value] == 1 && !wanted.contains(&value);
            if !free || !matches!(nodes[e].fused, Fused::No) || nodes[j].inputs != [value] {
                continue;
            }
            let (Kernel::Conv(pw), Kernel::Conv(dw)) = (&nodes[e].kernel, &nodes[j].kernel) else { continue };
            if !dw.is_depthwise() {
                continue;
            }
            if let Some(expansion) = fused::Expansion::new(pw) {
                scratch = scratch.max(fused::scratch_len(&expansion, dw, nodes[e].shape));
                nodes[e].fused = Fused::IntoNext;
                nodes[j].fused = Fused::WithExpansion(Box::new(expansion));
            }
        }
        // Hand values over blocked where the layer writing one and the one layer reading
        // it both run blocked and neither value was asked for: a stem or depthwise layer
        // into a depthwise layer or a projection. The transposes to CHW and back go.
        for j in 0..nodes.len() {
            let value = j + 1;
            let free = !outputs.is_empty() && readers[value] == 1 && !wanted.contains(&value);
            if !free || !fused::available() || nodes[j].shape.c % depthwise::LANES != 0 {
                continue;
            }
            let writes = match (&nodes[j].fused, &nodes[j].kernel) {
                (Fused::WithExpansion(_), _) => true,
                (Fused::No, Kernel::Conv(c)) => c.is_depthwise() || c.direct.is_some(),
                _ => false,
            };
            let Some(r) = nodes.iter().position(|n| n.inputs.contains(&value)) else { continue };
            let Kernel::Conv(c) = &nodes[r].kernel else { continue };
            if !writes || nodes[r].inputs != [value] || !matches!(nodes[r].fused, Fused::No) {
                continue;
            }
            let pointwise = if c.is_depthwise() {
                None
            } else if let Some(p) = pointwise::Blocked::new(c) {
                scratch = scratch.max(p.scratch_len());
                Some(Box::new(p))
            } else {
                continue;
            };
            nodes[j].layout.output = true;
            nodes[r].layout.input = true;
            nodes[r].layout.pointwise = pointwise;
        }
        // Fuse each residual sum into the blocked projection right before it, where the
        // sum alone reads the projection and it was not asked for: the sum is added
        // while the projection's chunk is in cache, instead of in a pass of its own over
        // three planes. (a + b is b + a in floating point: the same sums.)
        for j in 1..nodes.len() {
            let (q, value) = (j - 1, j);
            let free = readers[value] == 1 && !wanted.contains(&value);
            let adds = matches!(nodes[j].kernel, Kernel::Add) && nodes[j].inputs.len() == 2;
            let Some(&residual) = nodes[j].inputs.iter().find(|&&v| v != value) else { continue };
            if !free || !adds || !nodes[j].inputs.contains(&value) {
                continue;
            }
            let Some(projection) = nodes[q].layout.pointwise.take() else { continue };
            nodes[q].fused = Fused::IntoNext;
            nodes[j].fused = Fused::WithProjection { projection, residual };
        }
        let (slots, buffers) = assign_buffers(input, &nodes, (!outputs.is_empty()).then_some(&wanted));
        Ok(Network { name: spec.name.clone(), input, nodes, by_name, scratch, slots, buffers })
    }

    /// The network's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The input shape (3 x H x W).
    pub fn input_shape(&self) -> Shape {
        self.input
    }

    /// The value id of a named layer's output.
    pub fn layer_id(&self, name: &str) -> Result<usize> {
        self.by_name.get(name).copied().ok_or_else(|| Error::UnknownLayer {
            name: name.to_string(),
            known: self.nodes.iter().map(|n| n.name.as_str()).collect::<Vec<_>>().join(", "),
        })
    }

    /// The output shape of a value.
    pub fn shape_of(&self, id: usize) -> Shape {
        if id == 0 {
            self.input
        } else {
            self.nodes[id - 1].shape
        }
    }

    /// Per-layer shapes, parameter counts and FLOPs (2 per multiply-accumulate).
    pub fn layers(&self) -> Vec<LayerInfo> {
        self.nodes
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let x = self.shape_of(n.inputs[0]);
                let (params, flops) = match &n.kernel {
                    Kernel::Conv(c) => (c.weight.len() + c.bias.len(), 2 * c.macs(x)),
                    _ => (0, n.shape.len() as u64),
                };
                let fused_into = matches!(n.fused, Fused::IntoNext).then(|| self.nodes[i + 1].name.clone());
                let kernel = match (&n.fused, &n.kernel) {
                    (Fused::IntoNext, _) => None,
                    (Fused::WithExpansion(_), _) => Some("expansion + depthwise, fused"),
                    (Fused::WithProjection { .. }, _) => Some("projection + residual sum, fused"),
                    (Fused::No, Kernel::Conv(_)) if n.layout.pointwise.is_some() => Some("pointwise, blocked input"),
                    (Fused::No, Kernel::Conv(c)) => Some(c.kernel()),
                    _ => None,
                };
                LayerInfo { name: n.name.clone(), kind: n.kind, shape: n.shape, params, flops, fused_into, kernel }
            })
            .collect()
    }

    /// Total FLOPs of one forward pass.
    pub fn flops(&self) -> u64 {
        self.layers().iter().map(|l| l.flops).sum()
    }

    /// A workspace sized for this network.
    pub fn workspace(&self) -> Workspace {
        let lens = (0..self.slots.len()).map(|id| self.shape_of(id).len()).collect();
        Workspace {
            buffers: self.buffers.iter().map(|&n| vec![0.0; n]).collect(),
            slots: self.slots.clone(),
            lens,
            col: vec![0.0; self.scratch],
        }
    }

    /// Runs the network on the input already written to `ws.input_mut()`, using up to
    /// `threads` threads inside each convolution.
    pub fn forward(&self, ws: &mut Workspace, threads: usize) {
        let layers = |ws: &mut Workspace| {
            for i in 0..self.nodes.len() {
                self.forward_layer(ws, i, threads);
            }
        };
        if threads > 1 && rayon::current_thread_index().is_none() {
            // From outside the thread pool (a pipeline's CNN stage, a benchmark), every
            // parallel loop would be handed to the pool and waited for, layer after
            // layer; run the whole pass on a pool thread instead, whose loops share
            // their work with the other pool threads directly (4-6% faster at two
            // threads).
            rayon::scope(|_| layers(ws));
        } else {
            layers(ws);
        }
    }

    /// Runs only layer `i` (its inputs must be computed): for profiling.
    pub fn forward_layer(&self, ws: &mut Workspace, i: usize, threads: usize) {
        let node = &self.nodes[i];
        match (&node.fused, &node.kernel) {
            (Fused::IntoNext, _) => return,
            (Fused::WithExpansion(expansion), Kernel::Conv(dw)) => {
                let e = &self.nodes[i - 1];
                let (mut out, mut col) = (ws.take(i + 1), std::mem::take(&mut ws.col));
                let x = ws.value(e.inputs[0]);
                let o = &mut out[..node.shape.len()];
                let blocked = node.layout.output;
                fused::forward(expansion, dw, x, self.shape_of(e.inputs[0]), o, &mut col, threads, blocked);
                ws.put(i + 1, out);
                ws.col = col;
                return;
            }
            (Fused::WithProjection { projection, residual }, _) => {
                let q = &self.nodes[i - 1];
                let (mut out, mut col) = (ws.take(i + 1), std::mem::take(&mut ws.col));
                let o = &mut out[..node.shape.len()];
                let (x, xs) = (ws.value(q.inputs[0]), self.shape_of(q.inputs[0]));
                pointwise::forward(projection, x, xs, o, &mut col, threads, Some(ws.value(*residual)));
                ws.put(i + 1, out);
                ws.col = col;
                return;
            }
            _ => {}
        }
        // The output's buffer is taken out while the layer runs: no input shares it
        // (`assign_buffers`), and nothing is allocated.
        let (mut buf, mut col) = (ws.take(i + 1), std::mem::take(&mut ws.col));
        {
            let before = &*ws;
            let out = &mut buf[..node.shape.len()];
            let x = before.value(node.inputs[0]);
            let xs = self.shape_of(node.inputs[0]);
            match &node.kernel {
                Kernel::Conv(c) => match &node.layout.pointwise {
                    Some(p) => pointwise::forward(p, x, xs, out, &mut col, threads, None),
                    None => {
                        let layout = depthwise::BlockedIo { input: node.layout.input, output: node.layout.output };
                        c.forward_in(x, xs, out, &mut col, threads, layout)
                    }
                },
                Kernel::MaxPool(p) => p.max(x, xs, out, &mut col, threads),
                Kernel::AvgPool(p) => p.avg(x, xs, out, threads),
                Kernel::Lrn(l) => l.forward(x, xs, out, threads),
                Kernel::Act(a) => {
                    out.copy_from_slice(x);
                    ops::apply(out, 0.0, *a);
                }
                Kernel::Add => {
                    out.copy_from_slice(x);
                    for &id in &node.inputs[1..] {
                        out.iter_mut().zip(before.value(id)).for_each(|(o, v)| *o += v);
                    }
                }
                Kernel::Concat => {
                    let mut at = 0;
                    for &id in &node.inputs {
                        let v = before.value(id);
                        out[at..at + v.len()].copy_from_slice(v);
                        at += v.len();
                    }
                }
            }
        }
        ws.put(i + 1, buf);
        ws.col = col;
    }
}

#[allow(clippy::too_many_arguments)]
fn build_conv(
    name: &str,
    x: Shape,
    out_c: usize,
    kernel: [usize; 2],
    stride: [usize; 2],
    padding: &Padding,
    groups: usize,
    bias: bool,
    batch_norm: Option<spec::BatchNorm>,
    act: Activation,
    weights: &mut dyn WeightSource,
) -> std::result::Result<Conv, String> {
    let [kh, kw] = kernel;
    let [sh, sw] = [stride[0].max(1), stride[1].max(1)];
    if groups == 0 || x.c % groups != 0 || out_c % groups != 0 {
        return Err(format!("{} input and {out_c} output channels do not split into {groups} groups", x.c));
    }
    let pad = match padding {
        Padding::Explicit(p) => *p,
        Padding::Named(s) if s == "same" => {
            let [t, b] = same_padding(x.h, kh, sh);
            let [l, r] = same_padding(x.w, kw, sw);
            [t, l, b, r]
        }
        Padding::Named(s) => return Err(format!("unknown padding {s:?} (use \"same\" or [top, left, bottom, right])")),
    };
    if x.h + pad[0] + pad[2] < kh || x.w + pad[1] + pad[3] < kw {
        return Err(format!("kernel {kh}x{kw} larger than its padded input {x}"));
    }
    let expect = vec![out_c, x.c / groups, kh, kw];
    let (shape, mut weight) =
        weights.get(&format!("{name}.weight")).ok_or_else(|| format!("missing weights {name}.weight"))?;
    if shape != expect {
        return Err(format!("{name}.weight has shape {shape:?}, the network needs {expect:?}"));
    }
    let mut b = vec![0.0f32; out_c];
    if bias {
        let (shape, data) =
            weights.get(&format!("{name}.bias")).ok_or_else(|| format!("missing weights {name}.bias"))?;
        if shape != [out_c] {
            return Err(format!("{name}.bias has shape {shape:?}, the network needs [{out_c}]"));
        }
        b = data;
    }
    if let Some(bn) = batch_norm {
        let mut get = |suffix: &str| -> std::result::Result<Vec<f32>, String> {
            let key = format!("{name}.bn.{suffix}");
            let (shape, data) = weights.get(&key).ok_or_else(|| format!("missing weights {key}"))?;
            if shape != [out_c] {
                return Err(format!("{key} has shape {shape:?}, the network needs [{out_c}]"));
            }
            Ok(data)
        };
        let (gamma, beta, mean, var) = (get("weight")?, get("bias")?, get("running_mean")?, get("running_var")?);
        // bn(Wx + b) = g * (Wx + b - m) / sqrt(v + eps) + beta
        let per = weight.len() / out_c;
        for o in 0..out_c {
            let s = gamma[o] / (var[o] + bn.eps).sqrt();
            weight[o * per..(o + 1) * per].iter_mut().for_each(|w| *w *= s);
            b[o] = (b[o] - mean[o]) * s + beta[o];
        }
    }
    let mut conv =
        Conv { in_c: x.c, out_c, kh, kw, sh, sw, pad, groups, weight, bias: b, act, taps: Vec::new(), direct: None };
    if conv.is_depthwise() {
        conv.taps = depthwise::pack_taps(&conv);
    } else {
        conv.direct = direct::prepare(&conv, x).map(Box::new);
    }
    Ok(conv)
}

/// Every buffer one forward pass writes: the input, the layers' outputs, the im2col
/// scratch. One per worker thread; reused frame after frame.
#[derive(Debug, Clone)]
pub struct Workspace {
    buffers: Vec<Vec<f32>>,
    /// Each value's buffer ([`NONE`]: none) and floats.
    slots: Vec<usize>,
    lens: Vec<usize>,
    col: Vec<f32>,
}

impl Workspace {
    /// The input tensor (3 x H x W) to fill before [`Network::forward`].
    pub fn input_mut(&mut self) -> &mut [f32] {
        let n = self.lens[0];
        &mut self.buffers[self.slots[0]][..n]
    }

    /// A value computed by the last forward pass (id from [`Network::layer_id`]): one
    /// of the outputs the network was built for (every value when it was built for
    /// none). Other values share buffers and are overwritten by later layers; a fused
    /// expansion's is empty.
    pub fn value(&self, id: usize) -> &[f32] {
        match self.slots[id] {
            NONE => &[],
            b => &self.buffers[b][..self.lens[id]],
        }
    }

    /// Value `id`'s buffer, taken out while its layer writes it.
    fn take(&mut self, id: usize) -> Vec<f32> {
        match self.slots[id] {
            NONE => Vec::new(),
            b => std::mem::take(&mut self.buffers[b]),
        }
    }

    fn put(&mut self, id: usize, buf: Vec<f32>) {
        if self.slots[id] != NONE {
            self.buffers[self.slots[id]] = buf;
        }
    }
}

/// Which buffer holds each value, and the buffers' sizes. With `kept` outputs, a
/// buffer is reused once the last layer reading its value has run, so a forward pass
/// writes a few buffers again and again, which stay in cache, instead of fresh memory
/// for every layer: EfficientNet-Lite0 to b10.dw holds 4.3 MB instead of 13 MB, and
/// runs 1.07-1.18x faster (median passes, one process, 1 or 2 threads, 1 or 2
/// workers). With none (every value kept) each value has its own. The input keeps its
/// own buffer; a layer's output never shares a buffer with its inputs.
fn assign_buffers(input: Shape, nodes: &[Node], kept: Option<&Vec<ValueId>>) -> (Vec<usize>, Vec<usize>) {
    let n = nodes.len() + 1;
    // The last node that reads each value (a fused node also reads the inputs of the
    // node it runs).
    let mut last = vec![0usize; n];
    for (i, node) in nodes.iter().enumerate() {
        let fused_inputs = match node.fused {
            Fused::WithExpansion(_) | Fused::WithProjection { .. } => nodes[i - 1].inputs.as_slice(),
            _ => &[],
        };
        for &v in node.inputs.iter().chain(fused_inputs) {
            last[v] = last[v].max(i);
        }
    }
    let mut slots = vec![NONE; n];
    let mut buffers = vec![input.len()];
    slots[0] = 0;
    let mut free: Vec<usize> = Vec::new();
    let mut released = vec![false; n];
    for (i, node) in nodes.iter().enumerate() {
        if let Some(kept) = kept {
            for v in 1..=i {
                if slots[v] != NONE && !released[v] && last[v] < i && !kept.contains(&v) {
                    released[v] = true;
                    free.push(slots[v]);
                }
            }
        }
        if matches!(node.fused, Fused::IntoNext) {
            continue;
        }
        let need = node.shape.len();
        // The smallest free buffer that holds it, else the largest (grown).
        let pick = free
            .iter()
            .enumerate()
            .filter(|(_, &b)| buffers[b] >= need)
            .min_by_key(|(_, &b)| buffers[b])
            .or_else(|| free.iter().enumerate().max_by_key(|(_, &b)| buffers[b]))
            .map(|(at, _)| at);
        slots[i + 1] = match pick {
            Some(at) => {
                let b = free.swap_remove(at);
                buffers[b] = buffers[b].max(need);
                b
            }
            None => {
                buffers.push(need);
                buffers.len() - 1
            }
        };
    }
    (slots, buffers)
}
