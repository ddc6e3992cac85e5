//! Machine probes: the peaks the per-model figures are shares of (SGEMM throughput,
//! memory read bandwidth) and what /proc says about the CPU and this process. A peak is
//! the best of several runs: on a shared machine the least disturbed run is the one
//! that shows what the hardware can do.

use super::time_ms;

/// Process CPU time (user + system) in seconds, from /proc (0 where unavailable).
pub(super) fn cpu_seconds() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else { return 0.0 };
    // Fields after the command name (which may hold spaces) start after ')'.
    let rest = s.rsplit_once(')').map(|r| r.1).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = 100.0; // USER_HZ on Linux
    let get = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (get(11) + get(12)) / ticks
}

/// Peak resident memory of this process in MiB (VmHWM).
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(0.0)
}

pub(super) fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// SGEMM throughput in GFLOP/s on n x n matrices with the crate's kernel: the best
/// of several runs (a peak is what the machine can do, and on a shared machine the
/// least disturbed run shows it).
pub(super) fn sgemm_gflops(n: usize, threads: usize) -> f64 {
    let a: Vec<f32> = (0..n * n).map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.01).collect();
    let b = a.clone();
    let mut c = vec![0.0f32; n * n];
    let s = time_ms(|| crate::cnn::ops::sgemm(n, n, n, &a, &b, &mut c, threads), 1, 9);
    2.0 * (n * n * n) as f64 / (s.min * 1e6)
}

/// Read bandwidth (GB/s) of a pass over `bytes`, split over all threads: the best of
/// several passes.
pub(super) fn read_bandwidth(bytes: usize) -> f64 {
    let v = vec![1u64; bytes / 8];
    let s = time_ms(
        || {
            use rayon::prelude::*;
            let sum: u64 = v.par_chunks(1 << 16).map(|c| c.iter().fold(0u64, |a, &b| a.wrapping_add(b))).sum();
            std::hint::black_box(sum);
        },
        1,
        7,
    );
    bytes as f64 / (s.min * 1e6)
}
