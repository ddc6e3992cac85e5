//! Compiles the CPU check (src/cpu/check.c) of an x86-64 build for the x86-64 baseline,
//! told which CPU features the build assumes.

fn main() {
    println!("cargo:rerun-if-changed=src/cpu/check.c");
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var("CARGO_CFG_TARGET_ARCH").as_deref() != Ok("x86_64") {
        return;
    }
    let features = std::env::var("CARGO_CFG_TARGET_FEATURE").unwrap_or_default();
    let has = |f: &str| features.split(',').any(|x| x == f);
    let level = if has("avx512f") {
        "x86-64-v4 (AVX-512)"
    } else if has("avx2") {
        "x86-64-v3 (AVX2, FMA)"
    } else if has("sse4.2") {
        "x86-64-v2"
    } else {
        "x86-64"
    };
    cc::Build::new()
        .file("src/cpu/check.c")
        // Whatever target-cpu the crate is built for, the check itself must run on any
        // x86-64 CPU.
        .flag("-march=x86-64")
        .flag("-mtune=generic")
        .define("CAMAL_NEEDED", format!("\"{features}\"").as_str())
        .define("CAMAL_LEVEL", format!("\"{level}\"").as_str())
        .warnings(true)
        .compile("camal_cpu_check");
}
