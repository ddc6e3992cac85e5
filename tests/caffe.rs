//! Caffe models read directly: the real prototxts and mean files in ../shared/models,
//! caffemodels written here (both the `layer` and the legacy `layers` form) with seeded
//! random weights, checked against a naive float64 CaffeNet written below, and the
//! errors for damaged or mismatched files.

mod common;

use std::path::{Path, PathBuf};

use camal::cnn::caffe::{load_mean, CaffeFiles, CaffeNet, Mean};
use camal::cnn::preprocess::rgb_to_tensor;
use camal::cnn::spec::{Activation, ChannelOrder, Op};
use camal::cnn::Model;
use camal::job::Job;
use camal::overrides::Overrides;
use common::*;
use prost::Message as _;
use rand::{Rng, SeedableRng};

// ---------------------------------------------------------------------------------
// A caffemodel writer, independent of camal's reader (caffe.proto field numbers).

#[derive(Clone, PartialEq, prost::Message)]
struct NetParameter {
    #[prost(string, optional, tag = "1")]
    name: Option<String>,
    #[prost(message, repeated, tag = "2")]
    layers: Vec<V1LayerParameter>,
    #[prost(message, repeated, tag = "100")]
    layer: Vec<LayerParameter>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct LayerParameter {
    #[prost(string, optional, tag = "1")]
    name: Option<String>,
    #[prost(string, optional, tag = "2")]
    r#type: Option<String>,
    #[prost(string, repeated, tag = "3")]
    bottom: Vec<String>,
    #[prost(string, repeated, tag = "4")]
    top: Vec<String>,
    #[prost(message, repeated, tag = "7")]
    blobs: Vec<BlobProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct V1LayerParameter {
    #[prost(string, repeated, tag = "2")]
    bottom: Vec<String>,
    #[prost(string, repeated, tag = "3")]
    top: Vec<String>,
    #[prost(string, optional, tag = "4")]
    name: Option<String>,
    #[prost(int32, optional, tag = "5")]
    r#type: Option<i32>,
    #[prost(message, repeated, tag = "6")]
    blobs: Vec<BlobProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct BlobShape {
    #[prost(int64, repeated, tag = "1")]
    dim: Vec<i64>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct BlobProto {
    #[prost(int32, optional, tag = "1")]
    num: Option<i32>,
    #[prost(int32, optional, tag = "2")]
    channels: Option<i32>,
    #[prost(int32, optional, tag = "3")]
    height: Option<i32>,
    #[prost(int32, optional, tag = "4")]
    width: Option<i32>,
    #[prost(float, repeated, tag = "5")]
    data: Vec<f32>,
    #[prost(message, optional, tag = "7")]
    shape: Option<BlobShape>,
}

/// A blob in the current form (`shape`) or the legacy 4-D form.
fn blob(shape: &[usize], data: Vec<f32>, legacy: bool) -> BlobProto {
    let mut b = BlobProto { data, ..Default::default() };
    if legacy {
        let mut d = vec![1i32; 4 - shape.len()];
        d.extend(shape.iter().map(|&v| v as i32));
        (b.num, b.channels, b.height, b.width) = (Some(d[0]), Some(d[1]), Some(d[2]), Some(d[3]));
    } else {
        b.shape = Some(BlobShape { dim: shape.iter().map(|&v| v as i64).collect() });
    }
    b
}

/// One convolution of HybridNet's deploy.prototxt: name, out, in, kernel, stride, pad, groups.
struct ConvDef {
    name: &'static str,
    bottom: &'static str,
    out: usize,
    inp: usize,
    k: usize,
    s: usize,
    p: usize,
    g: usize,
}

const HYBRIDNET: [ConvDef; 6] = [
    ConvDef { name: "conv1", bottom: "data", out: 96, inp: 3, k: 11, s: 4, p: 0, g: 1 },
    ConvDef { name: "conv2", bottom: "norm1", out: 256, inp: 96, k: 5, s: 1, p: 2, g: 2 },
    ConvDef { name: "conv3", bottom: "norm2", out: 384, inp: 256, k: 3, s: 1, p: 1, g: 1 },
    ConvDef { name: "conv4", bottom: "conv3", out: 384, inp: 384, k: 3, s: 1, p: 1, g: 2 },
    ConvDef { name: "conv5", bottom: "conv4", out: 256, inp: 384, k: 3, s: 1, p: 1, g: 2 },
    ConvDef { name: "conv6", bottom: "conv5", out: 256, inp: 256, k: 3, s: 1, p: 1, g: 2 },
];

/// Seeded weights `[(weight shape, weight, bias)]` for HYBRIDNET: normal-ish in +-0.05.
fn random_weights(seed: u64) -> Vec<(Vec<usize>, Vec<f32>, Vec<f32>)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    HYBRIDNET
        .iter()
        .map(|c| {
            let shape = vec![c.out, c.inp / c.g, c.k, c.k];
            let n: usize = shape.iter().product();
            let w = (0..n).map(|_| (0..3).map(|_| rng.random_range(-1.0f32 / 60.0..1.0 / 60.0)).sum()).collect();
            let b = (0..c.out).map(|_| rng.random_range(-0.5f32..0.5)).collect();
            (shape, w, b)
        })
        .collect()
}

/// Encodes a HybridNet caffemodel with these weights (plus the parameterless layers and
/// a junk fully connected layer camal must never read), in the `layer` or `layers` form.
fn caffemodel(weights: &[(Vec<usize>, Vec<f32>, Vec<f32>)], legacy: bool, drop_from: Option<&str>) -> Vec<u8> {
    let mut v2 = Vec::new();
    let mut v1 = Vec::new();
    let mut add = |name: &str, kind: &str, v1_type: i32, bottom: &str, blobs: Vec<BlobProto>| {
        if legacy {
            v1.push(V1LayerParameter {
                name: Some(name.into()),
                r#type: Some(v1_type),
                bottom: vec![bottom.into()],
                top: vec![name.into()],
                blobs,
            });
        } else {
            v2.push(LayerParameter {
                name: Some(name.into()),
                r#type: Some(kind.into()),
                bottom: vec![bottom.into()],
                top: vec![name.into()],
                blobs,
            });
        }
    };
    for (c, (shape, w, b)) in HYBRIDNET.iter().zip(weights) {
        if Some(c.name) == drop_from {
            break;
        }
        add(
            c.name,
            "Convolution",
            4,
            c.bottom,
            vec![blob(shape, w.clone(), legacy), blob(&[c.out], b.clone(), legacy)],
        );
        add(&c.name.replace("conv", "relu"), "ReLU", 18, c.name, vec![]);
        if c.name == "conv1" || c.name == "conv2" {
            let i = &c.name[4..];
            add(&format!("pool{i}"), "Pooling", 17, c.name, vec![]);
            add(&format!("norm{i}"), "LRN", 15, &format!("pool{i}"), vec![]);
        }
    }
    if drop_from.is_none() {
        add("fc7_new", "InnerProduct", 14, "pool6", vec![blob(&[4, 9], vec![0.5; 36], legacy)]);
    }
    NetParameter { name: Some("troNet".into()), layers: v1, layer: v2 }.encode_to_vec()
}

/// HybridNet's deploy.prototxt in the legacy V1 form (enum types, old-style input).
const HYBRIDNET_V1: &str = r#"
name: "troNet"
input: "data"
input_dim: 1 input_dim: 3 input_dim: 227 input_dim: 227
layers { name: "conv1" type: CONVOLUTION bottom: "data" top: "conv1"
  blobs_lr: 1 blobs_lr: 2 weight_decay: 1 weight_decay: 0
  convolution_param { num_output: 96 kernel_size: 11 stride: 4 } }
layers { name: "relu1" type: RELU bottom: "conv1" top: "conv1" }
layers { name: "pool1" type: POOLING bottom: "conv1" top: "pool1"
  pooling_param { pool: MAX kernel_size: 3 stride: 2 } }
layers { name: "norm1" type: LRN bottom: "pool1" top: "norm1"
  lrn_param { local_size: 5 alpha: 0.0001 beta: 0.75 } }
layers { name: "conv2" type: CONVOLUTION bottom: "norm1" top: "conv2"
  convolution_param { num_output: 256 pad: 2 kernel_size: 5 group: 2 } }
layers { name: "relu2" type: RELU bottom: "conv2" top: "conv2" }
layers { name: "pool2" type: POOLING bottom: "conv2" top: "pool2"
  pooling_param { pool: MAX kernel_size: 3 stride: 2 } }
layers { name: "norm2" type: LRN bottom: "pool2" top: "norm2"
  lrn_param { local_size: 5 alpha: 0.0001 beta: 0.75 } }
layers { name: "conv3" type: CONVOLUTION bottom: "norm2" top: "conv3"
  convolution_param { num_output: 384 pad: 1 kernel_size: 3 } }
layers { name: "relu3" type: RELU bottom: "conv3" top: "conv3" }
layers { name: "conv4" type: CONVOLUTION bottom: "conv3" top: "conv4"
  convolution_param { num_output: 384 pad: 1 kernel_size: 3 group: 2 } }
layers { name: "relu4" type: RELU bottom: "conv4" top: "conv4" }
layers { name: "drop4" type: DROPOUT bottom: "conv4" top: "conv4" dropout_param { dropout_ratio: 0.5 } }
layers { name: "fc7" type: INNER_PRODUCT bottom: "conv4" top: "fc7" inner_product_param { num_output: 10 } }
layers { name: "prob" type: SOFTMAX bottom: "fc7" top: "prob" }
"#;

// ---------------------------------------------------------------------------------
// A naive float64 CaffeNet trunk.

type Tensor = (Vec<f64>, (usize, usize, usize));

fn naive_conv(x: &Tensor, w: &[f32], b: &[f32], c: &ConvDef) -> Tensor {
    let (ref xv, (ic, h, wd)) = *x;
    assert_eq!(ic, c.inp);
    let oh = (h + 2 * c.p - c.k) / c.s + 1;
    let ow = (wd + 2 * c.p - c.k) / c.s + 1;
    let (icg, ocg) = (c.inp / c.g, c.out / c.g);
    let mut y = vec![0f64; c.out * oh * ow];
    for o in 0..c.out {
        let g = o / ocg;
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = b[o] as f64;
                for ci in 0..icg {
                    let plane = &xv[(g * icg + ci) * h * wd..(g * icg + ci + 1) * h * wd];
                    let wk = &w[((o * icg + ci) * c.k) * c.k..((o * icg + ci + 1) * c.k) * c.k];
                    for ky in 0..c.k {
                        let iy = (oy * c.s + ky) as isize - c.p as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        for kx in 0..c.k {
                            let ix = (ox * c.s + kx) as isize - c.p as isize;
                            if ix < 0 || ix >= wd as isize {
                                continue;
                            }
                            acc += plane[iy as usize * wd + ix as usize] * wk[ky * c.k + kx] as f64;
                        }
                    }
                }
                y[(o * oh + oy) * ow + ox] = acc.max(0.0); // + ReLU
            }
        }
    }
    (y, (c.out, oh, ow))
}

/// Max pool k3 s2 with Caffe's ceil rounding (windows clipped at the edge).
fn naive_pool(x: &Tensor) -> Tensor {
    let (ref xv, (c, h, w)) = *x;
    let (k, s) = (3, 2);
    let oh = (h - k).div_ceil(s) + 1;
    let ow = (w - k).div_ceil(s) + 1;
    let mut y = vec![0f64; c * oh * ow];
    for ch in 0..c {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut m = f64::NEG_INFINITY;
                for iy in oy * s..(oy * s + k).min(h) {
                    for ix in ox * s..(ox * s + k).min(w) {
                        m = m.max(xv[(ch * h + iy) * w + ix]);
                    }
                }
                y[(ch * oh + oy) * ow + ox] = m;
            }
        }
    }
    (y, (c, oh, ow))
}

/// LRN across channels, size 5, alpha 1e-4 (divided by the size, as Caffe), beta 0.75, k 1.
fn naive_lrn(x: &Tensor) -> Tensor {
    let (ref xv, (c, h, w)) = *x;
    let plane = h * w;
    let mut y = vec![0f64; xv.len()];
    for ch in 0..c {
        for i in 0..plane {
            let mut s = 0.0;
            for j in ch.saturating_sub(2)..(ch + 3).min(c) {
                s += xv[j * plane + i].powi(2);
            }
            y[ch * plane + i] = xv[ch * plane + i] / (1.0 + 1e-4 / 5.0 * s).powf(0.75);
        }
    }
    (y, (c, h, w))
}

/// conv3 and conv4 (after their ReLU) of the naive trunk.
fn naive_hybridnet(input: &[f32], weights: &[(Vec<usize>, Vec<f32>, Vec<f32>)]) -> (Tensor, Tensor) {
    let x: Tensor = (input.iter().map(|&v| v as f64).collect(), (3, 227, 227));
    let c1 = naive_conv(&x, &weights[0].1, &weights[0].2, &HYBRIDNET[0]);
    let n1 = naive_lrn(&naive_pool(&c1));
    let c2 = naive_conv(&n1, &weights[1].1, &weights[1].2, &HYBRIDNET[1]);
    let n2 = naive_lrn(&naive_pool(&c2));
    let c3 = naive_conv(&n2, &weights[2].1, &weights[2].2, &HYBRIDNET[2]);
    let c4 = naive_conv(&c3, &weights[3].1, &weights[3].2, &HYBRIDNET[3]);
    (c3, c4)
}

fn assert_matches(got: &[f32], want: &Tensor, what: &str) {
    assert_eq!(got.len(), want.0.len(), "{what}: size");
    let scale = want.0.iter().fold(0f64, |m, v| m.max(v.abs()));
    assert!(scale > 1.0, "{what}: activations should not vanish (max {scale})");
    let mut worst = 0f64;
    for (i, (&a, &b)) in got.iter().zip(&want.0).enumerate() {
        let err = (a as f64 - b).abs() / b.abs().max(1.0);
        assert!(err <= 1e-4, "{what}[{i}]: {a} vs {b}");
        worst = worst.max(err);
    }
    eprintln!("{what}: max relative error {worst:.2e} (max activation {scale:.1})");
}

// ---------------------------------------------------------------------------------

fn models() -> Option<PathBuf> {
    shared().map(|s| s.join("models"))
}

fn test_image() -> Vec<u8> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut img = vec![0u8; 227 * 227 * 3];
    for y in 0..227usize {
        for x in 0..227usize {
            for c in 0..3usize {
                let smooth = (y * 3 + x * 2 + c * 50) % 256;
                img[(y * 227 + x) * 3 + c] = ((smooth + rng.random_range(0..40usize)) % 256) as u8;
            }
        }
    }
    img
}

fn files(prototxt: &Path, weights: Option<&Path>, mean: Option<&Path>) -> CaffeFiles {
    CaffeFiles {
        prototxt: prototxt.to_path_buf(),
        weights: weights.map(Path::to_path_buf),
        mean: mean.map(|m| Mean::File(m.to_path_buf())),
    }
}

fn names(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

#[test]
fn real_prototxts_give_conv3_and_conv4_at_384x13x13() {
    let Some(m) = models() else { return };
    for (dir, name, fc) in [("hybridnet", "troNet", "fc7_new"), ("alexnet-places365", "CaffeNet-Places365", "fc6")] {
        let model = Model::caffe(&files(&m.join(dir).join("deploy.prototxt"), None, None), Path::new("")).unwrap();
        assert_eq!(model.spec.name, name);
        let input = &model.spec.input;
        assert_eq!((input.height, input.width, input.channel_order), (227, 227, ChannelOrder::Bgr));
        assert_eq!(input.std, [1.0; 3]);
        let net = model.network(227, 227, &names(&["conv3", "conv4"])).unwrap();
        for l in ["conv3", "conv4"] {
            let s = net.shape_of(net.layer_id(l).unwrap());
            assert_eq!((s.c, s.h, s.w), (384, 13, 13), "{dir} {l}");
        }
        // conv3 is after its in-place ReLU: fused into the convolution.
        let conv3 = model.spec.layers.iter().find(|l| l.name == "conv3").unwrap();
        assert!(matches!(conv3.op, Op::Conv { activation: Activation::Relu, groups: 1, .. }), "{:?}", conv3.op);
        let conv4 = model.spec.layers.iter().find(|l| l.name == "conv4").unwrap();
        assert!(matches!(conv4.op, Op::Conv { activation: Activation::Relu, groups: 2, .. }), "{:?}", conv4.op);
        assert!(model.spec.layers.iter().all(|l| !l.name.starts_with("relu")));
        // The classifier head is parsed but never computed.
        let skipped = model.not_computed();
        assert!(skipped.iter().any(|(n, k)| n == fc && k == "InnerProduct"), "{skipped:?}");
        assert!(skipped.iter().any(|(n, k)| n == "prob" && k == "Softmax"), "{skipped:?}");
        let e = model.network(227, 227, &names(&[fc])).unwrap_err().to_string();
        assert!(e.contains(fc) && e.contains("InnerProduct") && e.contains("deploy.prototxt"), "{e}");
        let e = model.network(227, 227, &names(&["prob"])).unwrap_err().to_string();
        assert!(e.contains("prob") && e.contains("InnerProduct"), "{e}");
        // The whole trunk builds (all layers camal computes).
        assert!(model.network(227, 227, &[]).is_ok());
    }
}

#[test]
fn caffemodel_weights_match_a_naive_caffenet() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    let weights = random_weights(42);
    let prototxt = m.join("hybridnet/deploy.prototxt");
    let mean_file = m.join("hybridnet/hybridnet_mean.npy");
    let v1_prototxt = dir.path().join("deploy_v1.prototxt");
    std::fs::write(&v1_prototxt, HYBRIDNET_V1).unwrap();
    let img = test_image();
    let mut reference: Option<(Vec<f32>, (Tensor, Tensor))> = None;
    for (legacy, proto) in [(false, &prototxt), (true, &prototxt), (true, &v1_prototxt), (false, &v1_prototxt)] {
        let path = dir.path().join(format!("hybridnet-{legacy}.caffemodel"));
        std::fs::write(&path, caffemodel(&weights, legacy, None)).unwrap();
        let model = Model::caffe(&files(proto, Some(&path), Some(&mean_file)), Path::new("")).unwrap();
        assert!(model.identity.starts_with("sha256:"));
        let net = model.network(227, 227, &names(&["conv3", "conv4"])).unwrap();
        let mut ws = net.workspace();
        rgb_to_tensor(&img, 227, 227, &model.spec.input, ws.input_mut());
        let x = ws.input_mut().to_vec();
        // Preprocessing: BGR, minus the mean file's per-channel mean, no scaling.
        let mean = model.spec.input.mean;
        let (r, g, b) = (img[0] as f32, img[1] as f32, img[2] as f32);
        assert!((x[0] - (b - mean[0])).abs() < 1e-3 && (x[227 * 227] - (g - mean[1])).abs() < 1e-3);
        assert!((x[2 * 227 * 227] - (r - mean[2])).abs() < 1e-3);
        let (input, (c3, c4)) = reference.get_or_insert_with(|| (x.clone(), naive_hybridnet(&x, &weights)));
        assert_eq!(&x, input);
        for threads in [1, 2] {
            net.forward(&mut ws, threads);
            let what = format!("{} caffemodel, {} prototxt", if legacy { "layers" } else { "layer" }, proto.display());
            assert_matches(ws.value(net.layer_id("conv3").unwrap()), c3, &format!("conv3 ({what})"));
            assert_matches(ws.value(net.layer_id("conv4").unwrap()), c4, &format!("conv4 ({what})"));
        }
    }
}

#[test]
fn mean_files_load_to_the_channel_means() {
    let Some(m) = models() else { return };
    let close = |got: [f32; 3], want: [f32; 3], tol: f32| got.iter().zip(want).all(|(a, b)| (a - b).abs() <= tol);
    let h = load_mean(&m.join("hybridnet/hybridnet_mean.npy")).unwrap();
    assert!(close(h, [121.5, 122.4, 121.3], 0.1), "{h:?}");
    let a = load_mean(&m.join("alexnet-places365/places365CNN_mean.binaryproto")).unwrap();
    assert!(close(a, [104.05, 112.51, 116.68], 0.01), "{a:?}");
    // Small synthetic files: a float32 (3, 2, 2) .npy and a legacy-shaped binaryproto.
    let dir = tempfile::tempdir().unwrap();
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (3, 2, 2), }";
    let mut npy = b"\x93NUMPY\x01\x00".to_vec();
    let pad = 64 - (10 + header.len() + 1) % 64;
    let full = format!("{header}{}\n", " ".repeat(pad));
    npy.extend((full.len() as u16).to_le_bytes());
    npy.extend(full.as_bytes());
    for v in 0..12 {
        npy.extend((v as f32).to_le_bytes());
    }
    std::fs::write(dir.path().join("m.npy"), &npy).unwrap();
    assert_eq!(load_mean(&dir.path().join("m.npy")).unwrap(), [1.5, 5.5, 9.5]);
    let bp = blob(&[1, 3, 2, 2], (0..12).map(|v| v as f32).collect(), true).encode_to_vec();
    std::fs::write(dir.path().join("m.binaryproto"), bp).unwrap();
    assert_eq!(load_mean(&dir.path().join("m.binaryproto")).unwrap(), [1.5, 5.5, 9.5]);
    // Damaged ones are errors naming the file.
    std::fs::write(dir.path().join("bad.npy"), &npy[..npy.len() - 5]).unwrap();
    let e = load_mean(&dir.path().join("bad.npy")).unwrap_err().to_string();
    assert!(e.contains("bad.npy") && e.contains("truncated"), "{e}");
    let e = load_mean(&dir.path().join("absent.binaryproto")).unwrap_err().to_string();
    assert!(e.contains("absent.binaryproto") && e.contains("not found"), "{e}");
}

#[test]
fn truncated_caffemodel_is_a_clear_error() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    let prototxt = m.join("hybridnet/deploy.prototxt");
    let weights = random_weights(1);
    for legacy in [false, true] {
        let bytes = caffemodel(&weights, legacy, None);
        let path = dir.path().join("cut.caffemodel");
        for cut in [bytes.len() / 2, bytes.len() - 3, 7] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            let e = Model::caffe(&files(&prototxt, Some(&path), None), Path::new(""))
                .and_then(|m| m.network(227, 227, &names(&["conv3", "conv4"])))
                .unwrap_err()
                .to_string();
            assert!(e.contains("cut.caffemodel") && e.contains("truncated"), "{e}");
        }
        // Cut at a layer boundary: what is there loads, what is not is named.
        std::fs::write(&path, caffemodel(&weights, legacy, Some("conv4"))).unwrap();
        let model = Model::caffe(&files(&prototxt, Some(&path), None), Path::new("")).unwrap();
        assert!(model.network(227, 227, &names(&["conv3"])).is_ok());
        let e = model.network(227, 227, &names(&["conv3", "conv4"])).unwrap_err().to_string();
        assert!(e.contains("cut.caffemodel") && e.contains("no weights for layer \"conv4\""), "{e}");
        // Not a caffemodel at all.
        std::fs::write(&path, std::fs::read(&prototxt).unwrap()).unwrap();
        let e = Model::caffe(&files(&prototxt, Some(&path), None), Path::new("")).unwrap_err().to_string();
        assert!(e.contains("cut.caffemodel") && e.contains("not a Caffe model"), "{e}");
    }
}

#[test]
fn wrong_conv3_shape_is_a_clear_error() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    let mut weights = random_weights(2);
    // conv3 as if it were grouped: [384, 128, 3, 3] instead of [384, 256, 3, 3].
    weights[2].0 = vec![384, 128, 3, 3];
    weights[2].1.truncate(384 * 128 * 9);
    let path = dir.path().join("wrong.caffemodel");
    std::fs::write(&path, caffemodel(&weights, false, None)).unwrap();
    let model = Model::caffe(&files(&m.join("hybridnet/deploy.prototxt"), Some(&path), None), Path::new("")).unwrap();
    assert!(model.network(227, 227, &names(&["conv2"])).is_ok(), "layers before conv3 are fine");
    let e = model.network(227, 227, &names(&["conv3"])).unwrap_err().to_string();
    assert!(
        e.contains("wrong.caffemodel")
            && e.contains("\"conv3\"")
            && e.contains("[384, 128, 3, 3]")
            && e.contains("[384, 256, 3, 3]")
            && e.contains("deploy.prototxt"),
        "{e}"
    );
    // A blob whose data does not fill its shape.
    let mut weights = random_weights(2);
    weights[0].1.pop();
    std::fs::write(&path, caffemodel(&weights, true, None)).unwrap();
    let model = Model::caffe(&files(&m.join("hybridnet/deploy.prototxt"), Some(&path), None), Path::new("")).unwrap();
    let e = model.network(227, 227, &names(&["conv1"])).unwrap_err().to_string();
    assert!(e.contains("\"conv1\"") && e.contains("holds 34847 values instead of 34848"), "{e}");
}

#[test]
fn unknown_layer_type_before_conv4_is_named() {
    let Some(m) = models() else { return };
    let text = std::fs::read_to_string(m.join("hybridnet/deploy.prototxt")).unwrap();
    let fancy = "layer {\n  name: \"fancy3\"\n  type: \"FancyNorm\"\n  bottom: \"conv3\"\n  top: \"conv3\"\n}\nlayer {\n  name: \"conv4\"";
    let text = text.replacen("layer {\n  name: \"conv4\"", fancy, 1);
    assert!(text.contains("FancyNorm"));
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("fancy.prototxt");
    std::fs::write(&p, text).unwrap();
    let model = Model::caffe(&files(&p, None, None), Path::new("")).unwrap();
    for want in ["conv4", "conv3"] {
        let e = model.network(227, 227, &names(&[want])).unwrap_err().to_string();
        assert!(e.contains("fancy.prototxt") && e.contains("\"fancy3\"") && e.contains("FancyNorm"), "{e}");
        assert!(e.contains(&format!("{want:?}")), "{e}");
    }
    // Layers before it still run; the pre-FancyNorm conv3 is named after its writer.
    assert!(model.network(227, 227, &names(&["norm2", "conv3@conv3"])).is_ok());
    // Syntax errors name the line.
    std::fs::write(&p, "name: \"x\"\nlayer {\n  name: \"a\"\n  type \"Input\"\n}\n").unwrap();
    let e = Model::caffe(&files(&p, None, None), Path::new("")).unwrap_err().to_string();
    assert!(e.contains("fancy.prototxt") && e.contains("line 4"), "{e}");
}

#[test]
fn missing_caffemodel_names_the_path_and_where_it_comes_from() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    let absent = dir.path().join("HybridNet.caffemodel");
    let e = Model::caffe(&files(&m.join("hybridnet/deploy.prototxt"), Some(&absent), None), Path::new(""))
        .unwrap_err()
        .to_string();
    assert!(e.contains(&absent.display().to_string()) && e.contains("VPR-Bench") && e.contains("not bundled"), "{e}");
    // Through the pipeline and the command line, with --model-dir naming a folder
    // that has the prototxt and mean file but no weights.
    for f in ["deploy.prototxt", "hybridnet_mean.npy"] {
        std::fs::copy(m.join("hybridnet").join(f), dir.path().join(f)).unwrap();
    }
    let pipeline = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/camal-hybridnet.toml");
    let out = camal().arg("run").arg(&pipeline).arg("--model-dir").arg(dir.path()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains(&absent.display().to_string()) && err.contains("VPR-Bench") && err.contains("Places365"),
        "{err}"
    );
}

#[test]
fn caffe_pipelines_open_with_model_dir() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    for f in ["deploy.prototxt", "hybridnet_mean.npy"] {
        std::fs::copy(m.join("hybridnet").join(f), dir.path().join(f)).unwrap();
    }
    std::fs::write(dir.path().join("HybridNet.caffemodel"), caffemodel(&random_weights(5), false, None)).unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let ov = Overrides { model_dir: Some(dir.path().to_path_buf()), ..Default::default() };
    let job = Job::open(&root.join("pipelines/camal-hybridnet.toml"), &ov).unwrap();
    assert_eq!(job.model.spec.name, "troNet");
    assert_eq!(job.spec.dim, 384);
    assert_eq!(job.spec.rows(), 600);
    assert!(job.model.source.contains("HybridNet.caffemodel"));
    let mean = job.model.spec.input.mean;
    assert!((mean[0] - 121.5).abs() < 0.1, "{mean:?}");
    // The same files through --model (a folder: the others are found beside the prototxt).
    let ov = Overrides { model: Some(dir.path().display().to_string()), ..Default::default() };
    let again = Job::open(&root.join("pipelines/camal-hybridnet.toml"), &ov).unwrap();
    assert_eq!(again.model.identity, job.model.identity);
    // AlexNet-Places365's pipeline resolves its mean from the binaryproto.
    let dir2 = tempfile::tempdir().unwrap();
    for f in ["deploy.prototxt", "places365CNN_mean.binaryproto"] {
        std::fs::copy(m.join("alexnet-places365").join(f), dir2.path().join(f)).unwrap();
    }
    std::fs::write(
        dir2.path().join("alexnet_places365.caffemodel"),
        caffemodel(&random_weights(6), true, Some("conv4")),
    )
    .unwrap();
    let ov = Overrides { model_dir: Some(dir2.path().to_path_buf()), ..Default::default() };
    let job = Job::open(&root.join("pipelines/region-vlad-alexnet365.toml"), &ov).unwrap();
    assert_eq!((job.spec.dim, job.spec.rows()), (384, 200));
    assert!((job.model.spec.input.mean[2] - 116.68).abs() < 0.01);
    // Mean values instead of a file; prototxt defaults to deploy.prototxt; dir to the
    // pipeline's folder.
    let p = dir2.path().join("p.toml");
    std::fs::write(
        &p,
        "[model]\nweights = \"alexnet_places365.caffemodel\"\nmean = [104, 117.5, 123]\n[[layers]]\nname = \"conv3\"\n",
    )
    .unwrap();
    let job = Job::open(&p, &Overrides::default()).unwrap();
    assert_eq!(job.model.spec.input.mean, [104.0, 117.5, 123.0]);
    // Unknown or conflicting keys are errors naming the file.
    std::fs::write(&p, "[model]\npath = \"m.safetensors\"\nweights = \"w.caffemodel\"\nmean = [1, 2, 3]\n[[layers]]\nname = \"conv3\"\n")
        .unwrap();
    let e = Job::open(&p, &Overrides::default()).err().unwrap().to_string();
    assert!(e.contains("p.toml") && e.contains("two models"), "{e}");
    std::fs::write(&p, "[model]\nweights = \"w.caffemodel\"\n[[layers]]\nname = \"conv3\"\n").unwrap();
    let e = Job::open(&p, &Overrides::default()).err().unwrap().to_string();
    assert!(e.contains("p.toml") && e.contains("[model] mean is missing"), "{e}");
}

#[test]
fn caffe_pipeline_runs_end_to_end() {
    let Some(m) = models() else { return };
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    for f in ["deploy.prototxt", "hybridnet_mean.npy"] {
        std::fs::copy(m.join("hybridnet").join(f), root.join(f)).unwrap();
    }
    std::fs::write(root.join("HybridNet.caffemodel"), caffemodel(&random_weights(7), false, None)).unwrap();
    let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs");
    for (sub, from) in [("ref", "reference"), ("query", "query")] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
        for i in 0..4 {
            let name = format!("frame-{i:05}.jpg");
            std::fs::copy(samples.join(from).join(&name), root.join(sub).join(&name)).unwrap();
        }
    }
    let p = root.join("p.toml");
    std::fs::write(
        &p,
        "[input]\nreference = \"ref\"\nquery = \"query\"\n[model]\nweights = \"HybridNet.caffemodel\"\nmean = \"hybridnet_mean.npy\"\n\
         [[layers]]\nname = \"conv3\"\n[[layers]]\nname = \"conv4\"\n[regions]\nn = 20\n[vlad]\nwords = 4\niterations = 5\n\
         [ground_truth]\ntolerance = 0\n[output]\ndir = \"out\"\nmcap = false\n",
    )
    .unwrap();
    let out = camal().arg("run").arg(&p).arg("--json").output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let summary = json(&root.join("out/summary.json"));
    assert_eq!(summary["queries"], 4);
    assert!(summary["model"].as_str().unwrap().contains("troNet"), "{summary}");
    assert_eq!(summary["descriptor_floats"], 4 * 384);
}

#[test]
fn inspect_lists_a_prototxt() {
    let Some(m) = models() else { return };
    let out = camal().args(["model", "inspect"]).arg(m.join("hybridnet/deploy.prototxt")).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for l in ["conv3", "conv4"] {
        let line = text.lines().find(|s| s.starts_with(&format!("{l} "))).unwrap_or_else(|| panic!("{l}: {text}"));
        assert!(line.contains("384x13x13"), "{line}");
    }
    assert!(text.contains("architecture only") && text.contains("not computed: fc7_new (InnerProduct)"), "{text}");
    // With a pipeline: the pipeline's Caffe model, its layers marked (architecture only
    // when the weights are not there).
    let dir = tempfile::tempdir().unwrap();
    let pipeline = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/camal-hybridnet.toml");
    let out = camal().args(["model", "inspect", "--pipeline"]).arg(&pipeline).current_dir(dir.path()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.starts_with("troNet"), "{text}");
    let marked: Vec<&str> = text.lines().filter(|l| l.ends_with("<- used")).collect();
    assert_eq!(marked.len(), 2, "{text}");
    // A caffemodel with --prototxt: the weights are read and checked.
    let w = dir.path().join("w.caffemodel");
    std::fs::write(&w, caffemodel(&random_weights(8), true, None)).unwrap();
    let out = camal()
        .args(["model", "inspect"])
        .arg(&w)
        .arg("--prototxt")
        .arg(m.join("hybridnet/deploy.prototxt"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("w.caffemodel") && !text.contains("architecture only"), "{text}");
}

#[test]
fn translation_fuses_in_place_relus_and_names_blobs() {
    let net = CaffeNet::parse(
        r#"
        layer { name: "data" type: "Input" top: "data" input_param { shape { dim: 1 dim: 3 dim: 32 dim: 32 } } }
        layer { name: "c1" type: "Convolution" bottom: "data" top: "c1"
                convolution_param { num_output: 8 kernel_h: 3 kernel_w: 5 pad_h: 1 pad_w: 2 stride: 2 bias_term: false } }
        layer { name: "r1" type: "ReLU" bottom: "c1" top: "r1out" }
        layer { name: "p1" type: "Pooling" bottom: "r1out" top: "p1" pooling_param { pool: AVE kernel_size: 2 stride: 2 } }
        layer { name: "p1relu" type: "ReLU" bottom: "p1" top: "p1" }
        layer { name: "split" type: "Split" bottom: "p1" top: "a" top: "b" }
        layer { name: "cat" type: "Concat" bottom: "a" bottom: "b" top: "cat" }
        layer { name: "sum" type: "Eltwise" bottom: "cat" bottom: "cat" top: "sum" }
        layer { name: "train" type: "Dropout" bottom: "sum" top: "sum" include { phase: TRAIN } }
        "#,
        "t",
    )
    .unwrap();
    let names: Vec<&str> = net.spec.layers.iter().map(|l| l.name.as_str()).collect();
    assert_eq!(names, ["c1", "r1out", "p1@p1", "p1", "cat", "sum"]);
    assert_eq!(net.spec.name, "t");
    assert_eq!((net.spec.input.height, net.spec.input.width), (32, 32));
    let l = &net.spec.layers;
    assert!(
        matches!(&l[0].op, Op::Conv { kernel: [3, 5], stride: [2, 2], bias: false, activation: Activation::None, padding, .. }
            if *padding == camal::cnn::spec::Padding::Explicit([1, 2, 1, 2])),
        "{:?}",
        l[0].op
    );
    assert_eq!(l[0].inputs, ["input"]);
    assert!(matches!(l[1].op, Op::Activation { activation: Activation::Relu }));
    assert!(matches!(l[2].op, Op::AvgPool { kernel: [2, 2], ceil_mode: true, .. }));
    assert_eq!(l[3].inputs, ["p1@p1"]);
    assert_eq!(l[4].inputs, ["p1", "p1"]);
    assert!(matches!(l[5].op, Op::Add));
    // Malformed definitions are errors naming the layer.
    let e = CaffeNet::parse("input: \"data\" input_dim: 1 input_dim: 3 input_dim: 8 input_dim: 8\nlayer { name: \"c\" type: \"Convolution\" bottom: \"nope\" top: \"c\" }", "t")
        .unwrap_err();
    assert!(e.contains("\"c\"") && e.contains("\"nope\""), "{e}");
    let e = CaffeNet::parse("layer { name: \"c\" type: \"ReLU\" }", "t").unwrap_err();
    assert!(e.contains("\"c\""), "{e}");
    let e = CaffeNet::parse("input: \"data\" input_dim: 1 input_dim: 1 input_dim: 8 input_dim: 8", "t").unwrap_err();
    assert!(e.contains("3-channel"), "{e}");
}
