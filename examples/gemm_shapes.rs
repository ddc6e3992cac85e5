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
    println!("read bandwidth, 280 MB: {:.1} GB/s", read_bandwidth(280 << 20));
    let (m, n, k) = (600, 128, 672);
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; n * k];
    let mut c = vec![0f32; m * n];
    let flop = 2.0 * (m * n * k) as f64;
    time("vlad nt (rows x centers^T), all threads", flop, || camal::gemm::sgemm_nt(m, n, k, &a, &b, &mut c));
    time("vlad nn (centers pre-transposed), 2 thr", flop, || camal::gemm::sgemm(m, n, k, &a, &b, &mut c, 2));
    time("vlad nn, 1 thread", flop, || camal::gemm::sgemm(m, n, k, &a, &b, &mut c, 1));
    {
        // Batched matching: 256 queries (a column block of their 86016-wide rows)
        // against a widened, transposed block of references, as score_many runs it.
        let (m, lda) = (256, 86016);
        let a = vec![0.5f32; m * lda];
        for (n, k) in [(128, 2048), (256, 1024), (64, 8192)] {
            let b = vec![0.25f32; n * k];
            let mut c = vec![0f32; m * n];
            let flop = 2.0 * (m * n * k) as f64;
            for threads in [1, 2] {
                time(&format!("match block 256 x {n} x {k}, {threads} thr"), flop, || {
                    camal::gemm::sgemm_acc(m, n, k, &a, lda, &b, &mut c, threads)
                });
            }
        }
    }
    for (name, m, n, k) in [
        ("conv1 (96 x 3025 x 363)", 96, 3025, 363),
        ("conv2 group (128 x 729 x 1200)", 128, 729, 1200),
        ("conv3 (384 x 169 x 2304)", 384, 169, 2304),
        ("conv4 group (192 x 169 x 1728)", 192, 169, 1728),
        ("conv3 transposed (169 x 384 x 2304)", 169, 384, 2304),
        ("conv4 group transposed (169 x 192 x 1728)", 169, 192, 1728),
        ("conv1 transposed (3025 x 96 x 363)", 3025, 96, 363),
        ("conv2 group transposed (729 x 128 x 1200)", 729, 128, 1200),
        ("b9.expand 1x1 (672 x 196 x 112)", 672, 196, 112),
        ("square 1024", 1024, 1024, 1024),
    ] {
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; n * k];
        let mut c = vec![0f32; m * n];
        let flop = 2.0 * (m * n * k) as f64;
        for threads in [1, 2] {
            time(&format!("{name}, {threads} thr"), flop, || camal::gemm::sgemm(m, n, k, &a, &b, &mut c, threads));
        }
    }
}

/// Read bandwidth of one pass over `bytes`, split over rayon's threads.
#[allow(dead_code)]
fn read_bandwidth(bytes: usize) -> f64 {
    use rayon::prelude::*;
    let v = vec![1u64; bytes / 8];
    let mut best = f64::INFINITY;
    for _ in 0..10 {
        let t = Instant::now();
        let s: u64 = v.par_chunks(1 << 16).map(|c| c.iter().fold(0u64, |a, &b| a.wrapping_add(b))).sum();
        std::hint::black_box(s);
        best = best.min(t.elapsed().as_secs_f64());
    }
    bytes as f64 / best / 1e9
}
