//! Per-layer forward times of a model (a profiling aid):
//! `cargo run --release --example layer_times [MODEL] [THREADS] [--json]`.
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

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let json = args.iter().any(|a| a == "--json");
    let mut pos = args.iter().filter(|a| !a.starts_with("--"));
    let model =
        camal::cnn::Model::open(pos.next().map(String::as_str).unwrap_or("default"), std::path::Path::new("."))?;
    let threads: usize = pos.next().and_then(|s| s.parse().ok()).unwrap_or(2);
    let net = model.network(model.spec.input.height, model.spec.input.width, &[])?;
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
