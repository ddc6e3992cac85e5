//! The prototxt translated into a [`NetworkSpec`]. Layers are named by the Caffe blobs
//! they write, so that a pipeline names what a Caffe user knows; what camal does not
//! compute is recorded with its reason instead of failing the whole model, because a
//! pipeline reads only the convolutional trunk.

use std::collections::HashMap;
use std::path::Path;

use super::proto::{self, Message};
use crate::cnn::spec::{Activation, ChannelOrder, InputSpec, LayerSpec, NetworkSpec, Op, Padding};
use crate::error::{Error, Result};

/// A convolution's weights as the prototxt implies them.
#[derive(Debug, Clone)]
pub(super) struct ConvWeights {
    /// The Caffe layer name: weights are stored under it.
    pub(super) layer: String,
    /// `[out, in / groups, kh, kw]`.
    pub(super) shape: [usize; 4],
    pub(super) bias: bool,
}

/// A blob camal does not compute, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct NotComputed {
    /// The blob (what a pipeline would name).
    pub name: String,
    /// The Caffe layer that writes it, and its type.
    pub layer: String,
    pub kind: String,
    /// A sentence: "Caffe layer \"fc6\" (InnerProduct) is fully connected; ...", or
    /// "it depends on \"fc6\": ..." for what is computed from such a blob.
    pub reason: String,
}

/// A prototxt translated into camal's network description.
#[derive(Debug, Clone)]
pub struct CaffeNet {
    pub spec: NetworkSpec,
    /// By camal layer name.
    pub(super) convs: HashMap<String, ConvWeights>,
    /// In prototxt order, one per blob.
    pub not_computed: Vec<NotComputed>,
    /// The Caffe type of each camal layer, for listings.
    pub kinds: HashMap<String, String>,
}

impl CaffeNet {
    /// Reads and translates a prototxt file.
    pub fn load(path: &Path) -> Result<(CaffeNet, Vec<u8>)> {
        let bytes = std::fs::read(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::Missing {
                path: path.to_path_buf(),
                what: format!(
                    "Caffe network definition (prototxt) not found{}",
                    if path.is_relative() { " (relative paths start at the [model] dir or --model-dir)" } else { "" }
                ),
            },
            _ => Error::io(path, e),
        })?;
        let text = String::from_utf8_lossy(&bytes);
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("caffe");
        let net = Self::parse(&text, stem).map_err(|reason| Error::Model { path: path.to_path_buf(), reason })?;
        Ok((net, bytes))
    }

    /// Translates prototxt text; `fallback_name` names a network without `name:`.
    pub fn parse(text: &str, fallback_name: &str) -> std::result::Result<CaffeNet, String> {
        let root = proto::parse_text(text)?;
        Translator::default().run(&root, fallback_name)
    }

    /// Why `name` is not computed, when it is not.
    pub fn why_not(&self, name: &str) -> Option<String> {
        let nc = self.not_computed.iter().find(|n| n.name == name)?;
        Some(format!("layer {name:?} is not computed by camal: {}", nc.reason))
    }
}

/// Where a blob's current value comes from during translation.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Src {
    Input,
    Node(usize),
    /// Index into `not_computed`.
    Missing(usize),
}

#[derive(Debug)]
struct Draft {
    blob: String,
    layer: String,
    kind: String,
    inputs: Vec<Src>,
    op: Op,
    channels: usize,
    consumers: usize,
    conv: Option<ConvWeights>,
}

#[derive(Default)]
struct Translator {
    blobs: HashMap<String, Src>,
    nodes: Vec<Draft>,
    missing: Vec<NotComputed>,
    /// (blob, writer) in order: which writer of a blob is the last.
    writes: Vec<(String, Src)>,
    input: Option<(String, [usize; 2])>,
}

/// Caffe's V1 layer type enum (caffe.proto `V1LayerParameter.LayerType`) as the current
/// type strings.
const V1_TYPES: &[(&str, i64, &str)] = &[
    ("CONCAT", 3, "Concat"),
    ("CONVOLUTION", 4, "Convolution"),
    ("DATA", 5, "Data"),
    ("DROPOUT", 6, "Dropout"),
    ("ELTWISE", 25, "Eltwise"),
    ("FLATTEN", 8, "Flatten"),
    ("IMAGE_DATA", 12, "ImageData"),
    ("INNER_PRODUCT", 14, "InnerProduct"),
    ("LRN", 15, "LRN"),
    ("MEMORY_DATA", 29, "MemoryData"),
    ("POOLING", 17, "Pooling"),
    ("RELU", 18, "ReLU"),
    ("SIGMOID", 19, "Sigmoid"),
    ("SILENCE", 36, "Silence"),
    ("SOFTMAX", 20, "Softmax"),
    ("SOFTMAX_LOSS", 21, "SoftmaxWithLoss"),
    ("SPLIT", 22, "Split"),
    ("TANH", 23, "TanH"),
    ("ACCURACY", 1, "Accuracy"),
    ("DECONVOLUTION", 39, "Deconvolution"),
    ("HDF5_DATA", 9, "HDF5Data"),
    ("WINDOW_DATA", 24, "WindowData"),
    ("DUMMY_DATA", 32, "DummyData"),
];

fn v1_type(word: &str) -> String {
    let num = word.parse::<i64>().ok();
    V1_TYPES
        .iter()
        .find(|(n, v, _)| *n == word || Some(*v) == num)
        .map(|t| t.2.to_string())
        .unwrap_or_else(|| word.to_string())
}

/// Whether a layer runs in the TEST phase (deploy): `include`/`exclude` rules.
fn in_test_phase(layer: &Message) -> std::result::Result<bool, String> {
    let is_test = |m: &Message| -> std::result::Result<Option<bool>, String> {
        Ok(m.enumeration("phase")?.map(|p| p == "TEST" || p == "1"))
    };
    let includes: Vec<&Message> = layer.messages("include").collect();
    if !includes.is_empty() {
        for r in includes {
            if is_test(r)?.unwrap_or(true) {
                return Ok(true);
            }
        }
        return Ok(false);
    }
    for r in layer.messages("exclude") {
        if is_test(r)? == Some(true) {
            return Ok(false);
        }
    }
    Ok(true)
}

/// `[h, w]` from `NAME_h`/`NAME_w`, else a repeated or single `NAME`, else `default`.
fn pair(p: &Message, name: &str, default: Option<usize>) -> std::result::Result<Option<[usize; 2]>, Unsupported> {
    let h = p.uint(&format!("{name}_h"))?;
    let w = p.uint(&format!("{name}_w"))?;
    match (h, w, default) {
        (None, None, _) => {}
        (Some(h), Some(w), _) => return Ok(Some([h as usize, w as usize])),
        (h, w, Some(d)) => return Ok(Some([h.map_or(d, |v| v as usize), w.map_or(d, |v| v as usize)])),
        _ => return Err(Unsupported::Bad(format!("give both {name}_h and {name}_w"))),
    }
    let v = p.uints(name)?;
    match v.as_slice() {
        [] => Ok(default.map(|d| [d, d])),
        [k] => Ok(Some([*k as usize, *k as usize])),
        [a, b] => Ok(Some([*a as usize, *b as usize])),
        _ => Err(Unsupported::No(format!("has {} values of {name}: only 2-D layers are supported", v.len()))),
    }
}

/// Why a layer cannot be translated: malformed (an error), or valid Caffe camal does not run.
enum Unsupported {
    Bad(String),
    No(String),
}

impl From<String> for Unsupported {
    fn from(s: String) -> Self {
        Unsupported::Bad(s)
    }
}

impl Translator {
    fn run(mut self, root: &Message, fallback_name: &str) -> std::result::Result<CaffeNet, String> {
        let name = root.string("name")?.filter(|s| !s.is_empty()).unwrap_or_else(|| fallback_name.to_string());
        // Old-style inputs: `input: "data"` with `input_shape { dim: .. }` or 4 `input_dim`s each.
        let inputs = root.strings("input")?;
        let shapes: Vec<&Message> = root.messages("input_shape").collect();
        let dims = root.ints("input_dim")?;
        for (i, blob) in inputs.iter().enumerate() {
            let d = match shapes.get(i) {
                Some(s) => s.ints("dim")?,
                None => dims.get(4 * i..4 * i + 4).map(<[i64]>::to_vec).unwrap_or_default(),
            };
            self.add_input(blob, &d)?;
        }
        let v2: Vec<&Message> = root.messages("layer").collect();
        let v1: Vec<&Message> = root.messages("layers").collect();
        if !v2.is_empty() && !v1.is_empty() {
            return Err("has both `layer` and legacy `layers` entries; use one form".into());
        }
        let legacy = !v1.is_empty();
        for (i, layer) in v2.into_iter().chain(v1).enumerate() {
            if !in_test_phase(layer)? {
                continue;
            }
            let lname = layer.string("name")?.unwrap_or_else(|| format!("layer{i}"));
            let kind = if legacy {
                v1_type(&layer.enumeration("type")?.unwrap_or_default())
            } else {
                layer.string("type")?.unwrap_or_default()
            };
            if kind.is_empty() {
                return Err(format!("layer {lname:?} has no type"));
            }
            self.layer(layer, &lname, &kind).map_err(|e| format!("layer {lname:?} ({kind}): {e}"))?;
        }
        let (input_blob, [height, width]) = self
            .input
            .clone()
            .ok_or("declares no input: expected `input:` with `input_dim:` or `input_shape`, or an Input layer")?;
        let _ = input_blob;
        // Names: a blob's last writer is called by the blob's name; earlier writers (the
        // value before an in-place layer camal could not fuse) `BLOB@LAYER`.
        let mut last: HashMap<&str, Src> = HashMap::new();
        for (b, s) in &self.writes {
            last.insert(b.as_str(), *s);
        }
        let names: Vec<String> = self
            .nodes
            .iter()
            .enumerate()
            .map(|(i, d)| {
                if last.get(d.blob.as_str()) == Some(&Src::Node(i)) && d.blob != "input" {
                    d.blob.clone()
                } else {
                    format!("{}@{}", d.blob, d.layer)
                }
            })
            .collect();
        let src_name = |s: &Src| match s {
            Src::Input => "input".to_string(),
            Src::Node(j) => names[*j].clone(),
            Src::Missing(_) => unreachable!("nodes never read missing blobs"),
        };
        let mut layers = Vec::new();
        let mut convs = HashMap::new();
        let mut kinds = HashMap::new();
        for (i, d) in self.nodes.iter().enumerate() {
            layers.push(LayerSpec {
                name: names[i].clone(),
                inputs: d.inputs.iter().map(src_name).collect(),
                op: d.op.clone(),
            });
            if let Some(c) = &d.conv {
                convs.insert(names[i].clone(), c.clone());
            }
            kinds.insert(names[i].clone(), d.kind.clone());
        }
        // A blob camal does compute may also have a later missing writer: then the name
        // is the missing value (handled by `last`), and the node is `BLOB@LAYER`.
        let mut seen = std::collections::HashSet::new();
        let not_computed: Vec<NotComputed> = self
            .missing
            .into_iter()
            .filter(|n| !matches!(last.get(n.name.as_str()), Some(Src::Node(_))))
            .filter(|n| seen.insert(n.name.clone()))
            .collect();
        let spec = NetworkSpec {
            name,
            input: InputSpec { height, width, channel_order: ChannelOrder::Bgr, mean: [0.0; 3], std: [1.0; 3] },
            layers,
        };
        Ok(CaffeNet { spec, convs, not_computed, kinds })
    }

    fn add_input(&mut self, blob: &str, dims: &[i64]) -> std::result::Result<(), String> {
        if let Some((other, _)) = &self.input {
            return Err(format!("has more than one input ({other:?}, {blob:?}); camal feeds one image"));
        }
        let d: Vec<usize> = dims.iter().map(|&v| v.max(0) as usize).collect();
        let (c, h, w) = match d.as_slice() {
            [_, c, h, w] | [c, h, w] => (*c, *h, *w),
            _ => return Err(format!("input {blob:?} has shape {dims:?}; expected [N, 3, H, W]")),
        };
        if c != 3 || h == 0 || w == 0 {
            return Err(format!(
                "input {blob:?} has shape {dims:?}; camal feeds a 3-channel (BGR) image: [N, 3, H, W]"
            ));
        }
        self.input = Some((blob.to_string(), [h, w]));
        self.blobs.insert(blob.to_string(), Src::Input);
        self.writes.push((blob.to_string(), Src::Input));
        Ok(())
    }

    fn channels(&self, s: Src) -> usize {
        match s {
            Src::Input => 3,
            Src::Node(i) => self.nodes[i].channels,
            Src::Missing(_) => 0,
        }
    }

    fn layer(&mut self, layer: &Message, lname: &str, kind: &str) -> std::result::Result<(), String> {
        let bottoms = layer.strings("bottom")?;
        let tops = layer.strings("top")?;
        let mut srcs = Vec::new();
        for b in &bottoms {
            let s = *self.blobs.get(b).ok_or_else(|| format!("bottom {b:?} is not the top of an earlier layer"))?;
            srcs.push(s);
        }
        // Anything computed from a missing blob is missing too.
        if let Some(root) = srcs.iter().find_map(|s| if let Src::Missing(r) = s { Some(*r) } else { None }) {
            let r = &self.missing[root];
            let reason = if r.reason.starts_with("it depends on") {
                r.reason.clone()
            } else {
                format!("it depends on {:?}: {}", r.name, r.reason)
            };
            for t in &tops {
                self.mark_missing(t, lname, kind, reason.clone());
            }
            return Ok(());
        }
        match self.translate(layer, lname, kind, &bottoms, &tops, &srcs) {
            Ok(()) => Ok(()),
            Err(Unsupported::Bad(e)) => Err(e),
            Err(Unsupported::No(reason)) => {
                let reason = format!("Caffe layer {lname:?} ({kind}) {reason}");
                for t in &tops {
                    self.mark_missing(t, lname, kind, reason.clone());
                }
                Ok(())
            }
        }
    }

    fn mark_missing(&mut self, blob: &str, layer: &str, kind: &str, reason: String) {
        let i = self.missing.len();
        self.missing.push(NotComputed {
            name: blob.to_string(),
            layer: layer.to_string(),
            kind: kind.to_string(),
            reason,
        });
        self.blobs.insert(blob.to_string(), Src::Missing(i));
        self.writes.push((blob.to_string(), Src::Missing(i)));
    }

    /// Adds a node writing `top`; its channel count follows from the op and inputs.
    fn push(&mut self, top: &str, lname: &str, kind: &str, inputs: Vec<Src>, op: Op, conv: Option<ConvWeights>) {
        let channels = match &op {
            Op::Conv { out_channels, .. } => *out_channels,
            Op::Concat => inputs.iter().map(|&s| self.channels(s)).sum(),
            _ => inputs.first().map_or(0, |&s| self.channels(s)),
        };
        for s in &inputs {
            if let Src::Node(j) = s {
                self.nodes[*j].consumers += 1;
            }
        }
        let i = self.nodes.len();
        self.nodes.push(Draft {
            blob: top.to_string(),
            layer: lname.to_string(),
            kind: kind.to_string(),
            inputs,
            op,
            channels,
            consumers: 0,
            conv,
        });
        self.blobs.insert(top.to_string(), Src::Node(i));
        self.writes.push((top.to_string(), Src::Node(i)));
    }

    #[allow(clippy::too_many_arguments)]
    fn translate(
        &mut self,
        layer: &Message,
        lname: &str,
        kind: &str,
        bottoms: &[String],
        tops: &[String],
        srcs: &[Src],
    ) -> std::result::Result<(), Unsupported> {
        let one_to_one = || -> std::result::Result<(Src, String), Unsupported> {
            match (srcs, tops) {
                ([s], [t]) => Ok((*s, t.clone())),
                _ => Err(Unsupported::Bad(format!(
                    "expected one bottom and one top, found {} and {}",
                    bottoms.len(),
                    tops.len()
                ))),
            }
        };
        match kind {
            "Input" => {
                let param = layer.message("input_param");
                let shapes: Vec<Vec<i64>> =
                    param.messages("shape").map(|s| s.ints("dim")).collect::<std::result::Result<_, _>>()?;
                for (i, t) in tops.iter().enumerate() {
                    let d = shapes.get(i).or(shapes.first()).cloned().unwrap_or_default();
                    self.add_input(t, &d)?;
                }
            }
            "Convolution" => {
                let (src, top) = one_to_one()?;
                let p = layer.message("convolution_param");
                let out =
                    p.uint("num_output")?.ok_or_else(|| "convolution_param has no num_output".to_string())? as usize;
                let kernel = pair(&p, "kernel", None)?
                    .or(pair(&p, "kernel_size", None)?)
                    .ok_or_else(|| "convolution_param has no kernel_size".to_string())?;
                let pad = pair(&p, "pad", Some(0))?.unwrap_or([0, 0]);
                let stride = pair(&p, "stride", Some(1))?.unwrap_or([1, 1]);
                if p.uints("dilation")?.iter().any(|&d| d != 1) {
                    return Err(Unsupported::No("uses dilation, which camal's convolution does not support".into()));
                }
                if p.int("axis")?.is_some_and(|a| a != 1) {
                    return Err(Unsupported::No("convolves over an axis other than channels".into()));
                }
                let groups = p.uint("group")?.unwrap_or(1) as usize;
                let bias = p.boolean("bias_term")?.unwrap_or(true);
                let in_c = self.channels(src);
                if out == 0 || kernel.contains(&0) || stride.contains(&0) {
                    return Err(Unsupported::Bad("num_output, kernel_size and stride must be at least 1".into()));
                }
                if groups == 0 || in_c % groups != 0 || out % groups != 0 {
                    return Err(Unsupported::Bad(format!(
                        "{in_c} input and {out} output channels do not split into {groups} groups"
                    )));
                }
                let op = Op::Conv {
                    out_channels: out,
                    kernel,
                    stride,
                    padding: Padding::Explicit([pad[0], pad[1], pad[0], pad[1]]),
                    groups,
                    bias,
                    batch_norm: None,
                    activation: Activation::None,
                };
                let conv =
                    ConvWeights { layer: lname.to_string(), shape: [out, in_c / groups, kernel[0], kernel[1]], bias };
                self.push(&top, lname, kind, vec![src], op, Some(conv));
            }
            "ReLU" => {
                let (src, top) = one_to_one()?;
                let slope = layer.message("relu_param").float("negative_slope")?.unwrap_or(0.0);
                if slope != 0.0 {
                    return Err(Unsupported::No(format!(
                        "is a leaky ReLU (negative_slope {slope}), which camal does not run"
                    )));
                }
                // In place on a convolution nothing else has read yet: fuse.
                if let Src::Node(i) = src {
                    let d = &mut self.nodes[i];
                    if bottoms[0] == top && d.blob == top && d.consumers == 0 {
                        if let Op::Conv { activation, .. } = &mut d.op {
                            if *activation == Activation::None {
                                *activation = Activation::Relu;
                                return Ok(());
                            }
                        }
                    }
                }
                self.push(&top, lname, kind, vec![src], Op::Activation { activation: Activation::Relu }, None);
            }
            "Pooling" => {
                let (src, top) = one_to_one()?;
                let p = layer.message("pooling_param");
                if p.boolean("global_pooling")? == Some(true) {
                    return Err(Unsupported::No("is a global pooling, which camal does not run".into()));
                }
                let kernel = pair(&p, "kernel", None)?
                    .or(pair(&p, "kernel_size", None)?)
                    .ok_or_else(|| "pooling_param has no kernel_size".to_string())?;
                let pad = pair(&p, "pad", Some(0))?.unwrap_or([0, 0]);
                let stride = pair(&p, "stride", Some(1))?.unwrap_or([1, 1]);
                if kernel.contains(&0) || stride.contains(&0) {
                    return Err(Unsupported::Bad("kernel_size and stride must be at least 1".into()));
                }
                let ceil_mode = match p.enumeration("round_mode")?.as_deref() {
                    None | Some("CEIL") | Some("0") => true,
                    Some("FLOOR") | Some("1") => false,
                    Some(m) => return Err(Unsupported::Bad(format!("unknown round_mode {m}"))),
                };
                let op = match p.enumeration("pool")?.as_deref() {
                    None | Some("MAX") | Some("0") => Op::MaxPool { kernel, stride, padding: pad, ceil_mode },
                    Some("AVE") | Some("1") => Op::AvgPool { kernel, stride, padding: pad, ceil_mode },
                    Some(m) => return Err(Unsupported::No(format!("pools by {m}, which camal does not run"))),
                };
                self.push(&top, lname, kind, vec![src], op, None);
            }
            "LRN" => {
                let (src, top) = one_to_one()?;
                let p = layer.message("lrn_param");
                match p.enumeration("norm_region")?.as_deref() {
                    None | Some("ACROSS_CHANNELS") | Some("0") => {}
                    Some(r) => return Err(Unsupported::No(format!("normalises {r}; camal runs ACROSS_CHANNELS only"))),
                }
                let op = Op::Lrn {
                    local_size: p.uint("local_size")?.unwrap_or(5) as usize,
                    alpha: p.float("alpha")?.unwrap_or(1.0) as f32,
                    beta: p.float("beta")?.unwrap_or(0.75) as f32,
                    k: p.float("k")?.unwrap_or(1.0) as f32,
                };
                self.push(&top, lname, kind, vec![src], op, None);
            }
            "Concat" => {
                let p = layer.message("concat_param");
                let axis = p.int("axis")?.or(p.int("concat_dim")?).unwrap_or(1);
                if axis != 1 && axis != -3 {
                    return Err(Unsupported::No(format!(
                        "concatenates along axis {axis}; camal concatenates channels (axis 1)"
                    )));
                }
                let [top] = tops else {
                    return Err(Unsupported::Bad(format!("expected one top, found {}", tops.len())));
                };
                if srcs.is_empty() {
                    return Err(Unsupported::Bad("has no bottoms".into()));
                }
                self.push(top, lname, kind, srcs.to_vec(), Op::Concat, None);
            }
            "Eltwise" => {
                let p = layer.message("eltwise_param");
                match p.enumeration("operation")?.as_deref() {
                    None | Some("SUM") | Some("1") => {}
                    Some(o) => return Err(Unsupported::No(format!("combines by {o}; camal runs SUM only"))),
                }
                if p.floats("coeff")?.iter().any(|&c| c != 1.0) {
                    return Err(Unsupported::No("weights its sum (coeff); camal runs a plain SUM".into()));
                }
                let [top] = tops else {
                    return Err(Unsupported::Bad(format!("expected one top, found {}", tops.len())));
                };
                if srcs.is_empty() {
                    return Err(Unsupported::Bad("has no bottoms".into()));
                }
                self.push(top, lname, kind, srcs.to_vec(), Op::Add, None);
            }
            // Identity at inference: the tops are the bottom.
            "Dropout" | "Split" => {
                let [src] = srcs else {
                    return Err(Unsupported::Bad(format!("expected one bottom, found {}", srcs.len())));
                };
                for t in tops {
                    self.blobs.insert(t.clone(), *src);
                    self.writes.push((t.clone(), *src));
                }
            }
            "Silence" => {}
            "InnerProduct" => {
                return Err(Unsupported::No(
                    "is fully connected; camal computes the convolutional trunk only (regions need spatial maps)"
                        .into(),
                ))
            }
            "Softmax" | "SoftmaxWithLoss" | "Accuracy" => {
                return Err(Unsupported::No(
                    "is a classifier output; camal computes the convolutional trunk only".into(),
                ))
            }
            "Data" | "ImageData" | "MemoryData" | "HDF5Data" | "WindowData" | "DummyData" => {
                return Err(Unsupported::No("reads training data; use the model's deploy.prototxt".into()))
            }
            other => return Err(Unsupported::No(format!("has type {other:?}, which camal does not support"))),
        }
        Ok(())
    }
}
