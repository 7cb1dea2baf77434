//! `cargo xtask bench-train --profile P --method M` (issue 13): the trainer's real step of a
//! method and one evaluation, ours against PyTorch's.
//!
//! Ours is `viper_runner::bench`: the trainer's own optimizer step from its second environment
//! on (teacher present, anchoring penalty active), and its evaluation code on N random frames.
//! PyTorch's is `tests/torch_method_step.py` with the method as we resolved it (inline JSON),
//! run after ours (never beside it: they would share the cores), when torch is importable by
//! `--python` (default `python3` from PATH). Without torch, our figures and one line saying why
//! PyTorch was skipped.

use std::path::Path;
use std::process::Command;

use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;
use viper_models::{AggregatorKind, ModelProfile};
use viper_runner::bench::{time_evaluation, time_method_step, EVAL_BATCH, RELEVANT_OFFSET};
use viper_runner::method::MethodConfig;

/// Seed of the models and images, both sides.
const SEED: u64 = 0;

/// What `--method` asked for.
pub struct MethodBench<'a> {
    pub profile: &'a str,
    pub method: &'a str,
    pub threads: usize,
    pub steps: usize,
    pub warmup: usize,
    pub eval_frames: usize,
    pub eval_repeats: usize,
    /// `None`: `python3` from PATH, and its absence is a skip, not an error.
    pub python: Option<&'a Path>,
}

/// One timed row (a step or an evaluation of one aggregator).
#[derive(Debug, Clone, PartialEq)]
struct Row {
    kind: String,
    aggregator: String,
    /// `step 28 images` or `eval 300 frames`.
    label: String,
    /// Loss terms of a step (empty for an evaluation).
    terms: Vec<String>,
    seconds: f64,
}

/// A row as the script prints it.
#[derive(Debug, Deserialize)]
struct TorchRow {
    kind: String,
    aggregator: String,
    seconds: f64,
    images: Option<usize>,
    frames: Option<usize>,
    #[serde(default)]
    terms: Vec<String>,
}

/// The script's one JSON line.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum TorchReport {
    Skipped {
        skipped: String,
    },
    Ran {
        torch: String,
        threads: usize,
        rows: Vec<TorchRow>,
    },
}

impl TorchRow {
    fn into_row(self) -> Result<Row> {
        let label = match (self.kind.as_str(), self.images, self.frames) {
            ("step", Some(n), _) => format!("step {n} images"),
            ("eval", _, Some(n)) => format!("eval {n} frames"),
            _ => bail!(
                "PyTorch row {:?} of {} has no size",
                self.kind,
                self.aggregator
            ),
        };
        ensure!(
            self.seconds.is_finite() && self.seconds > 0.0,
            "PyTorch row {label} of {}: {} s",
            self.aggregator,
            self.seconds
        );
        Ok(Row {
            kind: self.kind,
            aggregator: self.aggregator,
            label,
            terms: self.terms,
            seconds: self.seconds,
        })
    }
}

/// The report in the script's stdout (its last non-empty line).
fn parse_report(stdout: &str) -> Result<TorchReport> {
    let line = stdout
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .context("tests/torch_method_step.py printed nothing")?;
    serde_json::from_str(line)
        .with_context(|| format!("tests/torch_method_step.py printed {line:?}, not its report"))
}

/// The comparison line of one row: ends in `ours X s, PyTorch Y s, ratio (ours/PyTorch): R`.
fn comparison_line(ours: &Row, theirs: &Row) -> String {
    format!(
        "  {:<8} {}: ours {:.4} s, PyTorch {:.4} s, ratio (ours/PyTorch): {:.2}",
        ours.aggregator,
        ours.label,
        ours.seconds,
        theirs.seconds,
        ours.seconds / theirs.seconds
    )
}

/// Pairs each of our rows with PyTorch's, checking both timed the same thing.
fn pair<'a>(ours: &'a [Row], theirs: &'a [Row]) -> Result<Vec<(&'a Row, &'a Row)>> {
    ensure!(
        ours.len() == theirs.len(),
        "PyTorch timed {} rows, we timed {}",
        theirs.len(),
        ours.len()
    );
    ours.iter()
        .zip(theirs)
        .map(|(o, t)| {
            ensure!(
                (&o.kind, &o.aggregator, &o.label, &o.terms)
                    == (&t.kind, &t.aggregator, &t.label, &t.terms),
                "PyTorch's row ({} {} {}, terms {:?}) is not ours ({} {} {}, terms {:?})",
                t.aggregator,
                t.kind,
                t.label,
                t.terms,
                o.aggregator,
                o.kind,
                o.label,
                o.terms
            );
            Ok((o, t))
        })
        .collect()
}

/// Runs the script (a missing default `python3` is a skip, like a missing torch).
fn run_torch(a: &MethodBench, method_json: &str) -> Result<TorchReport> {
    let script = crate::cells::workspace_root().join("tests/torch_method_step.py");
    let python = a.python.unwrap_or(Path::new("python3"));
    let out = Command::new(python)
        .arg(&script)
        .args(["--profile", a.profile, "--method", method_json, "--json"])
        .args(["--threads", &a.threads.to_string()])
        .args([
            "--steps",
            &a.steps.to_string(),
            "--warmup",
            &a.warmup.to_string(),
        ])
        .args(["--eval-frames", &a.eval_frames.to_string()])
        .args(["--eval-repeats", &a.eval_repeats.to_string()])
        .args(["--seed", &SEED.to_string()])
        .env("OMP_NUM_THREADS", a.threads.to_string())
        .output();
    let out = match out {
        Ok(out) => out,
        Err(e) if a.python.is_none() && e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(TorchReport::Skipped {
                skipped: "python3 is not on PATH (--python PATH names an interpreter with torch)"
                    .into(),
            })
        }
        Err(e) => bail!("cannot run {}: {e}", python.display()),
    };
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().collect();
        let tail = &lines[lines.len().saturating_sub(15)..];
        bail!(
            "{} {} failed ({}):\n{}",
            python.display(),
            script.display(),
            out.status,
            tail.join("\n")
        );
    }
    parse_report(&String::from_utf8_lossy(&out.stdout))
}

/// What the timed step consists of, for the header.
fn step_description(method: &MethodConfig) -> String {
    use viper_runner::method::MinerConfig;
    let miner = match method.miner {
        MinerConfig::Random => "random",
        MinerConfig::Hard => "hard",
        MinerConfig::Adaptive { .. } => "adaptive",
        MinerConfig::Smart { .. } => "smart",
    };
    let t = method.triplet;
    let kinds: Vec<&str> = method.regularizers.iter().map(|r| r.kind()).collect();
    let distills = kinds
        .iter()
        .any(|k| ["pkd", "rkd", "akd", "kd"].contains(k));
    let anchors = kinds
        .iter()
        .any(|k| ["rmas", "mas", "ewc", "si"].contains(k));
    let state = match (distills, anchors) {
        (true, true) => " (teacher present, anchoring penalty active)",
        (true, false) => " (teacher present)",
        (false, true) => " (anchoring penalty active)",
        (false, false) => "",
    };
    let terms: String = method
        .regularizers
        .iter()
        .map(|r| format!(" + {} x{}", r.kind(), r.weight()))
        .collect();
    format!(
        "step = the trainer's optimizer step in its second environment{state}: forward (train){} + \
         triplet loss ({miner} miner, {}x(1+{}+{}) = {} images){terms} + backward + SGD (lr {}, \
         momentum {}); memory insert and tuple sampling not timed",
        if distills { " + teacher forward" } else { "" },
        t.anchors,
        t.positives,
        t.negatives,
        t.images_per_step(),
        method.optimizer.lr,
        method.optimizer.momentum
    )
}

/// Times and prints our step and evaluation rows, GeM then NetVLAD.
fn time_ours(a: &MethodBench, profile: &ModelProfile, method: &MethodConfig) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    for aggregator in [AggregatorKind::Gem, AggregatorKind::NetVlad] {
        let s = time_method_step(profile, aggregator, method, a.steps, a.warmup, SEED)?;
        let (p, name) = (s.phases, aggregator.name());
        let label = format!("step {} images", s.images);
        println!(
            "  {name:<8} {label} ({}): forward {:.4} s, losses {:.4} s, backward {:.4} s, \
             update {:.4} s; ours {:.4} s, loss {:.4}",
            s.terms.join("+"),
            p.forward,
            p.losses,
            p.backward,
            p.update,
            s.step,
            s.loss
        );
        rows.push(Row {
            kind: "step".into(),
            aggregator: name.into(),
            label,
            terms: s.terms,
            seconds: s.step,
        });
        let e = time_evaluation(
            profile,
            aggregator,
            a.eval_frames,
            a.eval_repeats,
            a.warmup,
            SEED,
        )?;
        let label = format!("eval {} frames", e.frames);
        println!(
            "  {name:<8} {label}: describe {:.4} s, score {:.4} s; ours {:.4} s, R@100P {:.3}",
            e.describe, e.score, e.seconds, e.r100p
        );
        rows.push(Row {
            kind: "eval".into(),
            aggregator: name.into(),
            label,
            terms: Vec::new(),
            seconds: e.seconds,
        });
    }
    Ok(rows)
}

/// Times our rows, then PyTorch's, and prints both.
pub fn run(a: &MethodBench) -> Result<()> {
    ensure!(
        a.steps >= 1 && a.eval_frames >= 2 && a.eval_repeats >= 1,
        "--steps must be ≥ 1, --eval-frames ≥ 2 and --eval-repeats ≥ 1"
    );
    if let Some(python) = a.python.filter(|p| p.components().count() > 1) {
        // A path, not a name to look up on PATH: fail before minutes of timing.
        ensure!(
            python.exists(),
            "--python {}: no such file",
            python.display()
        );
    }
    let profile = ModelProfile::load(a.profile)
        .with_context(|| format!("loading model profile {}", a.profile))?;
    let method = viper_runner::method::resolve(a.method)?;
    println!(
        "bench-train --profile {} --method {}: input 3x{}x{}, {} threads, median of {} steps after {} warm-up",
        a.profile, method.name, profile.input_height, profile.input_width, a.threads, a.steps, a.warmup
    );
    println!("{}", step_description(&method));
    println!(
        "eval = {} random frames described in eval mode in batches of {EVAL_BATCH}, cosine \
         similarity, R@100P + recall@1/5/10/20 against 0 < |i-j| <= {RELEVANT_OFFSET}; median of {}",
        a.eval_frames, a.eval_repeats
    );
    println!("ours (viper-rs):");
    let ours = time_ours(a, &profile, &method)?;
    match run_torch(a, &serde_json::to_string(&method)?)? {
        TorchReport::Skipped { skipped } => println!("PyTorch: skipped: {skipped}"),
        TorchReport::Ran {
            torch,
            threads,
            rows,
        } => {
            let theirs: Vec<Row> = rows
                .into_iter()
                .map(TorchRow::into_row)
                .collect::<Result<_>>()?;
            let python = a.python.unwrap_or(Path::new("python3"));
            println!(
                "PyTorch {torch} ({threads} threads, tests/torch_method_step.py with {}):",
                python.display()
            );
            for (o, t) in pair(&ours, &theirs)? {
                println!("{}", comparison_line(o, t));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(kind: &str, label: &str, seconds: f64) -> Row {
        Row {
            kind: kind.into(),
            aggregator: "gem".into(),
            label: label.into(),
            terms: if kind == "step" {
                vec!["triplet".into(), "pkd".into(), "rmas".into()]
            } else {
                Vec::new()
            },
            seconds,
        }
    }

    #[test]
    fn the_header_names_what_each_method_step_does() {
        let builtin = |m| step_description(&viper_runner::method::builtin(m).unwrap());
        let finetune = builtin("finetune");
        assert!(
            !finetune.contains("teacher") && !finetune.contains("penalty"),
            "{finetune}"
        );
        assert!(
            finetune.contains("random miner, 4x(1+1+1) = 12 images"),
            "{finetune}"
        );
        let viper = builtin("viper");
        assert!(viper.contains("teacher forward + triplet"), "{viper}");
        assert!(viper.contains("adaptive miner, 4x(1+1+5) = 28 images) + rmas x100 + pkd x2"));
        assert!(builtin("airloop").contains("+ rmas x100 + rkd x2 +"));
    }

    #[test]
    fn comparison_line_ends_in_the_agreed_words() {
        let line = comparison_line(&row("step", "step 28 images", 0.3), &row("step", "", 0.2));
        assert!(
            line.ends_with("ours 0.3000 s, PyTorch 0.2000 s, ratio (ours/PyTorch): 1.50"),
            "{line}"
        );
        assert!(
            line.contains("gem") && line.contains("step 28 images"),
            "{line}"
        );
    }

    #[test]
    fn the_report_is_read_from_the_last_line() {
        let out = "noise\n{\"torch\": \"2.5.0\", \"threads\": 2, \"rows\": [\
            {\"kind\": \"step\", \"aggregator\": \"gem\", \"seconds\": 0.5, \"images\": 28, \
             \"terms\": [\"triplet\", \"pkd\", \"rmas\"], \"loss\": 1.0}, \
            {\"kind\": \"eval\", \"aggregator\": \"gem\", \"seconds\": 0.25, \"frames\": 300}]}\n\n";
        let TorchReport::Ran { torch, rows, .. } = parse_report(out).unwrap() else {
            panic!("not a run")
        };
        assert_eq!(torch, "2.5.0");
        let rows: Vec<Row> = rows.into_iter().map(|r| r.into_row().unwrap()).collect();
        let ours = [
            row("step", "step 28 images", 1.0),
            row("eval", "eval 300 frames", 0.5),
        ];
        assert_eq!(pair(&ours, &rows).unwrap().len(), 2);
        let skipped = parse_report("{\"skipped\": \"no torch\"}\n").unwrap();
        assert!(matches!(skipped, TorchReport::Skipped { skipped } if skipped == "no torch"));
        assert!(parse_report("").is_err());
        assert!(parse_report("Traceback ...").is_err());
    }

    #[test]
    fn rows_that_timed_other_work_are_refused() {
        let ours = [row("step", "step 28 images", 1.0)];
        let mut other = row("step", "step 12 images", 1.0);
        assert!(pair(&ours, &[other.clone()]).is_err());
        other.label = "step 28 images".into();
        other.terms.pop();
        let err = pair(&ours, &[other]).unwrap_err().to_string();
        assert!(err.contains("is not ours"), "{err}");
        assert!(pair(&ours, &[]).is_err());
        let bad = TorchRow {
            kind: "step".into(),
            aggregator: "gem".into(),
            seconds: 0.0,
            images: Some(28),
            frames: None,
            terms: Vec::new(),
        };
        assert!(bad.into_row().is_err());
    }
}
