//! `cargo xtask <task>`: project chores written in Rust instead of shell scripts
//! (the rust-analyzer convention). Each task lives in its own module.

use clap::{Parser, Subcommand};

mod bench_train;

#[derive(Parser)]
#[command(name = "xtask", about = "viper-rs project tasks")]
struct Cli {
    #[command(subcommand)]
    task: Task,
}

#[derive(Subcommand)]
enum Task {
    /// Placeholder until the first task lands.
    Hello,
    /// Time a VGG-19 CPU training step: stock candle vs viper-kernels (issue 7).
    BenchTrain(bench_train::Args),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().task {
        Task::Hello => {
            println!("xtask ready");
            Ok(())
        }
        Task::BenchTrain(args) => bench_train::run(args),
    }
}
