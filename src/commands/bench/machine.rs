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
pub(crate) fn peak_rss_mib() -> f64 {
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

/// The time a cache line takes to go from one core to another and back, in ns: two
/// threads on the first two CPUs this process may use hand a counter back and forth
/// (the median of 7 batches). It tells where a virtual machine's cores are: about 75 ns
/// where two share a last-level cache, 350-450 ns on this project's machine when the
/// host puts them on different ones, which it does for seconds to minutes at a time and
/// which slows multi-threaded passes by a third (every value one thread writes and the
/// other reads crosses between them), and about 30 ns when it makes them two hardware
/// threads of one core (a 2-thread pass then gains almost nothing). None with fewer
/// than two CPUs.
pub(crate) fn core_round_trip_ns() -> Option<f64> {
    use std::sync::atomic::{AtomicU64, Ordering};
    let cpus = allowed_cpus();
    if cpus.len() < 2 {
        return None;
    }
    const TRIPS: u64 = 20_000;
    let line = AtomicU64::new(0);
    let mut batches = Vec::new();
    let (first, second) = (cpus[0], cpus[1]);
    std::thread::scope(|s| {
        let line = &line;
        s.spawn(move || {
            pin_to(second);
            for i in 0..7 * TRIPS {
                while line.load(Ordering::Acquire) != 2 * i + 1 {
                    std::hint::spin_loop();
                }
                line.store(2 * i + 2, Ordering::Release);
            }
        });
        let batches = &mut batches;
        s.spawn(move || {
            pin_to(first);
            for b in 0..7 {
                let t = std::time::Instant::now();
                for i in b * TRIPS..(b + 1) * TRIPS {
                    line.store(2 * i + 1, Ordering::Release);
                    while line.load(Ordering::Acquire) != 2 * i + 2 {
                        std::hint::spin_loop();
                    }
                }
                batches.push(t.elapsed().as_secs_f64() * 1e9 / TRIPS as f64);
            }
        });
    });
    batches.sort_by(f64::total_cmp);
    Some(batches[batches.len() / 2])
}

/// The CPUs this process may run on (where the system does not say: as many as the
/// machine has, unnumbered).
fn allowed_cpus() -> Vec<usize> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: a zeroed cpu_set_t is a valid empty set, filled by the call.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        // SAFETY: the size passed is the set's own.
        if unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) } == 0 {
            // SAFETY: CPU_ISSET reads the set, for indices below its capacity.
            return (0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }).collect();
        }
    }
    (0..crate::pipeline::cores()).collect()
}

/// Pins the calling thread to `cpu` (where the system allows; elsewhere the scheduler
/// keeps two spinning threads apart anyway).
fn pin_to(cpu: usize) {
    #[cfg(target_os = "linux")]
    // SAFETY: a set holding `cpu` alone, passed with its own size, for this thread (0).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = cpu;
}
