//! SGEMM throughput at the shapes camal uses (a profiling aid):
//! `cargo run --release --example gemm_shapes`.
use std::time::Instant;

fn time(label: &str, flop: f64, mut f: impl FnMut()) {
    f();
    let mut best = f64::INFINITY;
    for _ in 0..200 {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!("{label:<40} {:8.3} ms  {:6.1} GFLOP/s (best of 200)", best * 1e3, flop / best / 1e9);
}

fn main() {
    let (m, n, k) = (600, 128, 672);
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; n * k];
    let mut c = vec![0f32; m * n];
    let flop = 2.0 * (m * n * k) as f64;
    time("vlad nt (rows x centers^T), all threads", flop, || camal::gemm::sgemm_nt(m, n, k, &a, &b, &mut c));
    time("vlad nn (centers pre-transposed), 2 thr", flop, || camal::gemm::sgemm(m, n, k, &a, &b, &mut c, 2));
    time("vlad nn, 1 thread", flop, || camal::gemm::sgemm(m, n, k, &a, &b, &mut c, 1));
    let mut ct = vec![0f32; m * n];
    time("vlad transposed product (centers x rows^T)", flop, || camal::gemm::sgemm(n, m, k, &b, &a, &mut ct, 2));
}
