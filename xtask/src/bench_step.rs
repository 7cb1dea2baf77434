//! `cargo xtask bench-train --profile P`: times a real training step of a model profile, the
//! step the trainer takes (issue 7), for both aggregators and both tuple sizes.
//!
//! A step: forward of B images in train mode → triplet loss on cosine similarity with the
//! batch laid out as [anchors | positives | negatives] (4 anchors; B = 12 is AirLoop's 4×(1+1+1),
//! B = 28 is VIPeR's 4×(1+1+5)), random mining → backward → SGD with momentum over every
//! trainable variable. Regularizer terms and the teacher forward are not included: their
//! overhead is measured per term by `cargo bench -p viper-regularizers`.
//! Compare with `python3 tests/torch_vgg_step.py --profile P` (the GeM head in PyTorch).

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::Optimizer;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Uniform};
use std::time::Instant;
use viper_mining::RandomMiner;
use viper_models::{AggregatorKind, Mode, Model, ModelProfile};
use viper_runner::method::TripletShape;
use viper_runner::optim::{SgdConfig, SgdMomentum};
use viper_runner::trainer::triplet_loss;

use crate::bench_train::median;

/// (images, negatives per anchor) of the two timed tuple layouts, 4 anchors and 1 positive each.
const LAYOUTS: [(usize, usize); 2] = [(12, 1), (28, 5)];

/// Times `steps` steps after `warmup` for every (aggregator, layout) and prints one line each.
pub fn run(profile_name: &str, threads: usize, steps: usize, warmup: usize) -> Result<()> {
    let profile = ModelProfile::load(profile_name)
        .with_context(|| format!("loading model profile {profile_name}"))?;
    let (h, w) = (profile.input_height, profile.input_width);
    println!(
        "bench-train --profile {profile_name}: input 3x{h}x{w}, {threads} threads, median of {steps} steps after {warmup} warm-up"
    );
    println!(
        "step = forward (train mode) + triplet loss + backward + SGD momentum; no regularizer"
    );
    for aggregator in [AggregatorKind::Gem, AggregatorKind::NetVlad] {
        for (batch, negatives) in LAYOUTS {
            let shape = TripletShape {
                anchors: 4,
                positives: 1,
                negatives,
                margin: 1.0,
                require_distinct_candidates: true,
            };
            let t = time_steps(&profile, aggregator, batch, shape, steps, warmup)?;
            println!(
                "  {:<8} batch {batch:>2}: median step {:.3} s, {:.1} images/s (forward+loss {:.3} s, backward {:.3} s, update {:.3} s)",
                aggregator.name(),
                t.step,
                batch as f64 / t.step,
                t.forward,
                t.backward,
                t.update
            );
        }
    }
    Ok(())
}

fn time_steps(
    profile: &ModelProfile,
    aggregator: AggregatorKind,
    batch: usize,
    shape: TripletShape,
    steps: usize,
    warmup: usize,
) -> Result<StepTimes> {
    let dev = Device::Cpu;
    let model = Model::new(profile, aggregator, 0, DType::F32, &dev)?;
    let vars: Vec<_> = model.trainable_vars().into_iter().map(|(_, v)| v).collect();
    let mut optimizer = SgdMomentum::new(
        vars,
        SgdConfig {
            lr: 0.002,
            momentum: 0.9,
            dampening: 0.0,
            weight_decay: 0.0,
            nesterov: false,
            max_grad_norm: None,
        },
    )?;
    let mut miner = RandomMiner::new(0);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let unit = Uniform::new(0.0f32, 1.0)?;
    let n = batch * 3 * profile.input_height * profile.input_width;
    let x: Vec<f32> = (0..n).map(|_| unit.sample(&mut rng)).collect();
    let images = Tensor::from_vec(
        x,
        (batch, 3, profile.input_height, profile.input_width),
        &dev,
    )?;
    let mut phases: [Vec<f64>; 4] = Default::default();
    for step in 0..warmup + steps {
        let t0 = Instant::now();
        let descriptors = model.forward(&images, Mode::Train)?;
        let loss = triplet_loss(&descriptors, &shape, &mut miner)?;
        loss.loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let grads = loss.loss.backward()?;
        let t2 = Instant::now();
        optimizer.step(&grads)?;
        let t3 = Instant::now();
        if step >= warmup {
            let spans = [t3 - t0, t1 - t0, t2 - t1, t3 - t2];
            for (phase, span) in phases.iter_mut().zip(spans) {
                phase.push(span.as_secs_f64());
            }
        }
    }
    let [mut total, mut forward, mut backward, mut update] = phases;
    Ok(StepTimes {
        step: median(&mut total),
        forward: median(&mut forward),
        backward: median(&mut backward),
        update: median(&mut update),
    })
}

/// Medians of a step and of its phases, in seconds.
struct StepTimes {
    step: f64,
    /// Forward and loss.
    forward: f64,
    backward: f64,
    /// Optimizer update.
    update: f64,
}
