//! `cargo xtask bench-train --profile P`: times a real training step of a model profile, the
//! step the trainer takes (issue 7), for both aggregators and both tuple sizes.
//!
//! A step: forward of B images in train mode → triplet loss on cosine similarity with the
//! batch laid out as [anchors | positives | negatives] (4 anchors; B = 12 is AirLoop's 4×(1+1+1),
//! B = 28 is VIPeR's 4×(1+1+5)), random mining → backward → SGD with momentum over every
//! trainable variable. Regularizer terms and the teacher forward are not included: their
//! overhead is measured per term by `cargo bench -p viper-regularizers`, and a method's whole
//! step (teacher and terms included) by `--method M` (`bench_method.rs`).
//! Compare with `python3 tests/torch_vgg_step.py --profile P` (the GeM head in PyTorch).
//! The step is `viper_runner::gpu_check::time_step`, which `viper gpu-check` also times on a GPU.

use anyhow::{Context, Result};
use candle_core::Device;
use viper_models::{AggregatorKind, ModelProfile};
use viper_runner::gpu_check::{time_step, STEP_LAYOUTS};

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
        for (batch, negatives) in STEP_LAYOUTS {
            let t = time_step(
                &profile,
                aggregator,
                batch,
                negatives,
                &Device::Cpu,
                steps,
                warmup,
            )?;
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
