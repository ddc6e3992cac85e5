//! A build for x86-64-v3 (the default, `.cargo/config.toml`) run on an older CPU: it
//! must refuse with a message naming what is missing, never die on an illegal
//! instruction. The old CPU is QEMU's user-mode emulation of a Nehalem (SSE4.2, no
//! AVX); a Haswell (AVX2, FMA) runs it.
#![cfg(all(target_arch = "x86_64", target_feature = "avx2"))]

use std::process::Command;

fn qemu() -> Option<&'static str> {
    let ok = Command::new("qemu-x86_64").arg("--version").output().is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("skipped: qemu-x86_64 is not installed (apt-get install qemu-user; .ci/run does)");
    }
    ok.then_some("qemu-x86_64")
}

#[test]
fn an_older_cpu_is_refused_with_a_message() {
    let Some(qemu) = qemu() else { return };
    let out = Command::new(qemu).args(["-cpu", "Nehalem", env!("CARGO_BIN_EXE_camal"), "--version"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("built for x86-64-v3"), "{err}");
    for f in ["avx", "avx2", "fma", "f16c", "bmi2"] {
        assert!(err.split(['.', ',', ' ']).any(|w| w == f), "{f} not named as missing: {err}");
    }
    assert!(err.contains("remove .cargo/config.toml"), "{err}");
}

#[test]
fn a_cpu_with_the_build_features_runs_it() {
    let Some(qemu) = qemu() else { return };
    let out = Command::new(qemu).args(["-cpu", "Haswell", env!("CARGO_BIN_EXE_camal"), "--version"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("camal "));
}
