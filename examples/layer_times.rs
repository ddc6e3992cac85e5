//! Per-layer forward times of a model (a profiling aid): `cargo run --release --example layer_times [MODEL] [THREADS]`.
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let model =
        camal::cnn::Model::open(args.get(1).map(String::as_str).unwrap_or("default"), std::path::Path::new("."))
            .unwrap();
    let threads: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2);
    let net = model.network(model.spec.input.height, model.spec.input.width, &[]).unwrap();
    let mut ws = net.workspace();
    for _ in 0..5 {
        net.forward(&mut ws, threads);
    }
    // Minimum over runs: the least disturbed one, on a shared machine.
    let n = 30;
    let min_ms = |f: &mut dyn FnMut()| {
        (0..n)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .fold(f64::INFINITY, f64::min)
    };
    let ms = min_ms(&mut || net.forward(&mut ws, threads));
    println!("forward {ms:.2} ms (min of {n}), {:.1} GFLOP/s", net.flops() as f64 / ms / 1e6);
    for (i, l) in net.layers().iter().enumerate() {
        let ms = min_ms(&mut || net.forward_layer(&mut ws, i, threads));
        println!(
            "{:<12} {:<16} {:>12} {:>8.3} ms {:>7.1} GFLOP/s",
            l.name,
            l.kind,
            l.shape.to_string(),
            ms,
            l.flops as f64 / ms / 1e6
        );
    }
}
