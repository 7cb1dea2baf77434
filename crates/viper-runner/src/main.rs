//! `viper`: the command-line face of viper-rs. Each subcommand group lives in its own
//! module under `cli/`; this file only parses and dispatches.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

mod cli;

#[derive(Parser)]
#[command(
    name = "viper",
    version,
    about = "Visual incremental place recognition (VIPeR) and its baselines"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Place-recognition and continual-learning metrics on .npy / JSON inputs.
    Metrics(cli::metrics::MetricsArgs),
    /// Inspect a dataset tree (info) and export relevance matrices (relevance).
    Dataset(cli::dataset::DatasetArgs),
    /// List a model's tensors (names) or write an initialised model (init).
    Model(cli::model::ModelArgs),
    /// Global descriptors (N×d .npy) of every image in a folder.
    Describe(cli::describe::DescribeArgs),
    /// Pretrain a small profile's model on a procedural corpus disjoint from the benchmark.
    Pretrain(cli::pretrain::PretrainArgs),
    /// Top-K cosine neighbours of query descriptors in a database, as JSON lines.
    Query(cli::describe::QueryArgs),
    /// Render the procedural benchmark worlds in the RobotCar, Nordland and TartanAir layouts.
    Synth(cli::synth::SynthArgs),
    /// Train one method on one dataset through all its environments (the continual run).
    Train(cli::train::TrainArgs),
    /// The GPU path against the CPU path: parity, step time, a short run (docs/gpu.md).
    #[command(hide = true)]
    GpuCheck(cli::gpu_check::GpuCheckArgs),
}

fn main() -> ExitCode {
    viper_kernels::run_candle_elementwise_ops_inline();
    viper_kernels::keep_freed_memory_for_reuse();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Metrics(args) => cli::metrics::run(args),
        Command::Dataset(args) => cli::dataset::run(args),
        Command::Model(args) => cli::model::run(args),
        Command::Describe(args) => cli::describe::run(args),
        Command::Pretrain(args) => cli::pretrain::run(args),
        Command::Query(args) => cli::describe::run_query(args),
        Command::Synth(args) => cli::synth::run(args),
        Command::Train(args) => cli::train::run(args),
        Command::GpuCheck(args) => cli::gpu_check::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // One line, the whole context chain: callers (scripts, xtask) parse stderr.
            eprintln!("viper: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
