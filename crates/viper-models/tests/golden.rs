//! Parity with PyTorch: tiny models whose weights, inputs and outputs were produced by
//! `fixtures/make_golden.py` (PyTorch 2.15, float64) following the reference code
//! (torchvision VGG-19, AirLoop GeM, PointNetVLAD's NetVLADLoupe incl. BatchNorm running
//! statistics, Nanne's NetVLAD, facebookresearch/dinov2's ViT with its bicubic
//! position-embedding interpolation on a non-square 3×4 patch grid).

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use serde_json::Value;
use viper_models::profile::{Facet, FfnKind};
use viper_models::{AggregatorKind, Mode, Model};

fn golden() -> Value {
    serde_json::from_str(include_str!("fixtures/golden.json")).unwrap()
}

fn tensor(v: &Value) -> Tensor {
    let shape: Vec<usize> = v["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    let data: Vec<f64> = v["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).unwrap()
}

/// Copy fixture params `prefix + name` into the model tensor `target_prefix + name`; every
/// model tensor must be covered.
fn load(m: &Model, g: &Value, prefix: &str, target_prefix: &str) {
    let params = g["params"].as_object().unwrap();
    let tensors = m.named_tensors();
    for (name, t) in &tensors {
        let key = if let Some(rest) = name.strip_prefix(target_prefix) {
            format!("{prefix}{rest}")
        } else {
            name.clone()
        };
        let key = if name.starts_with("features.") {
            name.clone()
        } else {
            key
        };
        let v = params
            .get(&key)
            .unwrap_or_else(|| panic!("fixture lacks {key} (for {name})"));
        candle_core::Var::from_tensor(t)
            .unwrap()
            .set(&tensor(v))
            .unwrap();
    }
}

fn assert_close(a: &Tensor, b: &Tensor, what: &str) {
    assert_eq!(a.dims(), b.dims(), "{what}: shape");
    let d: f64 = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert!(d < 1e-10, "{what}: max |Δ| = {d:e}");
}

#[test]
fn vgg_and_gem_match_pytorch() {
    let g = golden();
    let m = Model::new(
        &tiny_vgg([2, 3, 3, 4, 4], 5, 6, 3),
        AggregatorKind::Gem,
        0,
        DType::F64,
        &Device::Cpu,
    )
    .unwrap();
    load(&m, &g, "aggregator.", "aggregator.");
    let x = tensor(&g["inputs"]["images"]);
    let want = tensor(&g["outputs"]["vgg.features"])
        .flatten_from(2)
        .unwrap()
        .transpose(1, 2)
        .unwrap();
    assert_close(&m.local_features(&x).unwrap(), &want, "vgg features");
    assert_close(
        &m.forward(&x, Mode::Eval).unwrap(),
        &tensor(&g["outputs"]["gem"]),
        "gem",
    );
}

#[test]
fn netvlad_loupe_matches_pytorch_in_train_and_eval_mode() {
    let g = golden();
    let m = Model::new(
        &tiny_vgg([2, 3, 3, 4, 4], 5, 6, 3),
        AggregatorKind::NetVlad,
        0,
        DType::F64,
        &Device::Cpu,
    )
    .unwrap();
    load(&m, &g, "loupe.", "aggregator.");
    let x = tensor(&g["inputs"]["images"]);
    assert_close(
        &m.forward(&x, Mode::Train).unwrap(),
        &tensor(&g["outputs"]["loupe.train"]),
        "loupe train",
    );
    for (name, t) in m.named_tensors() {
        if let Some(stat) = name
            .strip_prefix("aggregator.")
            .filter(|s| s.contains("running"))
        {
            assert_close(
                &t,
                &tensor(&g["outputs"][format!("loupe.after.{stat}")]),
                &name,
            );
        }
    }
    assert_close(
        &m.forward(&x, Mode::Eval).unwrap(),
        &tensor(&g["outputs"]["loupe.eval"]),
        "loupe eval",
    );
}

#[test]
fn classic_netvlad_matches_pytorch() {
    let g = golden();
    let m = Model::new(
        &tiny_vgg([2, 3, 3, 4, 4], 5, 6, 3),
        AggregatorKind::NetVladClassic,
        0,
        DType::F64,
        &Device::Cpu,
    )
    .unwrap();
    load(&m, &g, "classic.", "aggregator.");
    let x = tensor(&g["inputs"]["images"]);
    assert_close(
        &m.forward(&x, Mode::Eval).unwrap(),
        &tensor(&g["outputs"]["classic"]),
        "classic netvlad",
    );
}

#[test]
fn dinov2_facets_match_pytorch_on_a_non_square_grid() {
    let g = golden();
    for (facet, key) in [(Facet::Token, "vit.token"), (Facet::Value, "vit.value")] {
        let m = Model::new(
            &tiny_vit(facet, FfnKind::Mlp),
            AggregatorKind::Gem,
            0,
            DType::F64,
            &Device::Cpu,
        )
        .unwrap();
        let params = g["params"].as_object().unwrap();
        for (name, t) in m
            .named_tensors()
            .into_iter()
            .filter(|(n, _)| !n.starts_with("aggregator."))
        {
            let v = params
                .get(&format!("vit.{name}"))
                .unwrap_or_else(|| panic!("fixture lacks vit.{name}"));
            candle_core::Var::from_tensor(&t)
                .unwrap()
                .set(&tensor(v))
                .unwrap();
        }
        let x = tensor(&g["inputs"]["vit_images"]);
        assert_close(
            &m.local_features(&x).unwrap(),
            &tensor(&g["outputs"][key]),
            key,
        );
    }
}
