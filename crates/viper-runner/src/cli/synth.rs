//! `viper synth --out DIR [--profile quick|default] [--seed S]`: renders the procedural
//! benchmark worlds and writes `DIR/robotcar`, `DIR/nordland`, `DIR/tartanair` in the real
//! on-disk layouts (see the viper-synth crate), then prints what was written and the self-check.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use viper_synth::{generate, Profile, Selection, SynthConfig};

/// Arguments of `viper synth`.
#[derive(Args)]
pub struct SynthArgs {
    /// Folder that receives robotcar/, nordland/ and tartanair/ (the --root of other commands).
    #[arg(long)]
    pub out: PathBuf,
    /// `quick` (tiny, seconds; tests and CI) or `default` (the default benchmark).
    #[arg(long, default_value = "default")]
    pub profile: Profile,
    /// Seed of every random choice: the same seed writes the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Runs `viper synth`.
pub fn run(args: SynthArgs) -> anyhow::Result<()> {
    let cfg = SynthConfig::profile(args.profile, args.seed);
    let show = std::io::stderr().is_terminal();
    let reports = generate(&args.out, &cfg, Selection::ALL, show).with_context(|| {
        format!(
            "viper synth: cannot write the worlds under {}",
            args.out.display()
        )
    })?;
    for r in &reports {
        println!(
            "{}: {:.1} s, {:.1} MB in {}",
            r.name,
            r.seconds,
            r.bytes as f64 / 1e6,
            args.out.join(&r.name).display()
        );
        for env in &r.environments {
            let frames: usize = env.sequences.iter().map(|s| s.frames).sum();
            println!(
                "  {:<24} {:<5} {:>2} sequences {:>6} frames",
                env.env,
                env.split,
                env.sequences.len(),
                frames
            );
        }
        for (label, frac) in &r.revisits {
            println!("  self-check {label:<28} {frac:.3}");
        }
    }
    Ok(())
}
