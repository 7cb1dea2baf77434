//! `viper gpu-check` where no GPU can be used (here: a CPU build): a clear message, a non-zero
//! exit, and nothing checked or written (the check itself needs a GPU: docs/gpu.md).

use std::process::Command;

fn viper() -> Command {
    Command::new(env!("CARGO_BIN_EXE_viper"))
}

#[test]
#[cfg(not(feature = "cuda"))]
fn gpu_check_in_a_cpu_build_says_so_and_fails() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("report");
    let out = viper()
        .arg("gpu-check")
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("viper: error: gpu-check: this viper is a CPU build, nothing was checked")
            && err.contains("cargo xtask cuda-build"),
        "{err}"
    );
    assert!(
        !out_dir.exists(),
        "a failed check wrote {}",
        out_dir.display()
    );
}

#[test]
fn gpu_check_compares_a_gpu_with_the_cpu_only() {
    let out = viper()
        .args(["gpu-check", "--device", "cpu"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--device cuda or cuda:N"), "{err}");
}

#[test]
fn gpu_check_is_hidden_from_the_help() {
    let out = viper().arg("--help").output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && help.contains("train") && !help.contains("gpu-check"));
}
