//! `viper train`: runs one method on one dataset through all its environments and writes
//! `RUN_DIR/result.json` (evaluation matrix, AP/BWT/FWT, timings), checkpoints and a log.
//!
//! ```text
//! viper train --dataset nordland --root DATA --method viper --aggregator gem --profile quick --out RUN
//! viper train --resume RUN
//! ```

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;
use viper_runner::method;
use viper_runner::run::RunSpec;
use viper_runner::trainer::{self, TrainOptions};

/// Arguments of `viper train`.
#[derive(Args)]
pub struct TrainArgs {
    /// Dataset spec: robotcar, nordland, tartanair, or a spec .toml file.
    #[arg(long, required_unless_present = "resume")]
    pub dataset: Option<String>,
    /// Folder holding robotcar/, nordland/, tartanair/ (e.g. from `viper synth`).
    #[arg(long, required_unless_present = "resume")]
    pub root: Option<PathBuf>,
    /// Method: finetune, ewc, si, airloop, incloud, viper, an ablation variant, or a .toml file.
    #[arg(long, required_unless_present = "resume")]
    pub method: Option<String>,
    /// Aggregator: gem or netvlad (also gem-learnable, netvlad-classic).
    #[arg(long, default_value = "gem")]
    pub aggregator: String,
    /// Model profile: quick, cpu, paper, or a profile .toml file.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
    /// Run directory (created; must not hold a run yet).
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also checkpoint every N optimizer steps (0: only after each environment).
    #[arg(long, default_value_t = 0)]
    pub checkpoint_every: u64,
    /// Relevance cache directory (default RUN_DIR/cache); share it between runs.
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Continue the run in this directory from its last checkpoint.
    #[arg(long, conflicts_with_all = ["dataset", "root", "method", "out"])]
    pub resume: Option<PathBuf>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
    /// Stop after this many optimizer steps, as if killed (for testing --resume).
    #[arg(long, hide = true)]
    pub stop_after_steps: Option<u64>,
}

/// Runs `viper train`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let options = TrainOptions {
        quiet: args.quiet,
        cache_dir: args.cache_dir.clone(),
        stop_after_steps: args.stop_after_steps,
    };
    let (result, dir) = if let Some(dir) = &args.resume {
        (trainer::resume(dir, options), dir.clone())
    } else {
        let (Some(dataset), Some(root), Some(method), Some(out)) =
            (args.dataset, args.root, args.method, args.out)
        else {
            bail!("--dataset, --root, --method and --out are required without --resume");
        };
        let method = method::resolve(&method)?;
        let spec = RunSpec {
            dataset,
            root,
            method,
            aggregator: args.aggregator,
            profile: args.profile,
            seed: args.seed,
            checkpoint_every: args.checkpoint_every,
        };
        (trainer::train(spec, &out, options), out)
    };
    let result = match result {
        Err(e) if e.is::<trainer::Stopped>() => {
            eprintln!(
                "viper: stopped as requested; continue with `viper train --resume {}`",
                dir.display()
            );
            return Ok(());
        }
        r => r.with_context(|| format!("run {}", dir.display()))?,
    };
    let m = &result.metrics;
    println!(
        "{} {} on {}: AP {:.3}  BWT {}  FWT {}  ({:.1} s) → {}",
        result.spec.method.name,
        result.spec.aggregator,
        result.spec.dataset,
        m.ap,
        m.bwt.map_or("-".into(), |v| format!("{v:.3}")),
        m.fwt.map_or("-".into(), |v| format!("{v:.3}")),
        result.wall_s,
        dir.join("result.json").display()
    );
    Ok(())
}
