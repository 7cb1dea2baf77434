//! Time one forward and one forward+backward pass of a profile, to size profiles.
//!
//! `cargo run --release -p viper-models --example step_time -- PROFILE[,PROFILE…] [BATCH…]`
//! (profiles by name or TOML path; batches default to 12 and 28; aggregators from
//! `STEP_TIME_AGGREGATORS`, default `gem,netvlad`).

use candle_core::{DType, Device, Tensor};
use std::time::Instant;
use viper_models::{AggregatorKind, Mode, Model, ModelProfile};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let profiles = args.first().map(String::as_str).unwrap_or("quick,cpu");
    let batches: Vec<usize> = if args.len() > 1 {
        args[1..]
            .iter()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?
    } else {
        vec![12, 28]
    };
    for name in profiles.split(',') {
        let p = ModelProfile::load(name)?;
        let aggs = std::env::var("STEP_TIME_AGGREGATORS").unwrap_or_else(|_| "gem,netvlad".into());
        for agg in aggs.split(',') {
            let agg: AggregatorKind = agg.parse().map_err(anyhow::Error::msg)?;
            let m = Model::new(&p, agg, 0, DType::F32, &Device::Cpu)?;
            for &b in &batches {
                let x = Tensor::rand(
                    0f32,
                    1f32,
                    (b, 3, p.input_height, p.input_width),
                    &Device::Cpu,
                )?;
                m.forward(&x, Mode::Eval)?; // warm-up
                let t = Instant::now();
                m.forward(&x, Mode::Eval)?;
                let fwd = t.elapsed().as_secs_f64();
                let t = Instant::now();
                let g = m.forward(&x, Mode::Train)?;
                let grads = g.sqr()?.sum_all()?.backward()?;
                let step = t.elapsed().as_secs_f64();
                drop(grads);
                println!(
                    "{name:>8} {:>8} batch {b:>2}: forward {fwd:.3} s ({:.1} img/s), forward+backward {step:.3} s ({:.1} img/s)",
                    agg.name(),
                    b as f64 / fwd,
                    b as f64 / step
                );
            }
        }
    }
    Ok(())
}
