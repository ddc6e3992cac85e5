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
