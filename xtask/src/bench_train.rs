//! `cargo xtask bench-train`: times one VGG-19 training step on the CPU, stock candle against
//! the `viper-kernels` custom ops (issue 7).
//!
//! The reference case (no arguments): VGG-19 `conv1_1 … conv5_4` + ReLU (16 convs, 4 max-pools,
//! no pool5), batch 8, 3×120×160, every layer trainable, loss = mean of the squared feature
//! map, 2 threads. A step is forward + backward + a plain SGD update. FLOPs are counted for
//! the convolutions only, 2 per multiply-add; the step is counted as 3× the forward (forward,
//! input gradient, weight gradient), the usual convention. Compare with
//! `python3 tests/torch_vgg_step.py` (PyTorch, same network, same threads).

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};
use std::path::PathBuf;
use std::time::Instant;
use viper_kernels::ConvParams;

/// VGG-19 feature widths up to conv5_4; 0 marks a 2×2 max-pool.
const VGG19_TO_CONV5_4: &[usize] = &[
    64, 64, 0, 128, 128, 0, 256, 256, 256, 256, 0, 512, 512, 512, 512, 0, 512, 512, 512, 512,
];

/// Which implementation of conv / bias+ReLU / max-pool to time.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum Impl {
    /// candle 0.11's own `conv2d`, `broadcast_add`, `relu`, `max_pool2d` (whose gradient is
    /// 1/4 too small; its cost is what is measured here).
    Candle,
    /// `viper-kernels` custom ops.
    Kernels,
}

/// Arguments of `cargo xtask bench-train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Implementation to time.
    #[arg(long = "impl", value_enum, default_value = "kernels")]
    implementation: Impl,
    /// Images per step.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Input height.
    #[arg(long, default_value_t = 120)]
    height: usize,
    /// Input width.
    #[arg(long, default_value_t = 160)]
    width: usize,
    /// Worker threads (rayon pool and candle's GEMM).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Timed steps (the median is reported).
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Untimed warm-up steps.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// Time a real training step of this model profile instead (paper, cpu, quick or a TOML
    /// path): GeM and NetVLAD, 12 and 28 images; `--batch/--height/--width/--impl` are ignored.
    #[arg(long)]
    pub(crate) profile: Option<String>,
    /// With --profile: time the trainer's real step of this method (finetune, airloop, viper, …
    /// or a .toml file) from its second environment on, both aggregators, and one evaluation;
    /// then the same in PyTorch (tests/torch_method_step.py) when torch is importable.
    #[arg(long, requires = "profile")]
    pub(crate) method: Option<String>,
    /// Python interpreter for the PyTorch side of --method (default: python3 from PATH).
    #[arg(long, requires = "method")]
    pub(crate) python: Option<PathBuf>,
    /// Frames of the timed evaluation (--method); a test environment of the cpu benchmark's
    /// synthetic RobotCar has 300.
    #[arg(long, default_value_t = 300)]
    pub(crate) eval_frames: usize,
    /// Timed evaluations (--method; the median is reported).
    #[arg(long, default_value_t = 3)]
    pub(crate) eval_repeats: usize,
}

struct Layer {
    w: Var,
    b: Var,
}

fn build(rng: &mut ChaCha8Rng) -> Result<Vec<Option<Layer>>> {
    let mut c_in = 3;
    let mut layers = Vec::new();
    for &c_out in VGG19_TO_CONV5_4 {
        if c_out == 0 {
            layers.push(None);
            continue;
        }
        // He init: N(0, 2 / fan_in)
        let normal = Normal::new(0.0f32, (2.0 / (c_in * 9) as f32).sqrt())?;
        let w: Vec<f32> = (0..c_out * c_in * 9).map(|_| normal.sample(rng)).collect();
        let w = Var::from_tensor(&Tensor::from_vec(w, (c_out, c_in, 3, 3), &Device::Cpu)?)?;
        let b = Var::zeros(c_out, DType::F32, &Device::Cpu)?;
        layers.push(Some(Layer { w, b }));
        c_in = c_out;
    }
    Ok(layers)
}

fn forward(layers: &[Option<Layer>], x: &Tensor, imp: Impl) -> Result<Tensor> {
    let mut h = x.clone();
    for layer in layers {
        h = match (layer, imp) {
            (None, Impl::Candle) => h.max_pool2d(2)?,
            (None, Impl::Kernels) => viper_kernels::max_pool2x2(&h)?,
            (Some(l), Impl::Candle) => h
                .conv2d(&l.w, 1, 1, 1, 1)?
                .broadcast_add(&l.b.reshape((1, (), 1, 1))?)?
                .relu()?,
            (Some(l), Impl::Kernels) => {
                viper_kernels::conv2d_bias_relu(&h, &l.w, &l.b, ConvParams::SAME_3X3)?
            }
        };
    }
    Ok(h)
}

/// Forward FLOPs of the convolutions (2 per multiply-add).
fn forward_flops(batch: usize, mut h: usize, mut w: usize) -> f64 {
    let (mut c_in, mut flops) = (3usize, 0.0);
    for &c_out in VGG19_TO_CONV5_4 {
        if c_out == 0 {
            (h, w) = (h / 2, w / 2);
        } else {
            flops += 2.0 * (batch * c_out * h * w * c_in * 9) as f64;
            c_in = c_out;
        }
    }
    flops
}

/// CPU seconds (user + system) used by this process so far, from `/proc/self/stat` (Linux;
/// `None` elsewhere). On a shared machine the CPU time per step is a steadier measure of the
/// work than the wall clock.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // fields after the parenthesised command name; utime and stime are fields 14 and 15
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on Linux
}

pub(crate) fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Runs the benchmark.
pub fn run(args: Args) -> Result<()> {
    anyhow::ensure!(
        args.steps >= 1 && args.threads >= 1 && args.batch >= 1,
        "steps, threads and batch must be positive"
    );
    // candle's GEMM reads RAYON_NUM_THREADS; the kernels use the global rayon pool
    std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string());
    rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build_global()
        .context("building the rayon pool")?;
    if let (Some(profile), Some(method)) = (&args.profile, &args.method) {
        return crate::bench_method::run(&crate::bench_method::MethodBench {
            profile,
            method,
            threads: args.threads,
            steps: args.steps,
            warmup: args.warmup,
            eval_frames: args.eval_frames,
            eval_repeats: args.eval_repeats,
            python: args.python.as_deref(),
        });
    }
    if let Some(profile) = &args.profile {
        return crate::bench_step::run(profile, args.threads, args.steps, args.warmup);
    }

    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let layers = build(&mut rng)?;
    let n_in = args.batch * 3 * args.height * args.width;
    let unit = Uniform::new(0.0f32, 1.0)?;
    let x: Vec<f32> = (0..n_in).map(|_| unit.sample(&mut rng)).collect();
    let x = Tensor::from_vec(x, (args.batch, 3, args.height, args.width), &Device::Cpu)?;
    let fwd_flops = forward_flops(args.batch, args.height, args.width);
    println!(
        "bench-train: impl={:?}, VGG-19 conv1_1..conv5_4 + ReLU, batch {} x 3x{}x{}, {} threads, {} steps after {} warm-up",
        args.implementation, args.batch, args.height, args.width, args.threads, args.steps, args.warmup
    );
    println!(
        "conv FLOPs: forward {:.1} G, step counted as 3x forward = {:.1} G (2 FLOP per multiply-add)",
        fwd_flops / 1e9,
        3.0 * fwd_flops / 1e9
    );

    let lr = 1e-3;
    let (mut fwd_t, mut bwd_t, mut step_t, mut cpu_t) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for step in 0..args.warmup + args.steps {
        let cpu0 = process_cpu_seconds();
        let t0 = Instant::now();
        let feat = forward(&layers, &x, args.implementation)?;
        let loss = feat.sqr()?.mean_all()?;
        let loss_value = loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        let t2 = Instant::now();
        for l in layers.iter().flatten() {
            for v in [&l.w, &l.b] {
                let g = grads.get(v).context("a parameter got no gradient")?;
                v.set(&(v.as_tensor() - (g * lr)?)?)?;
            }
        }
        let t3 = Instant::now();
        let cpu = process_cpu_seconds().zip(cpu0).map(|(a, b)| a - b);
        let (f, b, s) = (
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64(),
            (t3 - t0).as_secs_f64(),
        );
        let tag = if step < args.warmup {
            "warm-up"
        } else {
            "step"
        };
        let cpu_text = cpu.map(|c| format!(", cpu {c:.2} s")).unwrap_or_default();
        println!("  {tag} {step}: forward {f:.3} s, backward {b:.3} s, total {s:.3} s{cpu_text} (loss {loss_value:.4e})");
        if step >= args.warmup {
            cpu_t.extend(cpu);
            fwd_t.push(f);
            bwd_t.push(b);
            step_t.push(s);
        }
    }
    let (f, b, s) = (median(&mut fwd_t), median(&mut bwd_t), median(&mut step_t));
    println!("median forward: {f:.3} s, median backward: {b:.3} s");
    println!("median step: {s:.3} s");
    println!("images/s: {:.2}", args.batch as f64 / s);
    if cpu_t.len() == step_t.len() {
        let c = median(&mut cpu_t);
        println!(
            "median cpu time per step: {c:.2} s ({:.2} s per thread; on a busy machine compare this)",
            c / args.threads as f64
        );
    }
    println!(
        "GFLOP/s: {:.1} (step, 3x forward convs), forward alone {:.1}",
        3.0 * fwd_flops / s / 1e9,
        fwd_flops / f / 1e9
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::Args;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    fn try_parse(flags: &[&str]) -> Result<Args, clap::Error> {
        Cli::try_parse_from(std::iter::once("xtask").chain(flags.iter().copied())).map(|c| c.args)
    }

    #[test]
    fn method_flags_parse_with_their_defaults() {
        let a: Args = crate::parse_task_args(&[
            "--profile",
            "quick",
            "--method",
            "viper",
            "--python",
            "/opt/venv/bin/python",
        ]);
        assert_eq!(a.profile.as_deref(), Some("quick"));
        assert_eq!(a.method.as_deref(), Some("viper"));
        assert_eq!(
            a.python.as_deref(),
            Some(std::path::Path::new("/opt/venv/bin/python"))
        );
        assert_eq!((a.eval_frames, a.eval_repeats, a.steps), (300, 3, 5));
        let a: Args = crate::parse_task_args(&[
            "--profile",
            "cpu",
            "--method",
            "configs/methods/airloop.toml",
            "--eval-frames",
            "96",
            "--eval-repeats",
            "1",
        ]);
        assert_eq!((a.eval_frames, a.eval_repeats, a.python), (96, 1, None));
    }

    #[test]
    fn method_needs_a_profile_and_python_needs_a_method() {
        assert!(try_parse(&["--method", "viper"]).is_err());
        assert!(try_parse(&["--profile", "quick", "--python", "python3"]).is_err());
        assert!(try_parse(&[
            "--profile",
            "quick",
            "--method",
            "viper",
            "--eval-frames",
            "x"
        ])
        .is_err());
        assert!(try_parse(&["--profile", "quick"]).unwrap().method.is_none());
    }
}
