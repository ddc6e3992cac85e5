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

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use prost::bytes::Bytes;
use prost::Message as _;
use serde::Deserialize;
use sha2::{Digest, Sha256};

use super::caffe_proto::{self as proto, BlobProto, Message};
use super::spec::{Activation, ChannelOrder, InputSpec, LayerSpec, NetworkSpec, Op, Padding};
use super::{Network, WeightSource};
use crate::error::{Error, Result};

/// Where the Caffe weights come from, for the message shown when they are missing.
pub const WEIGHTS_HELP: &str = "Caffe weights are not bundled with camal. HybridNet and AMOSNet \
(HybridNet.caffemodel, AMOSNet.caffemodel) come from the pretrained-model downloads of the VPR-Bench \
repository (github.com/MubarizZaffar/VPR-Bench); AlexNet-Places365 (alexnet_places365.caffemodel) from \
the MIT Places365 release (github.com/CSAILVision/places365). Put the file in the model folder, or point \
[model] dir or --model-dir at the folder that holds it";

/// The per-channel mean subtracted from the input: a mean file or the values themselves.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum Mean {
    /// `[c0, c1, c2]` in the network's channel order (B, G, R for Caffe models), 0..255.
    Values([f32; 3]),
    /// A `.npy` (3 x H x W, or 3 values) or `.binaryproto` (a BlobProto) file.
    File(PathBuf),
}

/// The files of one Caffe model. Relative paths are relative to the directory given to
/// [`CaffeModel::open`].
#[derive(Debug, Clone, PartialEq)]
pub struct CaffeFiles {
    pub prototxt: PathBuf,
    /// None: the architecture only, with zero weights (`camal model inspect`).
    pub weights: Option<PathBuf>,
    /// None: no mean subtraction.
    pub mean: Option<Mean>,
}

impl std::fmt::Display for CaffeFiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.prototxt.display())?;
        if let Some(w) = &self.weights {
            write!(f, " + {}", w.display())?;
        }
        Ok(())
    }
}

impl CaffeFiles {
    /// The files of the model a command-line path names: a `.prototxt`, a `.caffemodel`
    /// or a folder; the others are looked for beside it (`deploy.prototxt` or the only
    /// `.prototxt`, the only `.caffemodel`, the only `.npy` / `.binaryproto`).
    pub fn discover(path: &Path) -> Result<CaffeFiles> {
        Self::find(path, None)
    }

    /// [`CaffeFiles::discover`], with the prototxt given when `prototxt` is.
    fn find(path: &Path, prototxt: Option<&Path>) -> Result<CaffeFiles> {
        let dir =
            if path.is_dir() { path.to_path_buf() } else { path.parent().unwrap_or(Path::new(".")).to_path_buf() };
        let dir = if dir.as_os_str().is_empty() { PathBuf::from(".") } else { dir };
        let list = |exts: &[&str]| -> Vec<PathBuf> {
            let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
                .map(|rd| {
                    rd.filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.is_file() && exts.iter().any(|x| has_ext(p, x)))
                        .collect()
                })
                .unwrap_or_default();
            v.sort();
            v
        };
        let several = |what: &str, v: &[PathBuf]| {
            let names: Vec<String> = v.iter().map(|p| p.display().to_string()).collect();
            Error::Invalid(format!(
                "{}: several {what} files ({}); name the one you mean (a pipeline's [model] section, or `camal model inspect WEIGHTS --prototxt PROTOTXT`)",
                dir.display(),
                names.join(", ")
            ))
        };
        let prototxt = if let Some(p) = prototxt {
            p.to_path_buf()
        } else if has_ext(path, "prototxt") {
            path.to_path_buf()
        } else if dir.join("deploy.prototxt").is_file() {
            dir.join("deploy.prototxt")
        } else {
            match list(&["prototxt"]).as_slice() {
                [p] => p.clone(),
                [] => {
                    return Err(Error::Invalid(format!(
                        "{}: no .prototxt (the Caffe network definition) in this folder",
                        dir.display()
                    )))
                }
                v => return Err(several(".prototxt", v)),
            }
        };
        let weights = if has_ext(path, "caffemodel") {
            Some(path.to_path_buf())
        } else {
            match list(&["caffemodel"]).as_slice() {
                [] => None,
                [p] => Some(p.clone()),
                v => return Err(several(".caffemodel", v)),
            }
        };
        let mean = match list(&["npy", "binaryproto"]).as_slice() {
            [] => None,
            [p] => Some(Mean::File(p.clone())),
            v => return Err(several("mean (.npy, .binaryproto)", v)),
        };
        Ok(CaffeFiles { prototxt, weights, mean })
    }
}

/// Whether `p` ends in `.ext` (any case).
pub fn has_ext(p: &Path, ext: &str) -> bool {
    p.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case(ext))
}

/// The files `camal model inspect MODEL [--prototxt P]` names, when they are a Caffe
/// model; None for the embedded model and camal model files.
pub fn inspect_files(model: &str, prototxt: Option<&Path>) -> Result<Option<CaffeFiles>> {
    let p = Path::new(model);
    let caffe_path = has_ext(p, "prototxt") || has_ext(p, "caffemodel") || (model != "default" && p.is_dir());
    match (caffe_path, prototxt) {
        (false, None) => Ok(None),
        (false, Some(proto)) if model == "default" => Ok(Some(CaffeFiles::discover(proto)?)),
        (false, Some(_)) => Err(Error::Invalid(format!(
            "--prototxt goes with a .caffemodel; {model:?} is not one (a camal model file holds its own network)"
        ))),
        (true, None) => Ok(Some(CaffeFiles::discover(p)?)),
        (true, Some(proto)) => Ok(Some(CaffeFiles::find(p, Some(proto))?)),
    }
}

/// A convolution's weights as the prototxt implies them.
#[derive(Debug, Clone)]
struct ConvWeights {
    /// The Caffe layer name: weights are stored under it.
    layer: String,
    /// `[out, in / groups, kh, kw]`.
    shape: [usize; 4],
    bias: bool,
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
    convs: HashMap<String, ConvWeights>,
    /// In prototxt order, one per blob.
    pub not_computed: Vec<NotComputed>,
    /// The Caffe type of each camal layer, for listings.
    pub kinds: HashMap<String, String>,
}

impl CaffeNet {
    /// Reads and translates a prototxt file.
    pub fn load(path: &Path) -> Result<(CaffeNet, Vec<u8>)> {
        let bytes = std::fs::read(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::Invalid(format!(
                "{}: Caffe network definition (prototxt) not found{}",
                path.display(),
                if path.is_relative() { " (relative paths start at the [model] dir or --model-dir)" } else { "" }
            )),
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

/// One layer's encoded parameters in a caffemodel.
#[derive(Clone)]
struct EncodedLayer {
    legacy: bool,
    bytes: Bytes,
}

/// The weights of a caffemodel: the encoded layers camal may need (the convolutions),
/// decoded on demand.
#[derive(Clone)]
struct CaffeWeights {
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
    fn load(path: &Path, net: &CaffeNet, hash: &mut Sha256) -> Result<CaffeWeights> {
        let bytes = std::fs::read(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => {
                Error::Invalid(format!("{}: Caffe weights (.caffemodel) not found. {WEIGHTS_HELP}", path.display()))
            }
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

fn hash_part(hash: &mut Sha256, bytes: &[u8]) {
    hash.update((bytes.len() as u64).to_le_bytes());
    hash.update(bytes);
}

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
                return Err(Error::Invalid(format!("{}: {why}", self.prototxt.display())));
            }
        }
        let mut src = Source { model: self, cached: None, error: None };
        let built = Network::build(spec, &mut src, height, width, outputs);
        if let Some(e) = src.error {
            return Err(e);
        }
        built.map_err(|e| match e {
            Error::Invalid(reason) => Error::Model { path: self.prototxt.clone(), reason },
            e => e,
        })
    }

    /// A convolution's weight and bias, checked against the prototxt.
    fn conv(&self, name: &str) -> Result<Decoded> {
        let c = self.net.convs.get(name).ok_or_else(|| Error::Invalid(format!("no convolution {name:?}")))?;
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
struct Source<'a> {
    model: &'a CaffeModel,
    /// The last convolution decoded: its name, weight shape, weight and bias.
    cached: Option<(String, Decoded)>,
    error: Option<Error>,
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

/// The per-channel mean of a mean file, in file (channel) order: `.npy` or `.binaryproto`.
pub fn load_mean(path: &Path) -> Result<[f32; 3]> {
    let bytes = std::fs::read(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Error::Invalid(format!("{}: mean file not found", path.display())),
        _ => Error::io(path, e),
    })?;
    let bad = |reason: String| Error::Invalid(format!("{}: not a usable mean file: {reason}", path.display()));
    if bytes.starts_with(b"\x93NUMPY") || has_ext(path, "npy") {
        npy_mean(&bytes).map_err(bad)
    } else if has_ext(path, "binaryproto") || has_ext(path, "pb") {
        let blob = BlobProto::decode(bytes.as_slice()).map_err(|e| bad(format!("not a Caffe BlobProto: {e}")))?;
        let (dims, data) = blob.values().map_err(bad)?;
        channel_means(&dims, false, data.len(), |i| data[i] as f64).map_err(bad)
    } else {
        Err(bad("expected a .npy or .binaryproto file".into()))
    }
}

/// Means per channel of a (3,), (3, H, W) or (H, W, 3) array (leading 1s dropped).
fn channel_means(
    dims: &[usize],
    fortran: bool,
    count: usize,
    value: impl Fn(usize) -> f64,
) -> std::result::Result<[f32; 3], String> {
    let d: Vec<usize> = dims.iter().copied().skip_while(|&x| x == 1).collect();
    if d.iter().product::<usize>() != count || count == 0 {
        return Err(format!("shape {dims:?} does not match its {count} values"));
    }
    let chan: Box<dyn Fn(usize) -> usize> = match (d.as_slice(), fortran) {
        ([3], _) => Box::new(|i| i),
        (&[3, h, w], false) => Box::new(move |i| i / (h * w)),
        ([3, _, _], true) => Box::new(|i| i % 3),
        ([_, _, 3], false) => Box::new(|i| i % 3),
        (&[h, w, 3], true) => Box::new(move |i| i / (h * w)),
        _ => return Err(format!("shape {dims:?}: expected 3 channels, as (3,), (3, H, W) or (H, W, 3)")),
    };
    let mut sum = [0f64; 3];
    for i in 0..count {
        sum[chan(i)] += value(i);
    }
    let per = (count / 3) as f64;
    Ok([(sum[0] / per) as f32, (sum[1] / per) as f32, (sum[2] / per) as f32])
}

/// The channel means of a `.npy` array (float32/64 or uint8, either byte order).
fn npy_mean(b: &[u8]) -> std::result::Result<[f32; 3], String> {
    if b.len() < 10 || !b.starts_with(b"\x93NUMPY") {
        return Err("not a .npy file (no \\x93NUMPY magic)".into());
    }
    let (len, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 if b.len() >= 12 => (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12),
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = b.get(start..start + len).ok_or("truncated .npy header")?;
    let header = String::from_utf8_lossy(header);
    let descr = npy_key(&header, "descr").ok_or("no 'descr' in the .npy header")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let fortran = npy_key(&header, "fortran_order").is_some_and(|v| v.trim() == "True");
    let shape = npy_key(&header, "shape").ok_or("no 'shape' in the .npy header")?;
    let dims: Vec<usize> = shape
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape {shape}")))
        .collect::<std::result::Result<_, _>>()?;
    let data = &b[start + len..];
    let count: usize = dims.iter().product();
    let (big, kind) = match descr.as_bytes() {
        [o @ (b'<' | b'>' | b'|' | b'='), rest @ ..] => (*o == b'>', std::str::from_utf8(rest).unwrap_or("")),
        _ => (false, descr),
    };
    let size = match kind {
        "f4" => 4,
        "f8" => 8,
        "u1" => 1,
        k => return Err(format!("unsupported dtype {k:?} (expected float32, float64 or uint8)")),
    };
    if data.len() != count * size {
        return Err(format!(
            "holds {} data bytes; shape {dims:?} of {kind} needs {} (truncated?)",
            data.len(),
            count * size
        ));
    }
    let at = |i: usize| -> f64 {
        let s = &data[i * size..(i + 1) * size];
        match (size, big) {
            (4, false) => f32::from_le_bytes([s[0], s[1], s[2], s[3]]) as f64,
            (4, true) => f32::from_be_bytes([s[0], s[1], s[2], s[3]]) as f64,
            (8, false) => f64::from_le_bytes(s.try_into().unwrap_or([0; 8])),
            (8, true) => f64::from_be_bytes(s.try_into().unwrap_or([0; 8])),
            _ => s[0] as f64,
        }
    };
    channel_means(&dims, fortran, count, at)
}

/// The raw text of `key`'s value in a .npy header dict (`{'descr': '<f8', ...}`).
fn npy_key(header: &str, key: &str) -> Option<String> {
    let i = header.find(&format!("'{key}'")).or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = header[i + key.len() + 2..].trim_start().strip_prefix(':')?.trim_start();
    let end = match rest.chars().next()? {
        '(' => rest.find(')')? + 1,
        q @ ('\'' | '"') => rest[1..].find(q)? + 2,
        _ => rest.find([',', '}']).unwrap_or(rest.len()),
    };
    Some(rest[..end].to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_values() {
        let h = "{'descr': '<f8', 'fortran_order': False, 'shape': (3, 256, 256), }";
        assert_eq!(npy_key(h, "descr").unwrap(), "'<f8'");
        assert_eq!(npy_key(h, "fortran_order").unwrap(), "False");
        assert_eq!(npy_key(h, "shape").unwrap(), "(3, 256, 256)");
    }

    #[test]
    fn channel_means_by_layout() {
        let v: Vec<f64> = (0..12).map(|i| i as f64).collect();
        // CHW (3, 2, 2): channel blocks of 4.
        assert_eq!(channel_means(&[3, 2, 2], false, 12, |i| v[i]).unwrap(), [1.5, 5.5, 9.5]);
        // HWC (2, 2, 3): interleaved.
        assert_eq!(channel_means(&[2, 2, 3], false, 12, |i| v[i]).unwrap(), [4.5, 5.5, 6.5]);
        assert_eq!(channel_means(&[1, 3], false, 3, |i| v[i]).unwrap(), [0.0, 1.0, 2.0]);
        assert!(channel_means(&[4, 3], false, 12, |i| v[i]).is_err());
    }
}
