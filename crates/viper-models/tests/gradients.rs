//! Guards against silent autograd gaps (candle 0.11.1 drops gradients of fused LayerNorm
//! and softmax_last_dim and mis-scales max_pool2d): every trainable tensor must get a
//! finite, non-zero gradient, and gradients must match f64 finite differences.

mod common;

use candle_core::{DType, Device, Var};
use common::*;
use viper_models::gem::GemHead;
use viper_models::netvlad::{NetVladClassic, NetVladLoupe};
use viper_models::profile::{Facet, FfnKind};
use viper_models::store::ParamStore;
use viper_models::{AggregatorKind, Mode, Model, ModelProfile};

const TRAINABLE_AGGREGATORS: [AggregatorKind; 4] = [
    AggregatorKind::Gem,
    AggregatorKind::GemLearnable,
    AggregatorKind::NetVlad,
    AggregatorKind::NetVladClassic,
];

#[test]
fn every_profile_topology_gets_finite_gradients_everywhere() {
    for name in ["paper", "cpu", "quick"] {
        let p = ModelProfile::load(name).unwrap();
        // the profile's widths and dims at a tiny 32×32 input
        let tiny = tiny_vgg(
            p.channels,
            p.descriptor_dim,
            p.mlp_hidden,
            p.netvlad_clusters,
        );
        for agg in TRAINABLE_AGGREGATORS {
            let m = Model::new(&tiny, agg, 1, DType::F32, &Device::Cpu).unwrap();
            let x = rand_tensor(&[2, 3, 32, 32], 5, DType::F32);
            let loss = weighted_loss(&m.forward(&x, Mode::Train).unwrap(), 6);
            let vars = m.trainable_vars();
            // 16 convs × (weight, bias) + the head
            assert!(
                vars.iter()
                    .filter(|(n, _)| n.starts_with("features."))
                    .count()
                    == 32
            );
            assert_all_gradients(&loss, &vars, &format!("{name}/{}", agg.name()));
        }
    }
}

#[test]
fn trainable_vit_gets_finite_gradients_everywhere() {
    for (facet, ffn) in [
        (Facet::Token, FfnKind::Mlp),
        (Facet::Value, FfnKind::Swiglu),
        (Facet::Key, FfnKind::Mlp),
    ] {
        let p = tiny_vit(facet, ffn);
        for agg in [AggregatorKind::Gem, AggregatorKind::NetVlad] {
            let m = Model::new(&p, agg, 2, DType::F32, &Device::Cpu).unwrap();
            let x = rand_tensor(&[2, 3, 12, 16], 7, DType::F32);
            let loss = weighted_loss(&m.forward(&x, Mode::Train).unwrap(), 8);
            let vars = m.trainable_vars();
            assert!(vars.iter().any(|(n, _)| n == "blocks.0.norm1.weight"));
            assert_all_gradients(
                &loss,
                &vars,
                &format!("vit {facet:?}/{ffn:?}/{}", agg.name()),
            );
        }
    }
}

#[test]
fn frozen_vit_trains_only_the_aggregator() {
    let mut p = tiny_vit(Facet::Value, FfnKind::Mlp);
    p.vit.as_mut().unwrap().trainable = false;
    let m = Model::new(&p, AggregatorKind::NetVlad, 2, DType::F32, &Device::Cpu).unwrap();
    let vars = m.trainable_vars();
    assert!(!vars.is_empty() && vars.iter().all(|(n, _)| n.starts_with("aggregator.")));
    let loss = weighted_loss(
        &m.forward(&rand_tensor(&[2, 3, 12, 16], 7, DType::F32), Mode::Train)
            .unwrap(),
        8,
    );
    assert_all_gradients(&loss, &vars, "frozen vit");
}

/// A tiny full model in f64: all 16 convs, 4 pools, the aggregator and its head.
#[test]
fn full_model_gradients_match_finite_differences() {
    let p = tiny_vgg([2, 3, 3, 4, 4], 3, 4, 3);
    for agg in TRAINABLE_AGGREGATORS {
        let m = Model::new(&p, agg, 3, DType::F64, &Device::Cpu).unwrap();
        let x = rand_tensor(&[2, 3, 32, 32], 11, DType::F64);
        // The VGG init has zero biases: a conv over dead (all-zero) inputs is then exactly 0
        // before its ReLU, a kink where no finite difference agrees with any gradient.
        // Random biases keep every pre-activation off the kink.
        for (i, (name, v)) in m.trainable_vars().into_iter().enumerate() {
            if name.starts_with("features.") && name.ends_with(".bias") {
                v.set(
                    &((rand_tensor(v.dims(), 100 + i as u64, DType::F64) - 0.5).unwrap() * 0.2)
                        .unwrap(),
                )
                .unwrap();
            }
        }
        if agg == AggregatorKind::NetVladClassic {
            m.fit_from_features(&m.sample_local_features(&x, 4, 1).unwrap(), 2)
                .unwrap();
        }
        let loss = || weighted_loss(&m.forward(&x, Mode::Train).unwrap(), 12);
        let n = check_gradients(&loss, &m.trainable_vars(), 2, 1e-4);
        assert!(n >= 32, "{}: only {n} coordinates checked", agg.name());
    }
}

#[test]
fn vit_gradients_match_finite_differences() {
    let p = tiny_vit(Facet::Token, FfnKind::Mlp);
    let m = Model::new(&p, AggregatorKind::Gem, 4, DType::F64, &Device::Cpu).unwrap();
    let x = rand_tensor(&[2, 3, 12, 16], 13, DType::F64);
    let loss = || weighted_loss(&m.forward(&x, Mode::Train).unwrap(), 14);
    check_gradients(&loss, &m.trainable_vars(), 2, 1e-4);
}

/// A head's forward on local features B×N×C.
type HeadFn = Box<dyn Fn(&candle_core::Tensor) -> candle_core::Tensor>;

/// Heads alone, with the gradient with respect to their input features too.
fn head_check(build: &dyn Fn(&ParamStore) -> HeadFn, positive: bool) {
    let store = ParamStore::new(21);
    let f = build(&store);
    let x = rand_tensor(&[3, 5, 4], 22, DType::F64);
    let x = if positive { x } else { (x - 0.5).unwrap() };
    let x = Var::from_tensor(&x).unwrap();
    let mut vars: Vec<(String, Var)> = store
        .vars()
        .into_iter()
        .filter(|(n, _)| !viper_models::store::is_buffer(n))
        .collect();
    vars.push(("input".into(), x.clone()));
    let loss = || weighted_loss(&f(x.as_tensor()), 23);
    check_gradients(&loss, &vars, 4, 1e-4);
}

#[test]
fn gem_heads_match_finite_differences() {
    for learnable in [false, true] {
        // signed inputs exercise the signed cube root (AirLoop) and the 1e-6 clamp (learnable p)
        for positive in [true, false] {
            head_check(
                &|s| {
                    let h =
                        GemHead::new(s.var_builder(DType::F64, &Device::Cpu), 4, 6, 3, learnable)
                            .unwrap();
                    Box::new(move |x| h.forward(x).unwrap())
                },
                positive,
            );
        }
    }
}

#[test]
fn mlp_of_the_gem_head_matches_finite_differences() {
    // pooled input fed straight to the MLP: a single position makes GeM the identity on x ≥ 0
    let store = ParamStore::new(31);
    let h = GemHead::new(store.var_builder(DType::F64, &Device::Cpu), 4, 6, 3, false).unwrap();
    let x = Var::from_tensor(&rand_tensor(&[3, 1, 4], 32, DType::F64)).unwrap();
    let pooled = h.pool(x.as_tensor()).unwrap();
    let diff = (pooled - x.as_tensor().squeeze(1).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    assert!(diff.to_scalar::<f64>().unwrap() < 1e-12);
    let mut vars = store.vars();
    vars.push(("input".into(), x.clone()));
    check_gradients(
        &|| weighted_loss(&h.forward(x.as_tensor()).unwrap(), 33),
        &vars,
        6,
        1e-4,
    );
}

#[test]
fn netvlad_heads_match_finite_differences() {
    for normalize in [false, true] {
        head_check(
            &|s| {
                let h =
                    NetVladLoupe::new(s.var_builder(DType::F64, &Device::Cpu), 4, 3, 5, normalize)
                        .unwrap();
                Box::new(move |x| h.forward(x, Mode::Train).unwrap())
            },
            false,
        );
    }
    head_check(
        &|s| {
            let h = NetVladClassic::new(s.var_builder(DType::F64, &Device::Cpu), 4, 3, 5).unwrap();
            Box::new(move |x| h.forward(x).unwrap())
        },
        false,
    );
}
