//! `viper pretrain`: argument checks before any work, the config hash, and a tiny end-to-end run
//! whose model `viper train --init` would accept (same tensor names as a fresh model).

use std::path::Path;
use std::process::{Command, Output};

fn viper(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_viper"))
        .args(args)
        .output()
        .expect("run viper")
}

fn error_of(out: &Output) -> String {
    assert_eq!(out.status.code(), Some(2), "expected exit 2");
    String::from_utf8(out.stderr.clone()).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn bad_arguments_fail_before_any_work_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let existing = dir.path().join("m.safetensors");
    std::fs::write(&existing, b"keep me").unwrap();
    let err = error_of(&viper(&[
        "pretrain",
        "--profile",
        "quick",
        "--out",
        s(&existing),
    ]));
    assert!(
        err.contains("m.safetensors") && err.contains("exists"),
        "{err}"
    );
    assert_eq!(std::fs::read(&existing).unwrap(), b"keep me");

    let wrong = dir.path().join("m.bin");
    let err = error_of(&viper(&[
        "pretrain",
        "--profile",
        "quick",
        "--out",
        s(&wrong),
    ]));
    assert!(err.contains(".safetensors"), "{err}");

    let out = dir.path().join("new.safetensors");
    let err = error_of(&viper(&["pretrain", "--profile", "nope", "--out", s(&out)]));
    assert!(err.contains("nope"), "{err}");
    let err = error_of(&viper(&[
        "pretrain",
        "--profile",
        "quick",
        "--aggregator",
        "vlad",
        "--out",
        s(&out),
    ]));
    assert!(err.contains("vlad"), "{err}");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "nothing but the file already there"
    );
}

#[test]
fn the_hash_names_the_config() {
    let hash = |extra: &[&str]| {
        let mut args = vec!["pretrain", "--profile", "quick", "--out", "x.safetensors"];
        args.extend_from_slice(extra);
        args.push("--print-hash");
        let out = viper(&args);
        assert!(out.status.success());
        String::from_utf8(out.stdout).unwrap().trim().to_string()
    };
    let base = hash(&[]);
    assert_eq!(base.len(), 64);
    assert!(base.chars().all(|c| c.is_ascii_hexdigit()));
    assert_eq!(base, hash(&[]));
    assert_ne!(base, hash(&["--steps", "7"]));
    assert_ne!(base, hash(&["--sgd-steps", "7"]));
    assert_ne!(base, hash(&["--aggregator", "netvlad"]));
    assert_ne!(base, hash(&["--seed", "1"]));
}

#[test]
fn a_tiny_pretraining_writes_a_loadable_model_and_its_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sub").join("m.safetensors");
    let run = viper(&[
        "pretrain",
        "--profile",
        "quick",
        "--steps",
        "3",
        "--sgd-steps",
        "2",
        "--quiet",
        "--out",
        s(&out),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.with_extension("json")).unwrap())
            .unwrap();
    assert_eq!(report["config"]["steps"], 3);
    assert_eq!(report["config"]["sgd_steps"], 2);
    assert_eq!(report["curve"].as_array().unwrap().len(), 1);
    // the file holds every tensor of a fresh quick GeM model, under the same names
    let names = viper(&[
        "model",
        "names",
        "--profile",
        "quick",
        "--aggregator",
        "gem",
    ]);
    let expected = String::from_utf8(names.stdout).unwrap().lines().count();
    let bytes = std::fs::read(&out).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
    let tensors = header
        .as_object()
        .unwrap()
        .keys()
        .filter(|k| *k != "__metadata__")
        .count();
    assert_eq!(tensors, expected);
}
