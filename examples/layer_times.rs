//! Per-layer forward times of a model (a profiling aid):
//! `cargo run --release --example layer_times [MODEL] [THREADS] [--json] [--unfused]`.
//!
//! Two figures per layer: `in_forward` times each layer inside whole forward passes
//! (what a run pays: its inputs arrive from the layer before, as onnxruntime's profiler
//! measures its nodes), `alone` runs the layer again and again on its own (warm caches:
//! what the kernel could do). `tools/layer_compare.py` reads the JSON.
use std::time::Instant;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), String> {
    // On a pool thread, as `Network::forward` runs a pass: each layer's parallel loops
    // then start on the pool directly, instead of being handed over and waited for
    // one by one (which would add that hand-over to every layer's time).
    rayon::scope(|_| run().map_err(|e| e.to_string()))
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let json = args.iter().any(|a| a == "--json");
    let mut pos = args.iter().filter(|a| !a.starts_with("--"));
    let model =
        camal::cnn::Model::open(pos.next().map(String::as_str).unwrap_or("default"), std::path::Path::new("."))?;
    let threads: usize = pos.next().and_then(|s| s.parse().ok()).unwrap_or(2);
    // The network as a pipeline builds it, for its last layers (so with its fusions:
    // a fused expansion shows 0 ms, its depthwise layer the time of both), or every
    // layer's value kept with `--unfused`.
    let leaves: Vec<String> = if args.iter().any(|a| a == "--unfused") {
        Vec::new()
    } else {
        let read: std::collections::HashSet<&str> =
            model.spec.layers.iter().flat_map(|l| l.inputs.iter().map(String::as_str)).collect();
        model.spec.layers.iter().filter(|l| !read.contains(l.name.as_str())).map(|l| l.name.clone()).collect()
    };
    let net = model.network(model.spec.input.height, model.spec.input.width, &leaves)?;
    if args.iter().any(|a| a == "--ab") {
        return fused_against_unfused(&model, &net, threads);
    }
    let layers = net.layers();
    let mut ws = net.workspace();
    for _ in 0..5 {
        net.forward(&mut ws, threads);
    }
    let n = 30;
    let mut whole = Vec::with_capacity(n);
    let mut inside = vec![Vec::with_capacity(n); layers.len()];
    for _ in 0..n {
        let t0 = Instant::now();
        for (i, times) in inside.iter_mut().enumerate() {
            let t = Instant::now();
            net.forward_layer(&mut ws, i, threads);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        whole.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    // Minimum over runs: the least disturbed one, on a shared machine.
    let alone: Vec<f64> = (0..layers.len())
        .map(|i| {
            (0..n)
                .map(|_| {
                    let t = Instant::now();
                    net.forward_layer(&mut ws, i, threads);
                    t.elapsed().as_secs_f64() * 1e3
                })
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let forward = median(&mut whole);
    let in_forward: Vec<f64> = inside.iter_mut().map(|v| median(v)).collect();
    if json {
        let rows: Vec<serde_json::Value> = layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                serde_json::json!({
                    "name": l.name, "kind": l.kind.to_string(), "shape": l.shape.to_string(),
                    "flops": l.flops, "in_forward_ms": in_forward[i], "alone_ms": alone[i],
                    "fused_into": l.fused_into, "kernel": l.kernel,
                })
            })
            .collect();
        let out = serde_json::json!({"threads": threads, "forward_ms": forward, "layers": rows});
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!("forward {forward:.2} ms (median of {n}), {:.1} GFLOP/s", net.flops() as f64 / forward / 1e6);
    println!("{:<12} {:<16} {:>12} {:>12} {:>10} {:>9}", "layer", "kind", "shape", "in forward", "alone", "GFLOP/s");
    for (i, l) in layers.iter().enumerate() {
        println!(
            "{:<12} {:<16} {:>12} {:>9.3} ms {:>7.3} ms {:>9.1}",
            l.name,
            l.kind,
            l.shape.to_string(),
            in_forward[i],
            alone[i],
            l.flops as f64 / in_forward[i] / 1e6
        );
    }
    Ok(())
}

/// `--ab`: the fused network against the same network with every value kept, forward
/// pass after forward pass in one process (on a shared machine, speed drifts by
/// seconds and by process; this compares like with like).
fn fused_against_unfused(
    model: &camal::cnn::Model,
    fused: &camal::cnn::Network,
    threads: usize,
) -> Result<(), Box<dyn std::error::Error>> {
    let unfused = model.network(model.spec.input.height, model.spec.input.width, &[])?;
    let (mut wf, mut wu) = (fused.workspace(), unfused.workspace());
    let (mut tf, mut tu) = (Vec::new(), Vec::new());
    for i in 0..400 {
        let t = Instant::now();
        fused.forward(&mut wf, threads);
        let a = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        unfused.forward(&mut wu, threads);
        let b = t.elapsed().as_secs_f64() * 1e3;
        if i >= 10 {
            tf.push(a);
            tu.push(b);
        }
    }
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let (mf, mu) = (min(&tf), min(&tu));
    let (df, du) = (median(&mut tf), median(&mut tu));
    println!("{threads} threads, 390 alternated passes: fused min {mf:.2} median {df:.2} ms, unfused min {mu:.2} median {du:.2} ms");
    println!("unfused / fused: {:.2}x (min), {:.2}x (median)", mu / mf, du / df);
    // Each expansion + depthwise pair alone, the two networks in turn.
    let layers = fused.layers();
    for i in 1..layers.len() {
        if layers[i - 1].fused_into.is_none() {
            continue;
        }
        let (mut a, mut b) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..200 {
            let t = Instant::now();
            fused.forward_layer(&mut wf, i - 1, threads);
            fused.forward_layer(&mut wf, i, threads);
            a = a.min(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            unfused.forward_layer(&mut wu, i - 1, threads);
            unfused.forward_layer(&mut wu, i, threads);
            b = b.min(t.elapsed().as_secs_f64() * 1e3);
        }
        println!(
            "{:<12} {:>12}  fused {a:.3} ms  unfused {b:.3} ms  {:.2}x",
            layers[i].name,
            layers[i].shape.to_string(),
            b / a
        );
    }
    Ok(())
}
