//! Model-level behaviour: shapes per profile, determinism, save/load, weight import errors,
//! teacher copies, BatchNorm modes, classic NetVLAD / AnyLoc fitting.

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use std::collections::HashMap;
use viper_models::layers::BatchNorm;
use viper_models::profile::{Facet, FfnKind};
use viper_models::store::ParamStore;
use viper_models::weights::write_atomic;
use viper_models::{AggregatorKind, Mode, Model, ModelProfile};

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar()
        .unwrap()
}

#[test]
fn every_vgg_profile_gives_b_by_d_descriptors_and_its_feature_grid() {
    for name in ["paper", "cpu", "quick"] {
        let p = ModelProfile::load(name).unwrap();
        for agg in [AggregatorKind::Gem, AggregatorKind::NetVlad] {
            let m = Model::new(&p, agg, 0, DType::F32, &Device::Cpu).unwrap();
            // one image at the profile's own input size (paper: 64×80 to keep the test fast)
            let (h, w) = if name == "paper" {
                (64, 80)
            } else {
                (p.input_height, p.input_width)
            };
            let x = rand_tensor(&[1, 3, h, w], 1, DType::F32);
            let f = m.local_features(&x).unwrap();
            let (gh, gw) = if name == "paper" {
                (4, 5)
            } else {
                p.feature_grid()
            };
            assert_eq!(f.dims(), &[1, gh * gw, p.channels[4]], "{name}");
            let g = m.forward(&x, Mode::Eval).unwrap();
            assert_eq!(g.dims(), &[1, p.descriptor_dim], "{name}/{}", agg.name());
        }
    }
}

#[test]
fn bad_image_tensors_are_errors_not_panics() {
    let p = ModelProfile::load("quick").unwrap();
    let m = Model::new(&p, AggregatorKind::Gem, 0, DType::F32, &Device::Cpu).unwrap();
    let e = m
        .forward(&rand_tensor(&[1, 3, 8, 40], 1, DType::F32), Mode::Eval)
        .unwrap_err()
        .to_string();
    assert!(e.contains("8×40") && e.contains("16×16"), "{e}");
    let e = m
        .forward(&rand_tensor(&[1, 1, 32, 48], 1, DType::F32), Mode::Eval)
        .unwrap_err()
        .to_string();
    assert!(e.contains("3 channels"), "{e}");
    assert!(m
        .forward(&rand_tensor(&[3, 32, 48], 1, DType::F32), Mode::Eval)
        .is_err());
}

#[test]
fn parameter_shapes_follow_the_profile() {
    let p = ModelProfile::load("paper").unwrap();
    let m = Model::new(&p, AggregatorKind::Gem, 0, DType::F32, &Device::Cpu).unwrap();
    let shapes: HashMap<String, Vec<usize>> = m
        .named_tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dims().to_vec()))
        .collect();
    assert_eq!(shapes["features.0.weight"], vec![64, 3, 3, 3]);
    assert_eq!(shapes["features.34.weight"], vec![512, 512, 3, 3]);
    assert_eq!(shapes["aggregator.mlp.0.weight"], vec![1024, 512]);
    assert_eq!(shapes["aggregator.mlp.2.weight"], vec![1024, 1024]);
    // 16 convs × 2 + 2 linears × 2
    assert_eq!(shapes.len(), 36);
    // torchvision VGG-19 features: 20,024,384 parameters
    let n: usize = shapes
        .iter()
        .filter(|(k, _)| k.starts_with("features."))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!(n, 20_024_384);
    let m = Model::new(&p, AggregatorKind::NetVlad, 0, DType::F32, &Device::Cpu).unwrap();
    let shapes: HashMap<String, Vec<usize>> = m
        .named_tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dims().to_vec()))
        .collect();
    assert_eq!(shapes["aggregator.hidden1_weights"], vec![512 * 64, 1024]);
    assert_eq!(shapes["aggregator.cluster_weights2"], vec![1, 512, 64]);
    assert_eq!(shapes["aggregator.bn2.running_var"], vec![1024]);
}

#[test]
fn same_seed_same_model_other_seed_other_model() {
    let p = ModelProfile::load("quick").unwrap();
    let x = rand_tensor(&[2, 3, 32, 48], 3, DType::F32);
    let a = Model::new(&p, AggregatorKind::Gem, 7, DType::F32, &Device::Cpu)
        .unwrap()
        .forward(&x, Mode::Eval)
        .unwrap();
    let b = Model::new(&p, AggregatorKind::Gem, 7, DType::F32, &Device::Cpu)
        .unwrap()
        .forward(&x, Mode::Eval)
        .unwrap();
    let c = Model::new(&p, AggregatorKind::Gem, 8, DType::F32, &Device::Cpu)
        .unwrap()
        .forward(&x, Mode::Eval)
        .unwrap();
    assert_eq!(max_abs_diff(&a, &b), 0.0);
    assert!(max_abs_diff(&a, &c) > 1e-6);
}

#[test]
fn init_follows_torchvision_vgg_and_pytorch_linear() {
    let p = ModelProfile::load("cpu").unwrap();
    let m = Model::new(&p, AggregatorKind::Gem, 1, DType::F32, &Device::Cpu).unwrap();
    let named: HashMap<String, Tensor> = m.named_tensors().into_iter().collect();
    let values = |n: &str| named[n].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // conv4_1 (features.19) of cpu: 32 → 64, N(0, √(2/fan_out)), fan_out = 64·9 = 576 → sd 0.058926
    let w = values("features.19.weight");
    let n = w.len() as f32;
    let mean = w.iter().sum::<f32>() / n;
    let sd = (w.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n).sqrt();
    // 18432 samples: the sample sd is within ~1 % of 0.058926
    assert!(
        (sd - 0.058926).abs() < 0.002 && mean.abs() < 0.002,
        "sd {sd}, mean {mean}"
    );
    assert!(values("features.19.bias").iter().all(|&b| b == 0.0));
    // mlp.0 of cpu: Linear(64 → 256), PyTorch default U(±1/√64 = ±0.125)
    let w = values("aggregator.mlp.0.weight");
    assert!(w.iter().all(|v| v.abs() <= 0.125) && w.iter().any(|v| v.abs() > 0.12));
}

#[test]
fn save_then_load_gives_identical_descriptors() {
    let dir = tempfile::tempdir().unwrap();
    let p = ModelProfile::load("quick").unwrap();
    let x = rand_tensor(&[3, 3, 32, 48], 4, DType::F32);
    for agg in [
        AggregatorKind::Gem,
        AggregatorKind::GemLearnable,
        AggregatorKind::NetVlad,
        AggregatorKind::NetVladClassic,
    ] {
        let a = Model::new(&p, agg, 1, DType::F32, &Device::Cpu).unwrap();
        a.forward(&x, Mode::Train).unwrap(); // moves the BatchNorm running statistics
        let path = dir.path().join(format!("{}.safetensors", agg.name()));
        a.save(&path).unwrap();
        let again = dir.path().join("again.safetensors");
        a.save(&again).unwrap();
        assert!(
            std::fs::read(&path).unwrap() == std::fs::read(&again).unwrap(),
            "saving is deterministic"
        );
        let b = Model::new(&p, agg, 2, DType::F32, &Device::Cpu).unwrap();
        assert!(
            max_abs_diff(
                &a.forward(&x, Mode::Eval).unwrap(),
                &b.forward(&x, Mode::Eval).unwrap()
            ) > 0.0
        );
        b.load(&path).unwrap();
        assert_eq!(
            max_abs_diff(
                &a.forward(&x, Mode::Eval).unwrap(),
                &b.forward(&x, Mode::Eval).unwrap()
            ),
            0.0,
            "{}",
            agg.name()
        );
    }
    // a file of another aggregator is refused with a clear message
    let gem = Model::new(&p, AggregatorKind::Gem, 1, DType::F32, &Device::Cpu).unwrap();
    let err = gem
        .load(&dir.path().join("netvlad.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("netvlad") && err.contains("gem"), "{err}");
}

#[test]
fn netvlad_train_mode_updates_running_stats_eval_uses_them() {
    let p = ModelProfile::load("quick").unwrap();
    let m = Model::new(&p, AggregatorKind::NetVlad, 1, DType::F32, &Device::Cpu).unwrap();
    let x = rand_tensor(&[4, 3, 32, 48], 4, DType::F32);
    let stat = |m: &Model| {
        m.named_tensors()
            .into_iter()
            .find(|(n, _)| n == "aggregator.bn2.running_mean")
            .unwrap()
            .1
            .copy()
            .unwrap()
    };
    let before = stat(&m);
    let e1 = m.forward(&x, Mode::Eval).unwrap();
    assert_eq!(
        max_abs_diff(&before, &stat(&m)),
        0.0,
        "eval must not touch the statistics"
    );
    m.forward(&x, Mode::Train).unwrap();
    assert!(max_abs_diff(&before, &stat(&m)) > 0.0);
    assert!(max_abs_diff(&e1, &m.forward(&x, Mode::Eval).unwrap()) > 0.0);
}

#[test]
fn batchnorm_matches_pytorch_by_hand() {
    // x = [1, 3]: batch mean 2, biased var 1 → y = ±1/√(1+1e-5);
    // running_mean = 0.9·0 + 0.1·2 = 0.2; running_var = 0.9·1 + 0.1·2 (unbiased) = 1.1
    let store = ParamStore::new(0);
    let bn = BatchNorm::new(store.var_builder(DType::F64, &Device::Cpu), 1).unwrap();
    let x = Tensor::new(&[[1f64], [3.]], &Device::Cpu).unwrap();
    let y: Vec<f64> = bn
        .forward(&x, Mode::Train)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let s = 1.0 / (1.0f64 + 1e-5).sqrt();
    assert!((y[0] + s).abs() < 1e-12 && (y[1] - s).abs() < 1e-12);
    let get = |n: &str| {
        store
            .get(n)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[0]
    };
    assert!((get("running_mean") - 0.2).abs() < 1e-12);
    assert!((get("running_var") - 1.1).abs() < 1e-12);
    // eval: (x − 0.2)/√(1.1 + 1e-5) for x = 1
    let y: Vec<f64> = bn
        .forward(&x, Mode::Eval)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!((y[0] - 0.8 / (1.1f64 + 1e-5).sqrt()).abs() < 1e-12);
}

#[test]
fn frozen_copy_matches_and_has_no_gradient() {
    let p = ModelProfile::load("quick").unwrap();
    let m = Model::new(&p, AggregatorKind::NetVlad, 1, DType::F32, &Device::Cpu).unwrap();
    let x = rand_tensor(&[2, 3, 32, 48], 4, DType::F32);
    m.forward(&x, Mode::Train).unwrap();
    let t = m.frozen_copy().unwrap();
    assert!(t.trainable_vars().is_empty());
    assert_eq!(
        max_abs_diff(
            &m.forward(&x, Mode::Eval).unwrap(),
            &t.forward(&x, Mode::Eval).unwrap()
        ),
        0.0
    );
    // the copy is independent: changing the student leaves the teacher
    let (_, v) = m
        .trainable_vars()
        .into_iter()
        .find(|(n, _)| n == "features.0.weight")
        .unwrap();
    v.set(&(v.as_tensor() * 2.0).unwrap()).unwrap();
    assert!(
        max_abs_diff(
            &m.forward(&x, Mode::Eval).unwrap(),
            &t.forward(&x, Mode::Eval).unwrap()
        ) > 0.0
    );
    let loss = t.forward(&x, Mode::Eval).unwrap().sum_all().unwrap();
    assert!(loss
        .backward()
        .unwrap()
        .get(&t.named_tensors()[0].1)
        .is_none());
}

/// Writes a torchvision-style VGG-19 file for the `quick` widths (plus a classifier).
fn torchvision_file(
    path: &std::path::Path,
    p: &ModelProfile,
    corrupt: Option<&str>,
    drop: Option<&str>,
) {
    let m = Model::new(p, AggregatorKind::Gem, 5, DType::F32, &Device::Cpu).unwrap();
    let mut tensors: Vec<(String, Tensor)> = m
        .named_tensors()
        .into_iter()
        .filter(|(n, _)| n.starts_with("features.") && Some(n.as_str()) != drop)
        .collect();
    for (n, t) in tensors.iter_mut() {
        if Some(n.as_str()) == corrupt {
            *t = Tensor::zeros((7, 7), DType::F32, &Device::Cpu).unwrap();
        }
    }
    tensors.push((
        "classifier.0.weight".into(),
        Tensor::zeros((4, 3), DType::F32, &Device::Cpu).unwrap(),
    ));
    write_atomic(path, &tensors, HashMap::new()).unwrap();
}

#[test]
fn torchvision_import_loads_the_backbone_and_ignores_the_classifier() {
    let dir = tempfile::tempdir().unwrap();
    let p = ModelProfile::load("quick").unwrap();
    let path = dir.path().join("vgg19.safetensors");
    torchvision_file(&path, &p, None, None);
    let m = Model::new(&p, AggregatorKind::Gem, 9, DType::F32, &Device::Cpu).unwrap();
    let r = m.import_backbone(&path).unwrap();
    assert_eq!(r.loaded, 32);
    assert_eq!(r.ignored, vec!["classifier.0.weight".to_string()]);
    assert!(r.unexpected.is_empty());
    // the backbone now equals the seed-5 model's
    let src = Model::new(&p, AggregatorKind::Gem, 5, DType::F32, &Device::Cpu).unwrap();
    let x = rand_tensor(&[1, 3, 32, 48], 4, DType::F32);
    assert_eq!(
        max_abs_diff(
            &src.local_features(&x).unwrap(),
            &m.local_features(&x).unwrap()
        ),
        0.0
    );
}

#[test]
fn torchvision_import_names_a_wrong_shape_a_missing_tensor_and_a_bad_dtype() {
    let dir = tempfile::tempdir().unwrap();
    let p = ModelProfile::load("quick").unwrap();
    let m = Model::new(&p, AggregatorKind::Gem, 9, DType::F32, &Device::Cpu).unwrap();

    let path = dir.path().join("bad_shape.safetensors");
    torchvision_file(&path, &p, Some("features.21.weight"), None);
    let err = format!("{:#}", m.import_backbone(&path).unwrap_err());
    assert!(
        err.contains("features.21.weight")
            && err.contains("[7, 7]")
            && err.contains("[32, 32, 3, 3]"),
        "{err}"
    );

    let path = dir.path().join("missing.safetensors");
    torchvision_file(&path, &p, None, Some("features.34.bias"));
    let err = format!("{:#}", m.import_backbone(&path).unwrap_err());
    assert!(
        err.contains("missing") && err.contains("features.34.bias"),
        "{err}"
    );

    let path = dir.path().join("int.safetensors");
    let mut tensors: Vec<(String, Tensor)> = m
        .named_tensors()
        .into_iter()
        .filter(|(n, _)| n.starts_with("features."))
        .collect();
    tensors[0].1 = tensors[0].1.to_dtype(DType::U8).unwrap();
    let bytes = safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None).unwrap();
    std::fs::write(&path, bytes).unwrap();
    let err = format!("{:#}", m.import_backbone(&path).unwrap_err());
    assert!(
        err.contains("features.0.bias") && err.contains("dtype"),
        "{err}"
    );

    let path = dir.path().join("garbage.safetensors");
    std::fs::write(&path, b"not a file").unwrap();
    let err = format!("{:#}", m.import_backbone(&path).unwrap_err());
    assert!(err.contains("garbage.safetensors"), "{err}");
}

#[test]
fn classic_netvlad_init_from_features_sets_centroids_and_alpha() {
    let p = tiny_vgg([2, 3, 3, 4, 4], 3, 4, 2);
    let m = Model::new(
        &p,
        AggregatorKind::NetVladClassic,
        1,
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    // two directions in C = 4: e0-ish and e1-ish samples, 20 each
    let mut v = Vec::new();
    for i in 0..40 {
        let e = (i % 10) as f32 * 0.01;
        v.extend_from_slice(&if i < 20 {
            [1.0, e, 0.0, 0.0]
        } else {
            [e, 1.0, 0.0, 0.0]
        });
    }
    let samples = Tensor::from_vec(v, (40, 4), &Device::Cpu).unwrap();
    let alpha = m.fit_from_features(&samples, 3).unwrap();
    let named: HashMap<String, Tensor> = m.named_tensors().into_iter().collect();
    let c: Vec<Vec<f32>> = named["aggregator.centroids"].to_vec2().unwrap();
    let (a, b) = if c[0][0] > c[0][1] {
        (&c[0], &c[1])
    } else {
        (&c[1], &c[0])
    };
    // centroid of the e0 group: (1, mean e = 0.045, 0, 0) normalised ≈ (0.999, 0.045)
    assert!(
        a[0] > 0.99 && (a[1] - 0.045).abs() < 0.01 && b[1] > 0.99,
        "{c:?}"
    );
    // α = ln 100 / mean(top1 − top2) with both gaps ≈ 1 − 0.09 = 0.91 → α ≈ 5.06
    assert!(alpha > 4.5 && alpha < 5.6, "{alpha}");
    let w: Vec<Vec<f32>> = named["aggregator.conv.weight"]
        .reshape((2, 4))
        .unwrap()
        .to_vec2()
        .unwrap();
    let norm = |r: &Vec<f32>| r.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!(
        (norm(&w[0]) - alpha as f32).abs() < 1e-3,
        "rows of the assignment are α ĉ_k"
    );
}

#[test]
fn alpha_from_dots_by_hand() {
    // gaps 0.9 − 0.5 = 0.4 and 0.8 − 0.6 = 0.2, mean 0.3 → α = ln(100)/0.3 = 15.35057
    let dots = Tensor::new(&[[0.5f32, 0.9, 0.1], [0.8, 0.0, 0.6]], &Device::Cpu).unwrap();
    let a = viper_models::netvlad::alpha_from_dots(&dots).unwrap();
    assert!((a - 100f64.ln() / 0.3).abs() < 1e-4, "{a}");
}

#[test]
fn anyloc_vlad_by_hand() {
    let store = ParamStore::new(0);
    let h =
        viper_models::anyloc::AnyLocVlad::new(store.var_builder(DType::F32, &Device::Cpu), 2, 2)
            .unwrap();
    store
        .get("vocabulary")
        .unwrap()
        .set(&Tensor::new(&[[1f32, 0.], [0., 1.]], &Device::Cpu).unwrap())
        .unwrap();
    // x1 = (1,0) → word 0, residual 0; x2 = (0.6,0.8) → word 1, residual (0.6,−0.2)
    // intra-norm: (0.6,−0.2)/0.632456 = (0.948683, −0.316228); whole vector already unit
    let x = Tensor::new(&[[[1f32, 0.], [0.6, 0.8]]], &Device::Cpu).unwrap();
    let g: Vec<f32> = h
        .forward(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let want = [0.0, 0.0, 0.948683, -0.316228];
    for (a, b) in g.iter().zip(want) {
        assert!((a - b).abs() < 1e-5, "{g:?}");
    }
}

#[test]
fn anyloc_on_a_tiny_vit_fits_and_describes() {
    let mut p = tiny_vit(Facet::Value, FfnKind::Mlp);
    p.vit.as_mut().unwrap().trainable = false;
    let m = Model::new(&p, AggregatorKind::AnyLoc, 1, DType::F32, &Device::Cpu).unwrap();
    assert!(m.trainable_vars().is_empty());
    let x = rand_tensor(&[3, 3, 12, 16], 4, DType::F32);
    m.fit_from_features(&m.sample_local_features(&x, 8, 2).unwrap(), 3)
        .unwrap();
    let g = m.forward(&x, Mode::Eval).unwrap();
    assert_eq!(g.dims(), &[3, 3 * 8]);
    let norms: Vec<f32> = g.sqr().unwrap().sum(1).unwrap().to_vec1().unwrap();
    assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-5), "{norms:?}");
}

#[test]
fn dinov2_vits14_profile_has_the_hub_checkpoint_shapes() {
    let p = ModelProfile::load("dinov2-vits14").unwrap();
    let m = Model::new(&p, AggregatorKind::NetVlad, 0, DType::F32, &Device::Cpu).unwrap();
    let shapes: HashMap<String, Vec<usize>> = m
        .named_tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dims().to_vec()))
        .collect();
    // dinov2_vits14: D = 384, 518/14 = 37 → 1 + 37² = 1370 positions, MLP 4·384
    assert_eq!(shapes["pos_embed"], vec![1, 1370, 384]);
    assert_eq!(shapes["patch_embed.proj.weight"], vec![384, 3, 14, 14]);
    assert_eq!(shapes["blocks.8.mlp.fc1.weight"], vec![1536, 384]);
    // value facet of block 9: its qkv is built, its tail and later blocks are not
    assert_eq!(shapes["blocks.9.attn.qkv.weight"], vec![1152, 384]);
    assert!(
        !shapes.contains_key("blocks.9.mlp.fc1.weight")
            && !shapes.contains_key("blocks.10.norm1.weight")
    );
    // frozen backbone: only the aggregator trains
    assert!(m
        .trainable_vars()
        .iter()
        .all(|(n, _)| n.starts_with("aggregator.")));
    // 112×154 → 8×11 = 88 tokens of width 384
    let x = rand_tensor(&[1, 3, 112, 154], 1, DType::F32);
    assert_eq!(m.local_features(&x).unwrap().dims(), &[1, 88, 384]);
    assert_eq!(m.forward(&x, Mode::Eval).unwrap().dims(), &[1, 256]);
}
