//! `viper model import` end to end on the committed fixtures of `fixtures/import/`
//! (make_fixtures.py: checkpoints written by PyTorch as the reference code writes them, and
//! PyTorch's descriptors of three images with those models).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use viper_runner::npy::read_f32;

/// Largest |ours − torch| allowed, relative to the largest |torch| of the model's descriptors.
const REL_TOL: f64 = 1e-4;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/import")
}

fn fixture(name: &str) -> String {
    fixtures().join(name).to_str().unwrap().to_string()
}

fn viper(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_viper"))
        .args(args)
        .output()
        .expect("run viper")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "viper failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stderr.clone()).unwrap()
}

fn fails(out: &Output) -> String {
    assert_eq!(out.status.code(), Some(2), "expected exit 2");
    String::from_utf8(out.stderr.clone()).unwrap()
}

fn import(source: &str, file: &str, aggregator: &str, out: &Path) -> Output {
    viper(&[
        "model",
        "import",
        "--from",
        source,
        file,
        "--aggregator",
        aggregator,
        "--profile",
        &fixture("tiny.toml"),
        "--out",
        out.to_str().unwrap(),
    ])
}

fn expected(aggregator: &str) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(fixtures().join("expected.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    serde_json::from_value(v[aggregator].clone()).unwrap()
}

/// Import `file`, describe the fixture images with the result and compare with torch's
/// descriptors; returns the largest relative error.
fn matches_torch(source: &str, file: &str, aggregator: &str) -> f64 {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.safetensors");
    let log = ok(&import(source, &fixture(file), aggregator, &model));
    assert!(log.contains("imported"), "{log}");
    let npy = dir.path().join("d.npy");
    ok(&viper(&[
        "describe",
        "--profile",
        &fixture("tiny.toml"),
        "--aggregator",
        aggregator,
        "--weights",
        model.to_str().unwrap(),
        "--images",
        &fixture("images"),
        "--out",
        npy.to_str().unwrap(),
    ]));
    let ours = read_f32(&npy).unwrap();
    let torch = expected(aggregator);
    assert_eq!((ours.rows, ours.cols), (torch.len(), torch[0].len()));
    let scale = torch.iter().flatten().fold(0f64, |m, v| m.max(v.abs()));
    let mut worst = 0f64;
    for (i, row) in torch.iter().enumerate() {
        for (j, t) in row.iter().enumerate() {
            let d = (ours.data[i * ours.cols + j] as f64 - t).abs() / scale;
            worst = worst.max(d);
        }
    }
    eprintln!("{file}: largest relative difference to torch {worst:.2e}");
    assert!(worst < REL_TOL, "{file}: {worst:e} ≥ {REL_TOL:e}");
    worst
}

#[test]
fn airloop_gem_state_dict_gives_torchs_descriptors() {
    matches_torch("airloop", "airloop_gem.pth", "gem");
}

#[test]
fn viper_netvlad_checkpoint_dict_with_module_prefix_gives_torchs_descriptors() {
    matches_torch("viper-official", "viper_netvlad.pth", "netvlad");
    let dir = tempfile::tempdir().unwrap();
    let log = ok(&import(
        "viper-official",
        &fixture("viper_netvlad.pth"),
        "netvlad",
        &dir.path().join("m.safetensors"),
    ));
    assert!(
        log.contains("entry 'model'") && log.contains("module."),
        "{log}"
    );
}

#[test]
fn every_missing_unmatched_and_misshaped_tensor_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    let err = fails(&import("airloop", &fixture("broken_gem.pth"), "gem", &out));
    assert!(err.contains("broken_gem.pth"), "{err}");
    for name in [
        "missing from the file (2): features.0.bias [4], global_desc.whiten.2.weight [16, 16]",
        "matching nothing in the model (1): global_desc.extra",
        "wrong shape (1): global_desc.whiten.0.bias is [3], the model's aggregator.mlp.0.bias is [16]",
    ] {
        assert!(err.contains(name), "{name} not in: {err}");
    }
    assert!(!out.exists());
}

#[test]
fn wrong_head_and_wrong_widths_are_explained() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    // a NetVLAD checkpoint read as GeM: every Loupe tensor is listed, with the hint
    let err = fails(&import(
        "viper-official",
        &fixture("viper_netvlad.pth"),
        "gem",
        &out,
    ));
    for name in [
        "global_desc.cluster_weights,",
        "global_desc.hidden1_weights",
        "global_desc.bn2.running_var",
        "global_desc.whiten.0.weight [16, 8]",
        "use --aggregator netvlad",
    ] {
        assert!(err.contains(name), "{name} not in: {err}");
    }
    // AirLoop has no NetVLAD
    let err = fails(&import(
        "airloop",
        &fixture("airloop_gem.pth"),
        "netvlad",
        &out,
    ));
    assert!(err.contains("AirLoop has no NetVLAD"), "{err}");
    // the quick profile's widths: every convolution is a shape mismatch, each named
    let err = fails(&viper(&[
        "model",
        "import",
        "--from",
        "airloop",
        &fixture("airloop_gem.pth"),
        "--aggregator",
        "gem",
        "--profile",
        "quick",
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(err.contains("wrong shape (32)"), "{err}");
    assert!(
        err.contains(
            "features.34.weight is [8, 8, 3, 3], the model's features.34.weight is [32, 32, 3, 3]"
        ),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn a_file_that_is_not_a_pth_checkpoint_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    let err = fails(&import("airloop", &fixture("tiny.toml"), "gem", &out));
    assert!(
        err.contains("tiny.toml") && err.contains("not a PyTorch .pth checkpoint"),
        "{err}"
    );
    let err = fails(&import("airloop", &fixture("no-such.pth"), "gem", &out));
    assert!(err.contains("no-such.pth"), "{err}");
    let err = fails(&import(
        "torchvision",
        &fixture("airloop_gem.pth"),
        "gem",
        &out,
    ));
    assert!(err.contains("unknown source 'torchvision'"), "{err}");
    assert!(!out.exists());
}
