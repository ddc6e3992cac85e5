//! CNN numerics against independent implementations: the numpy float64 forward of
//! tools/reference_forward.py (fixture) for the embedded model, and a naive
//! direct-loop implementation (below) for every operation and option.

mod common;

use std::collections::HashMap;

use camal::cnn::preprocess::rgb_to_tensor;
use camal::cnn::spec::{Activation, ChannelOrder, InputSpec, LayerSpec, NetworkSpec, Op, Padding};
use camal::cnn::{Model, Network, WeightSource};
use common::*;
use rand::{Rng, SeedableRng};

fn fixture_image() -> Vec<u8> {
    let mut img = vec![0u8; 224 * 224 * 3];
    for h in 0..224usize {
        for w in 0..224usize {
            for c in 0..3usize {
                img[(h * 224 + w) * 3 + c] = ((h * 7 + w * 13 + c * 31 + (h * w) % 17) % 256) as u8;
            }
        }
    }
    img
}

#[test]
fn embedded_model_matches_numpy_reference() {
    let fx = json(&std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cnn_reference.json"));
    let model = Model::embedded().unwrap();
    let layers = &fx["models"]["efficientnet-lite0"]["layers"];
    let names: Vec<String> = layers.as_object().unwrap().keys().cloned().collect();
    let net = model.network(224, 224, &names).unwrap();
    let mut ws = net.workspace();
    rgb_to_tensor(&fixture_image(), 224, 224, &model.spec.input, ws.input_mut());
    net.forward(&mut ws, 2);
    for name in &names {
        let l = &layers[name];
        let id = net.layer_id(name).unwrap();
        let s = net.shape_of(id);
        let shape: Vec<usize> = l["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(vec![s.c, s.h, s.w], shape, "{name} shape");
        let got = ws.value(id);
        let stored = l["stored_channels"].as_u64().unwrap() as usize;
        let expect = f32s(&l["channels"]);
        let scale = expect.iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
        for (i, (a, b)) in got[..stored * s.plane()].iter().zip(&expect).enumerate() {
            assert!((a - b).abs() <= 1e-4 * scale, "{name}[{i}]: {a} vs {b}");
        }
        let means = f32s(&l["channel_mean"]);
        for c in 0..s.c {
            let m: f32 = got[c * s.plane()..(c + 1) * s.plane()].iter().sum::<f32>() / s.plane() as f32;
            assert!(
                (m - means[c]).abs() <= 1e-4 * means[c].abs().max(1.0),
                "{name} channel {c} mean {m} vs {}",
                means[c]
            );
        }
    }
}

struct MapWeights(HashMap<String, (Vec<usize>, Vec<f32>)>);

impl WeightSource for MapWeights {
    fn get(&mut self, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
        self.0.get(name).cloned()
    }
}

#[allow(clippy::too_many_arguments)]
fn conv(
    name: &str,
    input: &str,
    out: usize,
    k: usize,
    s: usize,
    pad: Padding,
    groups: usize,
    bias: bool,
    bn: bool,
    act: Activation,
) -> LayerSpec {
    LayerSpec {
        name: name.into(),
        inputs: vec![input.into()],
        op: Op::Conv {
            out_channels: out,
            kernel: [k, k],
            stride: [s, s],
            padding: pad,
            groups,
            bias,
            batch_norm: bn.then_some(camal::cnn::spec::BatchNorm { eps: 1e-3 }),
            activation: act,
        },
    }
}

/// Naive reference of one convolution (+ optional unfolded BN, activation).
#[allow(clippy::too_many_arguments)]
fn naive_conv(
    x: &[f32],
    (c, h, w): (usize, usize, usize),
    wt: &[f32],
    b: Option<&[f32]>,
    out: usize,
    k: usize,
    s: usize,
    p: [usize; 4],
    g: usize,
) -> (Vec<f32>, (usize, usize, usize)) {
    let oh = (h + p[0] + p[2] - k) / s + 1;
    let ow = (w + p[1] + p[3] - k) / s + 1;
    let (icg, ocg) = (c / g, out / g);
    let mut y = vec![0f64; out * oh * ow];
    for o in 0..out {
        let gi = o / ocg;
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = b.map(|b| b[o] as f64).unwrap_or(0.0);
                for ci in 0..icg {
                    for ky in 0..k {
                        for kx in 0..k {
                            let iy = (oy * s + ky) as isize - p[0] as isize;
                            let ix = (ox * s + kx) as isize - p[1] as isize;
                            if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                continue;
                            }
                            let xv = x[((gi * icg + ci) * h + iy as usize) * w + ix as usize] as f64;
                            acc += xv * wt[((o * icg + ci) * k + ky) * k + kx] as f64;
                        }
                    }
                }
                y[(o * oh + oy) * ow + ox] = acc;
            }
        }
    }
    (y.into_iter().map(|v| v as f32).collect(), (out, oh, ow))
}

fn rand_vec(rng: &mut impl Rng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

#[test]
fn every_operation_matches_a_naive_implementation() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (h, w) = (21, 19);
    let mut weights = HashMap::new();
    let mut add = |name: &str, shape: Vec<usize>, lo: f32, hi: f32, rng: &mut rand_chacha::ChaCha8Rng| {
        let n = shape.iter().product();
        let v = rand_vec(rng, n, lo, hi);
        weights.insert(name.to_string(), (shape, v.clone()));
        v
    };
    // c1: 8 out, k5 s2, asymmetric padding, bias, relu.
    let w1 = add("c1.weight", vec![8, 3, 5, 5], -0.3, 0.3, &mut rng);
    let b1 = add("c1.bias", vec![8], -0.5, 0.5, &mut rng);
    // c2: grouped (2), k3 s1 "same", BN, relu6.
    let w2 = add("c2.weight", vec![12, 4, 3, 3], -0.3, 0.3, &mut rng);
    let g2 = add("c2.bn.weight", vec![12], 0.5, 1.5, &mut rng);
    let be2 = add("c2.bn.bias", vec![12], -0.5, 0.5, &mut rng);
    let m2 = add("c2.bn.running_mean", vec![12], -0.5, 0.5, &mut rng);
    let v2 = add("c2.bn.running_var", vec![12], 0.5, 2.0, &mut rng);
    // c3: depthwise k3 s2 same (asymmetric on even sizes), no activation.
    let w3 = add("c3.weight", vec![12, 1, 3, 3], -0.5, 0.5, &mut rng);
    // c4: pointwise 1x1.
    let w4 = add("c4.weight", vec![12, 12, 1, 1], -0.3, 0.3, &mut rng);
    let spec = NetworkSpec {
        name: "test".into(),
        input: InputSpec {
            height: h,
            width: w,
            channel_order: ChannelOrder::Bgr,
            mean: [100.0, 110.0, 120.0],
            std: [50.0, 60.0, 70.0],
        },
        layers: vec![
            conv("c1", "input", 8, 5, 2, Padding::Explicit([2, 1, 0, 2]), 1, true, false, Activation::Relu),
            conv("c2", "c1", 12, 3, 1, Padding::Named("same".into()), 2, false, true, Activation::Relu6),
            conv("c3", "c2", 12, 3, 2, Padding::Named("same".into()), 12, false, false, Activation::None),
            conv("c4", "c3", 12, 1, 1, Padding::Explicit([0; 4]), 1, false, false, Activation::None),
            LayerSpec { name: "sum".into(), inputs: vec!["c3".into(), "c4".into()], op: Op::Add },
            LayerSpec { name: "cat".into(), inputs: vec!["c3".into(), "sum".into()], op: Op::Concat },
            LayerSpec {
                name: "lrn".into(),
                inputs: vec!["cat".into()],
                op: Op::Lrn { local_size: 5, alpha: 1e-2, beta: 0.75, k: 1.0 },
            },
            LayerSpec {
                name: "maxp".into(),
                inputs: vec!["lrn".into()],
                op: Op::MaxPool { kernel: [3, 3], stride: [2, 2], padding: [0, 0], ceil_mode: true },
            },
            LayerSpec {
                name: "avgp".into(),
                inputs: vec!["lrn".into()],
                op: Op::AvgPool { kernel: [3, 3], stride: [2, 2], padding: [1, 1], ceil_mode: true },
            },
            LayerSpec {
                name: "relu".into(),
                inputs: vec!["c4".into()],
                op: Op::Activation { activation: Activation::Relu },
            },
        ],
    };
    let net = Network::build(&spec, &mut MapWeights(weights), h, w, &[]).unwrap();
    let rgb: Vec<u8> = (0..h * w * 3).map(|_| rng.random::<u8>()).collect();
    let mut ws = net.workspace();
    rgb_to_tensor(&rgb, w, h, &spec.input, ws.input_mut());
    let x0 = ws.input_mut().to_vec();
    // Preprocessing: no resize at the same size, BGR, (p - mean) / std.
    for y in 0..h {
        for xx in 0..w {
            for c in 0..3 {
                let p = rgb[(y * w + xx) * 3 + (2 - c)] as f32;
                let e = (p - spec.input.mean[c]) / spec.input.std[c];
                assert!((x0[(c * h + y) * w + xx] - e).abs() < 1e-5);
            }
        }
    }
    for threads in [1, 2] {
        net.forward(&mut ws, threads);
        let get = |n: &str| ws.value(net.layer_id(n).unwrap()).to_vec();
        let (mut r1, s1) = naive_conv(&x0, (3, h, w), &w1, Some(&b1), 8, 5, 2, [2, 1, 0, 2], 1);
        r1.iter_mut().for_each(|v| *v = v.max(0.0));
        assert_close(&get("c1"), &r1, 1e-4, "c1");
        // "same" for k3 s1 is [1,1,1,1].
        let (mut r2, s2) = naive_conv(&r1, s1, &w2, None, 12, 3, 1, [1, 1, 1, 1], 2);
        let p2 = s2.1 * s2.2;
        for o in 0..12 {
            for v in &mut r2[o * p2..(o + 1) * p2] {
                *v = ((*v - m2[o]) / (v2[o] + 1e-3).sqrt() * g2[o] + be2[o]).clamp(0.0, 6.0);
            }
        }
        assert_close(&get("c2"), &r2, 1e-4, "c2");
        // s1 = (12, 10, 9): same k3 s2 -> out ceil(10/2)=5: total pad (4*2+3-10)=1 -> [0,1]; w: ceil(9/2)=5: (4*2+3-9)=2 -> [1,1].
        let (r3, s3) = naive_conv(&r2, s2, &w3, None, 12, 3, 2, [0, 1, 1, 1], 12);
        assert_eq!(s3, (12, 5, 5));
        assert_close(&get("c3"), &r3, 1e-4, "c3");
        let (r4, _) = naive_conv(&r3, s3, &w4, None, 12, 1, 1, [0; 4], 1);
        assert_close(&get("c4"), &r4, 1e-4, "c4");
        let sum: Vec<f32> = r3.iter().zip(&r4).map(|(a, b)| a + b).collect();
        assert_close(&get("sum"), &sum, 1e-4, "sum");
        let cat: Vec<f32> = r3.iter().chain(&sum).copied().collect();
        // Caffe LRN: window c-2..=c+2, alpha / n.
        let (cc, pl) = (24, 25);
        let mut lrn = vec![0f32; cc * pl];
        for c in 0..cc {
            for i in 0..pl {
                let mut s = 0f64;
                for j in c.saturating_sub(2)..(c + 3).min(cc) {
                    s += (cat[j * pl + i] as f64).powi(2);
                }
                lrn[c * pl + i] = (cat[c * pl + i] as f64 / (1.0 + 1e-2 / 5.0 * s).powf(0.75)) as f32;
            }
        }
        assert_close(&get("lrn"), &lrn, 1e-4, "lrn");
        // Max pool k3 s2 on 5x5, ceil: out 2x2 (windows 0..3, 2..5).
        let mp = get("maxp");
        assert_eq!(mp.len(), cc * 4);
        for c in 0..cc {
            for (oy, ox) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let mut m = f32::MIN;
                for y in oy * 2..(oy * 2 + 3).min(5) {
                    for x in ox * 2..(ox * 2 + 3).min(5) {
                        m = m.max(lrn[c * pl + y * 5 + x]);
                    }
                }
                assert!((mp[c * 4 + oy * 2 + ox] - m).abs() <= 1e-5 * m.abs().max(1.0));
            }
        }
        // Avg pool k3 s2 p1 on 5x5, ceil: out ceil((5+2-3)/2)+1 = 3; divisor counts padding
        // inside the padded extent (Caffe).
        let ap = get("avgp");
        assert_eq!(ap.len(), cc * 9);
        for c in 0..cc {
            for oy in 0..3 {
                for ox in 0..3 {
                    let (ys, xs) = (oy as isize * 2 - 1, ox as isize * 2 - 1);
                    let (ye, xe) = ((ys + 3).min(6), (xs + 3).min(6));
                    let size = ((ye - ys) * (xe - xs)) as f32;
                    let mut s = 0f32;
                    for y in ys.max(0)..ye.min(5) {
                        for x in xs.max(0)..xe.min(5) {
                            s += lrn[c * pl + (y * 5 + x) as usize];
                        }
                    }
                    assert!((ap[c * 9 + oy * 3 + ox] - s / size).abs() < 1e-5);
                }
            }
        }
        let relu: Vec<f32> = r4.iter().map(|v| v.max(0.0)).collect();
        assert_close(&get("relu"), &relu, 1e-4, "relu");
    }
}

#[test]
fn shared_buffers_keep_every_output_asked_for() {
    // Built for a residual sum deep inside and the last layer, the network passes its
    // other values' buffers on; built for nothing, it keeps every value in its own.
    // The outputs asked for are the same bits either way, frame after frame.
    let model = Model::embedded().unwrap();
    let asked = ["b2.add", "b6.add", "b9.dw", "b10.dw"].map(String::from);
    let shared = model.network(224, 224, &asked).unwrap();
    let own = model.network(224, 224, &[]).unwrap();
    let (mut ws, mut wo) = (shared.workspace(), own.workspace());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for frame in 0..3 {
        let x = rand_vec(&mut rng, 3 * 224 * 224, -2.0, 2.0);
        ws.input_mut().copy_from_slice(&x);
        wo.input_mut().copy_from_slice(&x);
        shared.forward(&mut ws, 1 + frame % 2);
        own.forward(&mut wo, 1 + frame % 2);
        for name in &asked {
            let (a, b) = (ws.value(shared.layer_id(name).unwrap()), wo.value(own.layer_id(name).unwrap()));
            assert_eq!(a.len(), b.len(), "{name}");
            let differ = a.iter().zip(b).filter(|(p, q)| p.to_bits() != q.to_bits()).count();
            assert_eq!(differ, 0, "frame {frame} {name}: {differ} values differ");
        }
    }
}

#[test]
fn forward_allocates_nothing_new_and_is_repeatable() {
    let model = Model::embedded().unwrap();
    let net = model.network(224, 224, &["b10.dw".to_string()]).unwrap();
    let mut ws = net.workspace();
    rgb_to_tensor(&fixture_image(), 224, 224, &model.spec.input, ws.input_mut());
    let id = net.layer_id("b10.dw").unwrap();
    net.forward(&mut ws, 2);
    let first = ws.value(id).to_vec();
    let ptr = ws.value(id).as_ptr();
    net.forward(&mut ws, 1);
    assert_eq!(ws.value(id).as_ptr(), ptr, "buffers are reused between frames");
    assert_close(ws.value(id), &first, 1e-5, "one thread vs two");
}

#[test]
fn unknown_layer_and_bad_weights_are_clear_errors() {
    let model = Model::embedded().unwrap();
    let e = model.network(224, 224, &["conv9".to_string()]).unwrap_err().to_string();
    assert!(e.contains("conv9") && e.contains("b9.dw"), "{e}");
    let spec = NetworkSpec {
        name: "t".into(),
        input: InputSpec { height: 8, width: 8, channel_order: ChannelOrder::Rgb, mean: [0.0; 3], std: [1.0; 3] },
        layers: vec![conv("c", "input", 4, 3, 1, Padding::Explicit([1; 4]), 1, false, false, Activation::None)],
    };
    let mut w = HashMap::new();
    w.insert("c.weight".to_string(), (vec![4, 3, 5, 5], vec![0.0; 300]));
    let e = Network::build(&spec, &mut MapWeights(w), 8, 8, &[]).unwrap_err().to_string();
    assert!(e.contains("c.weight") && e.contains("[4, 3, 3, 3]"), "{e}");
    let e = Network::build(&spec, &mut MapWeights(HashMap::new()), 8, 8, &[]).unwrap_err().to_string();
    assert!(e.contains("missing weights c.weight"), "{e}");
}

#[test]
fn region_fast_path_selects_as_labelling_everything_on_real_features() {
    // The regions stage labels only channels and levels that can reach the top N;
    // on the embedded model's real activations it must select what the full
    // labelling selects, and really skip work.
    use camal::regions::{LayerRegions, RegionExtractor};
    let model = Model::embedded().unwrap();
    let names = ["b9.dw".to_string(), "b10.dw".to_string()];
    let net = model.network(224, 224, &names).unwrap();
    let mut ws = net.workspace();
    rgb_to_tensor(&fixture_image(), 224, 224, &model.spec.input, ws.input_mut());
    net.forward(&mut ws, 2);
    let mut ex = RegionExtractor::new();
    let (mut fast, mut all) = (LayerRegions::default(), LayerRegions::default());
    for name in &names {
        let id = net.layer_id(name).unwrap();
        for (scale, n) in [(30.0, 300), (3.0, 300), (30.0, 50), (100.0, 600)] {
            let shape = net.shape_of(id);
            let (mut fd, mut ad) = (vec![0.0; n * shape.c], vec![0.0; n * shape.c]);
            ex.extract(ws.value(id), shape, scale, n, &mut fast, &mut fd);
            ex.extract_all(ws.value(id), shape, scale, n, &mut all, &mut ad);
            assert_eq!(fast.regions, all.regions, "{name} scale {scale} n {n}");
            assert_eq!(fd, ad, "{name} scale {scale} n {n}");
            if (scale, n) == (30.0, 300) {
                // The default settings: a fraction of the regions is labelled.
                assert!(fast.threshold > 1 && fast.total < all.total / 2, "{name}: {} of {}", fast.total, all.total);
            }
        }
    }
}

/// Runs `net` on `x` at each thread count and checks its layer `c` against `expect` (to
/// 1e-4, relative above 1).
fn layer_c_matches(net: &Network, x: &[f32], expect: &[f32], case: usize, threads: &[usize]) {
    for &threads in threads {
        // A fresh workspace each run: an output a run fails to write would keep the
        // last run's.
        let mut ws = net.workspace();
        ws.input_mut().copy_from_slice(x);
        net.forward(&mut ws, threads);
        let got = ws.value(net.layer_id("c").unwrap());
        assert_eq!(got.len(), expect.len(), "case {case}");
        for (i, (a, e)) in got.iter().zip(expect).enumerate() {
            assert!((a - e).abs() <= 1e-4 * e.abs().max(1.0), "case {case} threads {threads} [{i}]: {a} vs {e}");
        }
    }
}

#[test]
fn strided_grouped_convolutions_match_the_naive_implementation() {
    // Stride 3 and 4 (CaffeNet's conv1), odd widths, asymmetric padding and groups:
    // the column-phase unfolding, the side-by-side groups and the column blocks of
    // large outputs, on 1, 2 and 3 threads.
    // A 1x1 convolution first widens the 3 input channels to `c`.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let cases = [
        // (c, h, w, out, k, s, pad, groups)
        (3, 31, 29, 8, 11, 4, [0, 0, 0, 0], 1),
        (4, 17, 23, 6, 5, 3, [1, 2, 2, 0], 2),
        (6, 9, 10, 6, 3, 2, [1, 1, 1, 1], 3),
        (4, 12, 13, 4, 4, 4, [3, 1, 0, 2], 2),
        // Outputs above the epilogue block (64 Ki floats): column blocks, in the 1x1
        // layer too.
        (4, 130, 131, 8, 3, 1, [1, 1, 1, 1], 2),
    ];
    for (case, &(c, h, w, out, k, s, pad, g)) in cases.iter().enumerate() {
        let w0 = rand_vec(&mut rng, c * 3, -0.5, 0.5);
        let wt = rand_vec(&mut rng, out * (c / g) * k * k, -0.5, 0.5);
        let b = rand_vec(&mut rng, out, -0.2, 0.2);
        let x = rand_vec(&mut rng, 3 * h * w, -1.0, 1.0);
        let spec = NetworkSpec {
            name: "strided".into(),
            input: InputSpec { height: h, width: w, channel_order: ChannelOrder::Rgb, mean: [0.0; 3], std: [1.0; 3] },
            layers: vec![
                conv("p", "input", c, 1, 1, Padding::Explicit([0; 4]), 1, false, false, Activation::None),
                conv("c", "p", out, k, s, Padding::Explicit(pad), g, true, false, Activation::None),
            ],
        };
        let mut weights = MapWeights(HashMap::from([
            ("p.weight".to_string(), (vec![c, 3, 1, 1], w0.clone())),
            ("c.weight".to_string(), (vec![out, c / g, k, k], wt.clone())),
            ("c.bias".to_string(), (vec![out], b.clone())),
        ]));
        let (x1, _) = naive_conv(&x, (3, h, w), &w0, None, c, 1, 1, [0; 4], 1);
        let (expect, _) = naive_conv(&x1, (c, h, w), &wt, Some(&b), out, k, s, pad, g);
        let net = match Network::build(&spec, &mut weights, h, w, &["c".to_string()]) {
            Ok(n) => n,
            Err(e) => panic!("case {case}: {e}"),
        };
        layer_c_matches(&net, &x, &expect, case, &[1, 2, 3]);
    }
}

#[test]
fn direct_convolutions_match_the_naive_implementation() {
    // The direct kernel's two layouts: blocked (stride 1, whole blocks of 8 input
    // channels per group) and planar (CaffeNet's conv1 at stride 4, read in place; a
    // stem at stride 2 with asymmetric padding; groups of 6 channels). Widths below,
    // at and above a register tile (6), grouped tiles, more tiles than threads, taps
    // over one chunk (256), every activation; 1, 2, 3 and 5 threads (whole tiles per
    // thread where there are two or more a thread, as for 96 outputs on 2 and 3
    // threads; bands of rows, each with every tile, where there are fewer).
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    let cases = [
        // (c, h, w, out, k, s, pad, groups, activation)
        (16, 9, 11, 32, 3, 1, [1, 1, 1, 1], 1, Activation::Relu),
        (16, 13, 13, 32, 5, 1, [2, 2, 2, 2], 2, Activation::None),
        (8, 7, 4, 48, 3, 1, [0, 1, 2, 0], 1, Activation::Relu6),
        (32, 6, 7, 16, 3, 1, [1, 1, 1, 1], 1, Activation::Relu),
        (16, 5, 1, 16, 3, 1, [1, 1, 1, 1], 1, Activation::None),
        (3, 31, 29, 16, 11, 4, [0, 0, 0, 0], 1, Activation::Relu),
        (3, 17, 20, 32, 3, 2, [0, 0, 1, 1], 1, Activation::Relu6),
        (12, 10, 9, 32, 3, 1, [1, 1, 1, 1], 2, Activation::None),
        (8, 9, 10, 96, 3, 1, [1, 1, 1, 1], 1, Activation::Relu),
    ];
    for (case, &(c, h, w, out, k, s, pad, g, act)) in cases.iter().enumerate() {
        let wt = rand_vec(&mut rng, out * (c / g) * k * k, -0.5, 0.5);
        let b = rand_vec(&mut rng, out, -0.2, 0.2);
        let x = rand_vec(&mut rng, 3 * h * w, -1.0, 1.0);
        let mut weights = MapWeights(HashMap::from([
            ("c.weight".to_string(), (vec![out, c / g, k, k], wt.clone())),
            ("c.bias".to_string(), (vec![out], b.clone())),
        ]));
        let layer = |input: &str| conv("c", input, out, k, s, Padding::Explicit(pad), g, true, false, act);
        // Three channels: the convolution reads the network's input (as conv1 and a
        // stem do, in place when unpadded); more: a 1x1 convolution widens it first.
        let (layers, x1) = if c == 3 {
            (vec![layer("input")], x.clone())
        } else {
            let w0 = rand_vec(&mut rng, c * 3, -0.5, 0.5);
            weights.0.insert("p.weight".to_string(), (vec![c, 3, 1, 1], w0.clone()));
            let p = conv("p", "input", c, 1, 1, Padding::Explicit([0; 4]), 1, false, false, Activation::None);
            (vec![p, layer("p")], naive_conv(&x, (3, h, w), &w0, None, c, 1, 1, [0; 4], 1).0)
        };
        let spec = NetworkSpec {
            name: "direct".into(),
            input: InputSpec { height: h, width: w, channel_order: ChannelOrder::Rgb, mean: [0.0; 3], std: [1.0; 3] },
            layers,
        };
        let (mut expect, _) = naive_conv(&x1, (c, h, w), &wt, Some(&b), out, k, s, pad, g);
        for v in &mut expect {
            *v = match act {
                Activation::None => *v,
                Activation::Relu => v.max(0.0),
                Activation::Relu6 => v.clamp(0.0, 6.0),
            };
        }
        let net = match Network::build(&spec, &mut weights, h, w, &["c".to_string()]) {
            Ok(n) => n,
            Err(e) => panic!("case {case}: {e}"),
        };
        let kernel = net.layers().iter().find(|l| l.name == "c").and_then(|l| l.kernel);
        // The direct kernel: AVX2 + FMA builds, on CPUs without AVX-512 (where the GEMM
        // crate's products are wider).
        #[cfg(target_arch = "x86_64")]
        let avx512 = std::is_x86_feature_detected!("avx512f");
        #[cfg(not(target_arch = "x86_64"))]
        let avx512 = false;
        let direct = camal::cpu::simd()
            && !avx512
            && cfg!(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma"));
        assert_eq!(kernel, Some(if direct { "direct" } else { "im2col + GEMM" }), "case {case}");
        layer_c_matches(&net, &x, &expect, case, &[1, 2, 3, 5]);
    }
}

#[test]
fn max_pooling_matches_a_naive_window_maximum() {
    use camal::cnn::ops::{Pool, Shape};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut cases = 0;
    for (h, w) in [(5, 5), (7, 11), (13, 6), (27, 27), (55, 55), (1, 9), (9, 2)] {
        for k in 1..=4 {
            for s in 1..=3 {
                for p in 0..k.min(3) {
                    for ceil in [false, true] {
                        let pool = Pool { kh: k, kw: k + (s % 2), sh: s, sw: s + (k % 2), ph: p, pw: p, ceil };
                        if pool.kh > h + 2 * p || pool.kw > w + 2 * p || pool.pw >= pool.kw {
                            continue;
                        }
                        let xs = Shape { c: 3, h, w };
                        let x = rand_vec(&mut rng, xs.len(), -3.0, 3.0);
                        let os = pool.out_shape(xs);
                        let mut out = vec![0f32; os.len()];
                        let mut scratch = vec![0f32; pool.max_scratch(xs)];
                        pool.max(&x, xs, &mut out, &mut scratch, 1 + cases % 3);
                        for c in 0..xs.c {
                            for oy in 0..os.h {
                                for ox in 0..os.w {
                                    let (y0, x0) =
                                        ((oy * pool.sh) as isize - p as isize, (ox * pool.sw) as isize - p as isize);
                                    let mut m = f32::NEG_INFINITY;
                                    for y in y0.max(0)..(y0 + pool.kh as isize).min(h as isize) {
                                        for xx in x0.max(0)..(x0 + pool.kw as isize).min(w as isize) {
                                            m = m.max(x[c * h * w + y as usize * w + xx as usize]);
                                        }
                                    }
                                    let got = out[(c * os.h + oy) * os.w + ox];
                                    assert_eq!(got, m, "{pool:?} on {xs} at {c},{oy},{ox}");
                                }
                            }
                        }
                        cases += 1;
                    }
                }
            }
        }
    }
    assert!(cases > 100, "{cases} cases");
}

#[test]
fn depthwise_convolutions_match_the_naive_implementation() {
    // The channel-block kernel: full and partial blocks of 8 channels, rows narrower
    // than a transpose tile and not a multiple of it, the unrolled 3x3 and 5x5 taps
    // and the general path (1x1, 7x7), strides 1 to 3, asymmetric padding, every
    // activation, on 1, 2 and 3 threads (bands of rows, or channel groups for small
    // fused planes). The 1x1 layer before it is fused into it (only "d" is asked for):
    // group by group for small planes, strip by strip for large ones.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
    let cases = [
        // (c, h, w, k, s, pad, activation)
        (8, 14, 14, 3, 1, [1, 1, 1, 1], Activation::Relu6),
        (24, 28, 28, 3, 2, [0, 0, 1, 1], Activation::Relu),
        (13, 9, 6, 3, 1, [1, 1, 1, 1], Activation::None),
        (19, 17, 29, 5, 2, [1, 2, 2, 1], Activation::Relu6),
        (16, 12, 8, 5, 1, [2, 2, 2, 2], Activation::None),
        (5, 11, 13, 7, 3, [3, 0, 2, 3], Activation::Relu),
        (40, 7, 9, 1, 1, [0; 4], Activation::Relu6),
        (12, 5, 3, 3, 2, [1, 1, 1, 1], Activation::None),
        // Planes too large to fuse whole: strips of rows through rings that reuse
        // their slots (bottom padding rows included).
        (64, 100, 90, 3, 2, [0, 0, 1, 1], Activation::Relu6),
        (40, 120, 61, 5, 1, [2, 2, 2, 2], Activation::None),
    ];
    for (case, &(c, h, w, k, s, pad, act)) in cases.iter().enumerate() {
        let w0 = rand_vec(&mut rng, c * 3, -0.5, 0.5);
        let wt = rand_vec(&mut rng, c * k * k, -0.5, 0.5);
        let b = rand_vec(&mut rng, c, -0.2, 0.2);
        let x = rand_vec(&mut rng, 3 * h * w, -1.0, 1.0);
        let spec = NetworkSpec {
            name: "depthwise".into(),
            input: InputSpec { height: h, width: w, channel_order: ChannelOrder::Rgb, mean: [0.0; 3], std: [1.0; 3] },
            layers: vec![
                conv("p", "input", c, 1, 1, Padding::Explicit([0; 4]), 1, false, false, Activation::None),
                conv("d", "p", c, k, s, Padding::Explicit(pad), c, true, false, act),
            ],
        };
        let mut weights = MapWeights(HashMap::from([
            ("p.weight".to_string(), (vec![c, 3, 1, 1], w0.clone())),
            ("d.weight".to_string(), (vec![c, 1, k, k], wt.clone())),
            ("d.bias".to_string(), (vec![c], b.clone())),
        ]));
        let (x1, _) = naive_conv(&x, (3, h, w), &w0, None, c, 1, 1, [0; 4], 1);
        let (mut expect, _) = naive_conv(&x1, (c, h, w), &wt, Some(&b), c, k, s, pad, c);
        for v in &mut expect {
            *v = match act {
                Activation::None => *v,
                Activation::Relu => v.max(0.0),
                Activation::Relu6 => v.clamp(0.0, 6.0),
            };
        }
        // Only "d" asked for: fused where the CPU has the kernel (and CAMAL_KERNELS is
        // not "portable"). Every layer kept (no outputs named): the unfused path, which
        // every CPU runs.
        let fused = Network::build(&spec, &mut weights, h, w, &["d".to_string()]).unwrap_or_else(|e| panic!("{e}"));
        let unfused = Network::build(&spec, &mut weights, h, w, &[]).unwrap_or_else(|e| panic!("{e}"));
        let fusion = fused.layers()[0].fused_into.clone();
        let kernel = fuses_here();
        assert_eq!(fusion.as_deref(), kernel.then_some("d"), "case {case}: fused where the CPU runs the kernel");
        assert_eq!(unfused.layers()[0].fused_into, None);
        for (label, net) in [("fused", &fused), ("unfused", &unfused)] {
            for threads in [1, 2, 3] {
                // A fresh workspace each run: an output a run fails to write would keep the
                // last run's.
                let mut ws = net.workspace();
                ws.input_mut().copy_from_slice(&x);
                net.forward(&mut ws, threads);
                let got = ws.value(net.layer_id("d").unwrap());
                assert_eq!(got.len(), expect.len(), "case {case}");
                for (i, (a, e)) in got.iter().zip(&expect).enumerate() {
                    assert!(
                        (a - e).abs() <= 1e-5 * e.abs().max(1.0),
                        "case {case} {label} threads {threads} [{i}]: {a} vs {e}"
                    );
                }
            }
        }
    }
}

#[test]
fn blocked_projections_match_the_naive_implementation() {
    // An inverted-residual block's expansion, depthwise and projection, only the
    // projection asked for: the depthwise layer hands its value over blocked where the
    // CPU fuses. Tiles of 16 and of 8 output channels (24, 40, 80, 112), chunks that
    // end inside a tile (196, 63 and 2250 positions), shallow and deep inputs (in
    // chunks of 96 and 24 positions), the strip-by-strip and group-by-group fused
    // paths, with and without an activation, on 1, 2 and 3 threads. And a stem
    // instead of the expansion (a 3x3 direct convolution at stride 2), whose depthwise
    // layer is not fused: stem to depthwise to projection, all blocked in between.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(29);
    let cases = [
        // (first layer's kernel, c, h, w, k, s, pad, m, activation)
        (1, 96, 28, 28, 3, 2, [0, 0, 1, 1], 24, Activation::None),
        (1, 144, 20, 22, 3, 1, [1, 1, 1, 1], 40, Activation::None),
        (1, 64, 100, 90, 3, 2, [0, 0, 1, 1], 80, Activation::Relu6),
        (1, 480, 7, 9, 5, 1, [2, 2, 2, 2], 112, Activation::Relu),
        (3, 32, 61, 54, 3, 1, [1, 1, 1, 1], 16, Activation::None),
        (3, 48, 23, 20, 5, 2, [1, 2, 2, 1], 24, Activation::Relu6),
    ];
    for (case, &(fk, c, h, w, k, s, pad, m, act)) in cases.iter().enumerate() {
        let (fs, fpad) = if fk == 1 { (1, [0; 4]) } else { (2, [0, 0, 1, 1]) };
        let w0 = rand_vec(&mut rng, c * 3 * fk * fk, -0.5, 0.5);
        let wt = rand_vec(&mut rng, c * k * k, -0.5, 0.5);
        let b = rand_vec(&mut rng, c, -0.2, 0.2);
        let wq = rand_vec(&mut rng, m * c, -0.2, 0.2);
        let bq = rand_vec(&mut rng, m, -0.2, 0.2);
        let x = rand_vec(&mut rng, 3 * h * w, -1.0, 1.0);
        let spec = NetworkSpec {
            name: "block".into(),
            input: InputSpec { height: h, width: w, channel_order: ChannelOrder::Rgb, mean: [0.0; 3], std: [1.0; 3] },
            layers: vec![
                conv("p", "input", c, fk, fs, Padding::Explicit(fpad), 1, false, false, Activation::Relu6),
                conv("d", "p", c, k, s, Padding::Explicit(pad), c, true, false, Activation::Relu6),
                conv("q", "d", m, 1, 1, Padding::Explicit([0; 4]), 1, true, false, act),
            ],
        };
        let mut weights = MapWeights(HashMap::from([
            ("p.weight".to_string(), (vec![c, 3, fk, fk], w0.clone())),
            ("d.weight".to_string(), (vec![c, 1, k, k], wt.clone())),
            ("d.bias".to_string(), (vec![c], b.clone())),
            ("q.weight".to_string(), (vec![m, c, 1, 1], wq.clone())),
            ("q.bias".to_string(), (vec![m], bq.clone())),
        ]));
        let relu6 = |v: &mut Vec<f32>| v.iter_mut().for_each(|v| *v = v.clamp(0.0, 6.0));
        let (mut x1, (_, h1, w1)) = naive_conv(&x, (3, h, w), &w0, None, c, fk, fs, fpad, 1);
        relu6(&mut x1);
        let (mut x2, (_, oh, ow)) = naive_conv(&x1, (c, h1, w1), &wt, Some(&b), c, k, s, pad, c);
        relu6(&mut x2);
        let (mut expect, _) = naive_conv(&x2, (c, oh, ow), &wq, Some(&bq), m, 1, 1, [0; 4], 1);
        for v in &mut expect {
            *v = match act {
                Activation::None => *v,
                Activation::Relu => v.max(0.0),
                Activation::Relu6 => v.clamp(0.0, 6.0),
            };
        }
        let net = Network::build(&spec, &mut weights, h, w, &["q".to_string()]).unwrap_or_else(|e| panic!("{e}"));
        let layers = net.layers();
        let blocked = fuses_here();
        assert_eq!(layers[2].kernel, Some(if blocked { "pointwise, blocked input" } else { "GEMM" }), "case {case}");
        if fk == 3 {
            let direct = camal::cnn::direct::available();
            assert_eq!(layers[0].kernel, Some(if direct { "direct" } else { "im2col + GEMM" }), "case {case}");
        }
        for threads in [1, 2, 3] {
            // A fresh workspace each run: an output a run fails to write would keep the
            // last run's.
            let mut ws = net.workspace();
            ws.input_mut().copy_from_slice(&x);
            net.forward(&mut ws, threads);
            let got = ws.value(net.layer_id("q").unwrap());
            assert_eq!(got.len(), expect.len(), "case {case}");
            for (i, (a, e)) in got.iter().zip(&expect).enumerate() {
                assert!((a - e).abs() <= 1e-4 * e.abs().max(1.0), "case {case} threads {threads} [{i}]: {a} vs {e}");
            }
        }
    }
}

#[test]
fn residual_sums_fused_into_projections_match_the_naive_implementation() {
    // A whole inverted-residual block: its input (a 1x1 convolution of the image, read
    // by the expansion and the sum), expansion, depthwise, projection and the residual
    // sum, only the sum asked for: where the CPU fuses, the sum is added as the
    // blocked projection writes its output. Either input order of the sum, tiles of 16
    // and 8 channels, chunks of 96 and 24 positions that end inside a tile, with and
    // without an activation, 1 to 3 threads. And the projection asked for too: then
    // nothing is fused, and both values are right.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
    let cases = [
        // (m, c, h, w, k, activation, projection first in the sum, projection asked for)
        (24, 144, 28, 28, 3, Activation::None, true, false),
        (40, 240, 14, 14, 5, Activation::None, false, false),
        (16, 96, 9, 7, 3, Activation::Relu6, true, false),
        (80, 480, 15, 150, 3, Activation::None, false, false),
        (40, 120, 10, 11, 3, Activation::None, true, true),
    ];
    for (case, &(m, c, h, w, k, act, q_first, want_q)) in cases.iter().enumerate() {
        let wr = rand_vec(&mut rng, m * 3, -0.5, 0.5);
        let w0 = rand_vec(&mut rng, c * m, -0.5, 0.5);
        let wt = rand_vec(&mut rng, c * k * k, -0.5, 0.5);
        let b = rand_vec(&mut rng, c, -0.2, 0.2);
        let wq = rand_vec(&mut rng, m * c, -0.2, 0.2);
        let bq = rand_vec(&mut rng, m, -0.2, 0.2);
        let x = rand_vec(&mut rng, 3 * h * w, -1.0, 1.0);
        let pad = Padding::Explicit([k / 2; 4]);
        let sum = if q_first { vec!["q".into(), "r".into()] } else { vec!["r".into(), "q".into()] };
        let spec = NetworkSpec {
            name: "block".into(),
            input: InputSpec { height: h, width: w, channel_order: ChannelOrder::Rgb, mean: [0.0; 3], std: [1.0; 3] },
            layers: vec![
                conv("r", "input", m, 1, 1, Padding::Explicit([0; 4]), 1, false, false, Activation::None),
                conv("p", "r", c, 1, 1, Padding::Explicit([0; 4]), 1, false, false, Activation::Relu6),
                conv("d", "p", c, k, 1, pad, c, true, false, Activation::Relu6),
                conv("q", "d", m, 1, 1, Padding::Explicit([0; 4]), 1, true, false, act),
                LayerSpec { name: "add".into(), inputs: sum, op: Op::Add },
            ],
        };
        let mut weights = MapWeights(HashMap::from([
            ("r.weight".to_string(), (vec![m, 3, 1, 1], wr.clone())),
            ("p.weight".to_string(), (vec![c, m, 1, 1], w0.clone())),
            ("d.weight".to_string(), (vec![c, 1, k, k], wt.clone())),
            ("d.bias".to_string(), (vec![c], b.clone())),
            ("q.weight".to_string(), (vec![m, c, 1, 1], wq.clone())),
            ("q.bias".to_string(), (vec![m], bq.clone())),
        ]));
        let relu6 = |v: &mut Vec<f32>| v.iter_mut().for_each(|v| *v = v.clamp(0.0, 6.0));
        let (r, _) = naive_conv(&x, (3, h, w), &wr, None, m, 1, 1, [0; 4], 1);
        let (mut x1, _) = naive_conv(&r, (m, h, w), &w0, None, c, 1, 1, [0; 4], 1);
        relu6(&mut x1);
        let (mut x2, _) = naive_conv(&x1, (c, h, w), &wt, Some(&b), c, k, 1, [k / 2; 4], c);
        relu6(&mut x2);
        let (mut q, _) = naive_conv(&x2, (c, h, w), &wq, Some(&bq), m, 1, 1, [0; 4], 1);
        if act == Activation::Relu6 {
            relu6(&mut q);
        }
        let expect: Vec<f32> = q.iter().zip(&r).map(|(a, b)| a + b).collect();
        let outputs: Vec<String> = if want_q { vec!["add".into(), "q".into()] } else { vec!["add".into()] };
        let net = Network::build(&spec, &mut weights, h, w, &outputs).unwrap_or_else(|e| panic!("{e}"));
        let layers = net.layers();
        let fused = fuses_here() && !want_q;
        assert_eq!(layers[3].fused_into.as_deref(), fused.then_some("add"), "case {case}");
        assert_eq!(layers[4].kernel, fused.then_some("projection + residual sum, fused"), "case {case}");
        for threads in [1, 2, 3] {
            // A fresh workspace each run: an output a run fails to write would keep the
            // last run's.
            let mut ws = net.workspace();
            ws.input_mut().copy_from_slice(&x);
            net.forward(&mut ws, threads);
            let mut checks = vec![("add", &expect)];
            if want_q {
                checks.push(("q", &q));
            }
            for (name, expect) in checks {
                let got = ws.value(net.layer_id(name).unwrap());
                assert_eq!(got.len(), expect.len(), "case {case} {name}");
                for (i, (a, e)) in got.iter().zip(expect).enumerate() {
                    let ok = (a - e).abs() <= 1e-4 * e.abs().max(1.0);
                    assert!(ok, "case {case} {name} threads {threads} [{i}]: {a} vs {e}");
                }
            }
        }
    }
}

/// Whether this CPU (and `CAMAL_KERNELS`) runs the fused expansion + depthwise kernel.
fn fuses_here() -> bool {
    #[cfg(target_arch = "x86_64")]
    return camal::cpu::simd() && std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[test]
fn inspect_lists_the_network_as_a_pipeline_runs_it() {
    // Every layer listed, and each expansion shown in the depthwise layer that runs it
    // where the CPU fuses them (a child of the portable run below does not).
    let out = camal().args(["model", "inspect", "--json"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let layers: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    let model = Model::open("default", std::path::Path::new(".")).unwrap();
    assert_eq!(layers.len(), model.spec.layers.len());
    let layer = |name: &str| layers.iter().find(|l| l["name"] == name).unwrap_or_else(|| panic!("{name}"));
    if fuses_here() {
        assert_eq!(layer("b1.expand")["fused_into"], "b1.dw");
        assert_eq!(layer("b1.dw")["kernel"], "expansion + depthwise, fused");
    } else {
        assert!(layer("b1.expand").get("fused_into").is_none());
        assert_eq!(layer("b1.expand")["kernel"], "GEMM");
    }
    let projection = if fuses_here() { "pointwise, blocked input" } else { "GEMM" };
    for name in ["b0.project", "b1.project", "b8.project"] {
        assert_eq!(layer(name)["kernel"], projection, "{name}");
    }
    // A residual sum runs its blocked projection; b9's projection (672 input channels,
    // deeper than the blocked tiles take) runs on the GEMM, and its sum alone.
    if fuses_here() {
        assert_eq!(layer("b2.project")["fused_into"], "b2.add");
        assert_eq!(layer("b2.add")["kernel"], "projection + residual sum, fused");
    } else {
        assert!(layer("b2.add").get("kernel").is_none());
    }
    assert!(layer("b9.add").get("kernel").is_none());
}

#[test]
fn every_cnn_test_passes_on_the_portable_kernels() {
    // This file's tests again in a child process with the SIMD kernels off: the
    // portable fallbacks, which builds without AVX (and other architectures) run.
    if !camal::cpu::simd() {
        return;
    }
    let passed = camal::cpu::rerun_tests_on_portable_kernels(&["--skip", "every_cnn_test_passes_on_the_portable"]);
    assert!(passed >= 8, "only {passed} tests ran on the portable kernels");
}
