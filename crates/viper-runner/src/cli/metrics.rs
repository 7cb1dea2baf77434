//! `viper metrics ...` (filled by the metrics work).
use clap::Args;

#[derive(Args)]
pub struct MetricsArgs {}

pub fn run(_args: MetricsArgs) -> anyhow::Result<()> {
    anyhow::bail!("viper metrics: not implemented yet")
}
