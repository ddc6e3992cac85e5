//! The CPU this build needs. An x86-64 build made for a higher level than the baseline
//! (`.cargo/config.toml` sets x86-64-v3) carries a check, compiled for the baseline
//! (`check.c`, an ELF constructor that runs before `main`), that refuses a CPU without
//! the build's features with a message naming what is missing, instead of dying on an
//! illegal instruction.

#[cfg(target_arch = "x86_64")]
extern "C" {
    fn camal_cpu_checked() -> i32;
}

/// Whether the CPU check ran (and passed: it ends the process otherwise). Calling it
/// from the binary also keeps the check linked in.
pub fn checked() -> bool {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a C function with no arguments that reads a static int.
    return unsafe { camal_cpu_checked() != 0 };
    #[cfg(not(target_arch = "x86_64"))]
    true
}

/// The environment variable that turns camal's own SIMD kernels off.
pub const KERNELS_VAR: &str = "CAMAL_KERNELS";

/// Whether camal's own SIMD kernels run (the depthwise, fused-expansion, transpose and
/// matching kernels). `CAMAL_KERNELS=portable` runs their portable fallbacks instead:
/// the tests run every kernel test that way too, and a user can rule a SIMD kernel out
/// when results look wrong. The GEMM crate dispatches on its own.
pub fn simd() -> bool {
    static SIMD: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *SIMD.get_or_init(|| std::env::var(KERNELS_VAR).map_or(true, |v| v != "portable"))
}

/// The kernels in use, as `camal bench` reports them.
pub fn kernels() -> &'static str {
    if !simd() {
        "portable (CAMAL_KERNELS=portable)"
    } else if cfg!(all(target_arch = "x86_64", target_feature = "avx2", target_feature = "fma")) {
        "AVX2 + FMA"
    } else if cfg!(all(target_arch = "x86_64", target_feature = "avx")) {
        "AVX"
    } else {
        "portable (this build has no AVX)"
    }
}

/// Runs the current test binary again with [`KERNELS_VAR`] set to `portable`, passing
/// it `args` (test filters, `--skip`), and returns how many tests passed; panics with
/// the child's output if any failed. For the tests that run the kernel tests on the
/// portable fallbacks.
#[doc(hidden)]
pub fn rerun_tests_on_portable_kernels(args: &[&str]) -> usize {
    let exe = std::env::current_exe().expect("the test binary's path");
    let out = std::process::Command::new(&exe)
        .args(args)
        .arg("--test-threads=2")
        .env(KERNELS_VAR, "portable")
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", exe.display()));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "tests on the portable kernels failed:\n{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // libtest's summary: "test result: ok. N passed; ..."
    text.lines()
        .filter_map(|l| l.strip_prefix("test result: ok. "))
        .filter_map(|l| l.split(' ').next()?.parse::<usize>().ok())
        .sum()
}

#[cfg(test)]
mod tests {
    #[test]
    fn kernel_unit_tests_pass_on_the_portable_kernels() {
        if !super::simd() {
            return;
        }
        // The transpose, the matching kernels (f16 and i8 rows), and what builds on
        // them: regions, the index's reranking and shards.
        let passed = super::rerun_tests_on_portable_kernels(&["simd::", "matcher::", "regions::", "index::"]);
        assert!(passed >= 12, "only {passed} unit tests ran on the portable kernels");
    }
}
