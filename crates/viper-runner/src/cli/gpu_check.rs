//! `viper gpu-check` (hidden; `cargo xtask gpu-check` and `tests/gpu_check.sh` run it): the
//! GPU path against the CPU path on one machine, from the `viper` binary alone (no Rust
//! toolchain, no dataset, no file of the source tree needed).
//!
//! 1. Parity: the `paper` model (GeM; NetVLAD in eval and train mode, i.e. BatchNorm with
//!    running and with batch statistics) on the CPU and on the GPU with the same weights and
//!    images: descriptors, every trainable tensor's gradient and the model state afterwards,
//!    against the tolerances in `viper_runner::gpu_check`.
//! 2. Speed: the trainer's `paper` step of 12 and 28 images, `median step: X s` on the GPU
//!    beside the same step on this machine's CPU.
//! 3. A short `viper train --profile quick` on the quick worlds on both devices; their
//!    `result.json` must agree within `RESULT_TOLERANCE`.
//!
//! Exits non-zero with a clear message when no CUDA device can be opened (no GPU, no driver,
//! or a build without `--features cuda`), and when any check fails (after running them all).
//! Everything it measured goes to `OUT/gpu-check.json`.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Device};
use clap::Args;
use viper_models::{AggregatorKind, Mode, ModelProfile};
use viper_runner::gpu_check::{self, Side, StepTimes};
use viper_runner::trainer::ComputeDevice;

/// The quick worlds' RobotCar rules, so that the check needs no file of the source tree.
const SYNTH_ROBOTCAR: &str = include_str!("../../../../datasets-spec/synth-robotcar.toml");

/// Arguments of `viper gpu-check`.
#[derive(Args)]
pub struct GpuCheckArgs {
    /// The GPU: cuda or cuda:N.
    #[arg(long, default_value = "cuda")]
    pub device: ComputeDevice,
    /// Folder for the report (gpu-check.json), the worlds and the two training runs.
    #[arg(long, default_value = "target/viper/gpu-check")]
    pub out: PathBuf,
    /// Model profile of the parity and speed checks.
    #[arg(long, default_value = "paper")]
    pub profile: String,
    /// Images in a parity batch (BatchNorm in train mode needs at least 2).
    #[arg(long, default_value_t = 4)]
    pub parity_batch: usize,
    /// Timed GPU steps per layout (after 2 warm-up steps).
    #[arg(long, default_value_t = 5)]
    pub gpu_steps: usize,
    /// Timed CPU steps per layout (after 1 warm-up step); 0 skips the CPU timing.
    #[arg(long, default_value_t = 2)]
    pub cpu_steps: usize,
    /// Quick worlds made by `viper synth --profile quick` (default: rendered into OUT/worlds).
    #[arg(long)]
    pub worlds: Option<PathBuf>,
    /// Method of the training check.
    #[arg(long, default_value = "finetune")]
    pub method: String,
    /// Aggregator of the training check.
    #[arg(long, default_value = "netvlad")]
    pub aggregator: String,
    /// Skip the training check.
    #[arg(long)]
    pub no_train: bool,
}

/// Runs `viper gpu-check`.
pub fn run(args: GpuCheckArgs) -> anyhow::Result<()> {
    let ComputeDevice::Cuda(ordinal) = args.device else {
        bail!("gpu-check compares a CUDA device with the CPU: give --device cuda or cuda:N");
    };
    let started = Instant::now();
    if !cfg!(feature = "cuda") {
        bail!(
            "gpu-check: this viper is a CPU build, nothing was checked: the check needs the \
             cuda build (`cargo xtask cuda-build`, docs/gpu.md)"
        );
    }
    let gpu = args
        .device
        .open()
        .map_err(|e| anyhow::anyhow!("gpu-check: no GPU visible, nothing was checked: {e:#}"))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let profile = ModelProfile::load(&args.profile)
        .with_context(|| format!("loading model profile {}", args.profile))?;
    let threads = rayon::current_num_threads();
    println!(
        "gpu-check on cuda:{ordinal} against the CPU ({threads} threads), profile {}",
        args.profile
    );
    let mut failures = Vec::new();

    // 1. Parity.
    println!(
        "parity: {} images, same weights and images; tolerances: forward {:.0e} (max |Δ| / max |cpu|), \
         gradient {:.0e} per tensor (‖Δ‖ / ‖cpu‖), state {:.0e}",
        args.parity_batch,
        gpu_check::FORWARD_TOLERANCE,
        gpu_check::GRADIENT_TOLERANCE,
        gpu_check::STATE_TOLERANCE
    );
    let cpu = Side {
        device: Device::Cpu,
        dtype: DType::F32,
    };
    let cuda = Side {
        device: gpu.clone(),
        dtype: DType::F32,
    };
    let mut parity = Vec::new();
    for (aggregator, modes) in [
        (AggregatorKind::Gem, vec![Mode::Train]),
        (AggregatorKind::NetVlad, vec![Mode::Eval, Mode::Train]),
    ] {
        let t = Instant::now();
        let report = gpu_check::parity(
            &profile,
            aggregator,
            &modes,
            args.parity_batch,
            0,
            &cpu,
            &cuda,
        )
        .with_context(|| format!("parity of {}", aggregator.name()))?;
        for row in &report.rows {
            println!(
                "  {:<8} {:<5}: forward {:.2e}, gradient {:.2e} (worst: {}, {} tensors)  {}",
                row.aggregator,
                row.mode,
                row.forward_error,
                row.gradient_error,
                row.worst_tensor,
                row.tensors,
                verdict(row.passes())
            );
            if !row.passes() {
                failures.push(format!("parity {} {}", row.aggregator, row.mode));
            }
        }
        let state_ok = report.state_error <= gpu_check::STATE_TOLERANCE;
        println!(
            "  {:<8} state: {:.2e} (worst: {})  {}  [{:.1} s]",
            aggregator.name(),
            report.state_error,
            report.worst_state_tensor,
            verdict(state_ok),
            t.elapsed().as_secs_f64()
        );
        if !state_ok {
            failures.push(format!("parity {} state", aggregator.name()));
        }
        parity.push(report);
    }

    // 2. Speed.
    println!(
        "speed: the trainer's {} step (forward + triplet loss + backward + SGD momentum), \
         GPU {} steps after 2 warm-up, CPU {} after 1",
        args.profile, args.gpu_steps, args.cpu_steps
    );
    let mut speed = Vec::new();
    for aggregator in [AggregatorKind::Gem, AggregatorKind::NetVlad] {
        for (batch, negatives) in gpu_check::STEP_LAYOUTS {
            let g = gpu_check::time_step(
                &profile,
                aggregator,
                batch,
                negatives,
                &gpu,
                args.gpu_steps,
                2,
            )?;
            let c = if args.cpu_steps > 0 {
                Some(gpu_check::time_step(
                    &profile,
                    aggregator,
                    batch,
                    negatives,
                    &Device::Cpu,
                    args.cpu_steps,
                    1,
                )?)
            } else {
                None
            };
            println!(
                "  {:<8} batch {batch:>2}: cuda:{ordinal} median step: {:.4} s ({:.1} images/s) | cpu median step: {}",
                aggregator.name(),
                g.step,
                batch as f64 / g.step,
                c.map_or("skipped".to_string(), |c| format!(
                    "{:.3} s ({threads} threads, {:.1}x the GPU's)",
                    c.step,
                    c.step / g.step
                ))
            );
            speed.push(serde_json::json!({
                "aggregator": aggregator.name(),
                "batch": batch,
                "gpu": times_json(&g),
                "cpu": c.as_ref().map(times_json),
            }));
        }
    }

    // 3. A short training run on both devices.
    let train = if args.no_train {
        serde_json::Value::Null
    } else {
        let t = train_check(&args, ordinal)?;
        if !t["passes"].as_bool().unwrap_or(false) {
            failures.push("training result.json".to_string());
        }
        t
    };

    let report = serde_json::json!({
        "device": format!("cuda:{ordinal}"),
        "cpu_threads": threads,
        "profile": args.profile,
        "tolerances": {
            "forward": gpu_check::FORWARD_TOLERANCE,
            "gradient": gpu_check::GRADIENT_TOLERANCE,
            "state": gpu_check::STATE_TOLERANCE,
            "result": gpu_check::RESULT_TOLERANCE,
        },
        "parity": parity,
        "speed": speed,
        "train": train,
        "failures": failures,
        "wall_s": started.elapsed().as_secs_f64(),
    });
    let path = args.out.join("gpu-check.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    println!(
        "report: {} ({:.0} s in all)",
        path.display(),
        started.elapsed().as_secs_f64()
    );
    if !failures.is_empty() {
        bail!("gpu-check FAILED: {}", failures.join(", "));
    }
    println!("gpu-check: every check passed");
    Ok(())
}

fn verdict(ok: bool) -> &'static str {
    if ok {
        "ok"
    } else {
        "FAIL"
    }
}

fn times_json(t: &StepTimes) -> serde_json::Value {
    serde_json::to_value(t).unwrap_or(serde_json::Value::Null)
}

/// Renders the quick worlds (unless given), trains on the CPU and on the GPU with the same
/// arguments and compares the two `result.json`.
fn train_check(args: &GpuCheckArgs, ordinal: usize) -> anyhow::Result<serde_json::Value> {
    let viper = std::env::current_exe().context("cannot find the viper binary itself")?;
    let worlds = match &args.worlds {
        Some(w) => w.clone(),
        None => {
            let w = args.out.join("worlds");
            if !w.join("robotcar").exists() {
                let t = Instant::now();
                let mut synth = args_of(&["synth", "--profile", "quick", "--seed", "0", "--out"]);
                synth.push(w.clone().into());
                run_viper(&viper, &synth)?;
                println!(
                    "train: quick worlds rendered in {:.1} s",
                    t.elapsed().as_secs_f64()
                );
            }
            w
        }
    };
    let spec = args.out.join("synth-robotcar.toml");
    std::fs::write(&spec, SYNTH_ROBOTCAR)
        .with_context(|| format!("cannot write {}", spec.display()))?;
    println!(
        "train: viper train --profile quick --method {} --aggregator {} on the quick RobotCar world, \
         cpu then cuda:{ordinal}; tolerance {} (absolute, every R@100P entry and AP/BWT/FWT)",
        args.method,
        args.aggregator,
        gpu_check::RESULT_TOLERANCE
    );
    let mut results = Vec::new();
    let mut walls = Vec::new();
    for device in ["cpu".to_string(), format!("cuda:{ordinal}")] {
        let dir = args.out.join(format!("train-{}", device.replace(':', "")));
        if dir.exists() {
            std::fs::remove_dir_all(&dir)
                .with_context(|| format!("cannot remove the old run {}", dir.display()))?;
        }
        let t = Instant::now();
        let mut train = args_of(&[
            "train",
            "--profile",
            "quick",
            "--method",
            &args.method,
            "--aggregator",
            &args.aggregator,
            "--seed",
            "0",
            "--quiet",
            "--device",
            &device,
        ]);
        for (flag, path) in [("--dataset", &spec), ("--root", &worlds), ("--out", &dir)] {
            train.push(flag.into());
            train.push(path.clone().into());
        }
        run_viper(&viper, &train)?;
        let wall = t.elapsed().as_secs_f64();
        let path = dir.join("result.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not JSON", path.display()))?;
        println!(
            "  {device:<7}: AP {:.3}, {:.1} s",
            value["metrics"]["ap"].as_f64().unwrap_or(f64::NAN),
            wall
        );
        results.push(value);
        walls.push(wall);
    }
    let (largest, bad) = gpu_check::compare_results(&results[0], &results[1]);
    println!(
        "  result.json: largest difference {largest:.3} (tolerance {})  {}",
        gpu_check::RESULT_TOLERANCE,
        verdict(bad.is_empty())
    );
    for d in &bad {
        println!("    {}: cpu {:?}, cuda {:?}", d.field, d.reference, d.other);
    }
    Ok(serde_json::json!({
        "method": args.method,
        "aggregator": args.aggregator,
        "cpu_wall_s": walls[0],
        "gpu_wall_s": walls[1],
        "cpu_ap": results[0]["metrics"]["ap"],
        "gpu_ap": results[1]["metrics"]["ap"],
        "largest_difference": largest,
        "beyond_tolerance": bad,
        "passes": bad.is_empty(),
    }))
}

fn args_of(words: &[&str]) -> Vec<OsString> {
    words.iter().map(OsString::from).collect()
}

/// Runs the viper binary with `args`, failing with its stderr.
fn run_viper(viper: &Path, args: &[OsString]) -> anyhow::Result<()> {
    let out = Command::new(viper)
        .args(args)
        .output()
        .with_context(|| format!("cannot run {}", viper.display()))?;
    if !out.status.success() {
        bail!(
            "`viper {}` failed: {}",
            args.iter()
                .map(|a| a.to_string_lossy())
                .collect::<Vec<_>>()
                .join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}
