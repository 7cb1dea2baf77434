//! `cargo xtask figures`: PNG figures from finished runs under `target/viper/runs/<profile>/`,
//! written to `target/viper/figures/<profile>/`, with titles, axes, tick labels and legends in
//! the bundled DejaVu Sans.
//!
//! * `matrix-<dataset>-<run>.png`: a run's evaluation matrix as a heatmap (rows: before
//!   training, then after each environment; columns: the environment evaluated on), each cell
//!   coloured by R@100P (viridis-like, dark = 0, bright = 1) and labelled with its value.
//! * `fig4-<dataset>.png` (+ `.csv`): Fig. 4, R@100P on the first environment after each
//!   training stage, one line per mining strategy (the Table III ablation runs and VIPeR).
//! * `fig3-<dataset>.png` (+ `.json`): Fig. 3, top-1 retrieval of VIPeR, AirLoop and InCloud
//!   (GeM) on the first environment after the last, from each run's final checkpoint.
//! * `curves-<dataset>-<run>.png`: a run's training curves from its `steps.jsonl` (runs from
//!   before the per-step log have none and are skipped): the weighted loss terms over the
//!   global step (TensorBoard's smoothing), the adaptive miner's ranks and the memory sizes,
//!   with the environment boundaries.
//!
//! Fig. 3 and Fig. 4 use, per method, the most recently finished run (GeM, seed 0) of the
//! dataset's directory.

mod canvas;
mod curves;
mod heatmap;
mod retrieval;
mod training;

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::Context;
use clap::Args;
use plotters::prelude::RGBColor;
use viper_runner::run::{read_json, RunResult};

use crate::cells;

/// Options of `cargo xtask figures`.
#[derive(Args, Debug)]
pub struct FigureArgs {
    /// Profile whose runs are drawn.
    #[arg(long, default_value = "cpu")]
    pub profile: String,
}

/// Mining strategies of Fig. 4: (method, label, colour).
const MINERS: &[(&str, &str, RGBColor)] = &[
    ("viper-random", "random", RGBColor(120, 120, 120)),
    ("viper-hard5", "hard-5", RGBColor(31, 119, 180)),
    ("viper-hard10", "hard-10", RGBColor(44, 160, 44)),
    ("viper-smart", "smart", RGBColor(255, 127, 14)),
    ("viper", "adaptive (VIPeR)", RGBColor(214, 39, 40)),
];

/// A finished run: its directory, dataset directory name, result and when it finished.
struct Run {
    dir: PathBuf,
    dataset: String,
    result: RunResult,
    finished: SystemTime,
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default()
}

fn finished_runs(root: &Path) -> anyhow::Result<Vec<Run>> {
    let mut out = Vec::new();
    let Ok(datasets) = std::fs::read_dir(root) else {
        return Ok(out);
    };
    for d in datasets.flatten() {
        if !d.path().is_dir() {
            continue;
        }
        let runs = std::fs::read_dir(d.path())
            .with_context(|| format!("listing {}", d.path().display()))?;
        for run in runs.flatten() {
            let path = run.path().join("result.json");
            if path.is_file() {
                let finished = std::fs::metadata(&path)
                    .and_then(|m| m.modified())
                    .unwrap_or(SystemTime::UNIX_EPOCH);
                out.push(Run {
                    dir: run.path(),
                    dataset: file_name(&d.path()),
                    result: read_json(&path)?,
                    finished,
                });
            }
        }
    }
    out.sort_by(|a, b| a.dir.cmp(&b.dir));
    Ok(out)
}

/// The most recently finished GeM, seed-0 run of `method` on `dataset` (older ones are runs of
/// earlier configs).
fn latest<'a>(runs: &'a [Run], dataset: &str, method: &str) -> Option<&'a Run> {
    runs.iter()
        .filter(|r| {
            r.dataset == dataset
                && r.result.spec.method.name == method
                && r.result.spec.aggregator == "gem"
                && r.result.spec.seed == 0
        })
        .max_by_key(|r| r.finished)
}

/// Full matrix with the before-training row first.
fn rows(r: &RunResult) -> Vec<Vec<f64>> {
    let t = r.environments.len();
    let mut rows = vec![r
        .evaluation
        .baseline()
        .map(|b| b.to_vec())
        .unwrap_or_else(|| vec![f64::NAN; t])];
    rows.extend((0..t).map(|i| (0..t).map(|j| r.evaluation.get(i, j)).collect()));
    rows
}

/// Stage labels: "before training", then one per environment.
fn stage_labels(r: &RunResult, prefix: &str) -> Vec<String> {
    std::iter::once("before training".to_string())
        .chain(r.environments.iter().map(|e| format!("{prefix}{e}")))
        .collect()
}

fn draw_matrix(out: &Path, run: &Run) -> anyhow::Result<()> {
    let r = &run.result;
    let name = file_name(&run.dir);
    let title = format!(
        "R@100P · {} · {} ({}, seed {}) · {name}",
        run.dataset, r.spec.method.name, r.spec.aggregator, r.spec.seed
    );
    let values = rows(r);
    let map = heatmap::Heatmap {
        title: &title,
        rows: &stage_labels(r, "after "),
        columns: &r.environments,
        values: &values,
    };
    let path = out.join(format!("matrix-{}-{name}.png", run.dataset));
    canvas::write_png(&path, map.size(), |root| map.draw(root))
}

/// A run's training curves; `Ok(false)` when it has no `steps.jsonl`.
fn draw_curves(out: &Path, run: &Run) -> anyhow::Result<bool> {
    let r = &run.result;
    let name = file_name(&run.dir);
    let title = format!(
        "Training · {} · {} ({}, seed {}) · {name}",
        run.dataset, r.spec.method.name, r.spec.aggregator, r.spec.seed
    );
    let png = out.join(format!("curves-{}-{name}.png", run.dataset));
    training::draw(&png, &run.dir.join("steps.jsonl"), &title)
}

/// Fig. 4 of one dataset; `false` when fewer than two strategies have runs.
fn draw_fig4(out: &Path, runs: &[Run], dataset: &str) -> anyhow::Result<bool> {
    let mut series = Vec::new();
    let mut stages = Vec::new();
    let mut csv = String::from("miner,colour,row,r100p_first_env\n");
    for (method, label, colour) in MINERS {
        let Some(run) = latest(runs, dataset, method) else {
            continue;
        };
        let first: Vec<f64> = rows(&run.result).iter().map(|row| row[0]).collect();
        for (i, v) in first.iter().enumerate() {
            csv += &format!(
                "{label},#{:02x}{:02x}{:02x},{i},{v:.6}\n",
                colour.0, colour.1, colour.2
            );
        }
        if stages.is_empty() {
            stages = stage_labels(&run.result, "");
        }
        series.push(curves::Series {
            label: label.to_string(),
            colour: *colour,
            values: first,
        });
    }
    if series.len() < 2 {
        return Ok(false);
    }
    let first_env = stages.get(1).cloned().unwrap_or_default();
    let title = format!("Fig. 4 · {dataset}: R@100P on {first_env} by mining strategy");
    let chart = curves::Curves {
        title: &title,
        stages: &stages,
        y_desc: &format!("R@100P on {first_env}"),
        series: &series,
    };
    canvas::write_png(
        &out.join(format!("fig4-{dataset}.png")),
        chart.size(),
        |root| chart.draw(root),
    )?;
    viper_runner::atomic::write_bytes(&out.join(format!("fig4-{dataset}.csv")), csv.as_bytes())?;
    Ok(true)
}

/// Fig. 3 of one dataset, or why it cannot be drawn (a missing run).
fn draw_fig3(
    out: &Path,
    runs: &[Run],
    dataset: &str,
    runs_dir: &Path,
) -> anyhow::Result<Result<PathBuf, String>> {
    let mut chosen = Vec::new();
    for (method, label) in retrieval::METHODS {
        match latest(runs, dataset, method) {
            Some(run) => chosen.push((label.to_string(), run.dir.clone())),
            None => {
                return Ok(Err(format!(
                    "fig3-{dataset}: skipped, no finished {method} run (gem, seed 0) in {}",
                    runs_dir.join(dataset).display()
                )))
            }
        }
    }
    retrieval::fig3(out, dataset, &chosen).map(Ok)
}

/// Draws every figure for the finished runs of a profile.
pub fn run(args: FigureArgs) -> anyhow::Result<()> {
    let start = std::time::Instant::now();
    let runs_dir = cells::output_dir().join("runs").join(&args.profile);
    let runs = finished_runs(&runs_dir)?;
    let make = format!(
        "`cargo xtask bench-table --profile {p}` and `cargo xtask ablation --profile {p}`",
        p = args.profile
    );
    if runs.is_empty() {
        anyhow::bail!(
            "no finished runs under {}; run {make} first",
            runs_dir.display()
        );
    }
    let out = cells::output_dir().join("figures").join(&args.profile);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = 0;
    let mut failed = Vec::new();
    for run in &runs {
        draw_matrix(&out, run)?;
        written += 1;
        // A malformed steps.jsonl fails this figure only, like Fig. 3 below.
        match draw_curves(&out, run) {
            Ok(true) => written += 1,
            Ok(false) => {}
            Err(e) => failed.push(format!(
                "curves-{}-{}: {e:#}",
                run.dataset,
                file_name(&run.dir)
            )),
        }
    }
    let datasets: std::collections::BTreeSet<&str> =
        runs.iter().map(|r| r.dataset.as_str()).collect();
    let mut skipped = Vec::new();
    for dataset in datasets {
        if draw_fig4(&out, &runs, dataset)? {
            written += 1;
        } else {
            skipped.push(format!(
                "fig4-{dataset}: skipped, fewer than two mining strategies have finished runs in {}",
                runs_dir.join(dataset).display()
            ));
        }
        // A run that cannot be used (no model, other data) fails this figure only: the other
        // datasets' figures are still drawn, and the task fails at the end.
        match draw_fig3(&out, &runs, dataset, &runs_dir) {
            Ok(Ok(_)) => written += 1,
            Ok(Err(why)) => skipped.push(why),
            Err(e) => failed.push(format!("fig3-{dataset}: {e:#}")),
        }
    }
    for why in &skipped {
        eprintln!("{why}");
    }
    if !skipped.is_empty() {
        eprintln!("(run {make} to make the missing runs)");
    }
    eprintln!(
        "wrote {written} figure(s) to {} in {:.1} s",
        out.display(),
        start.elapsed().as_secs_f64()
    );
    if !failed.is_empty() {
        anyhow::bail!(
            "{} figure(s) failed:\n  {}",
            failed.len(),
            failed.join("\n  ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fig3_names_the_missing_run_instead_of_failing() {
        let dir = tempfile::tempdir().unwrap();
        let why = draw_fig3(dir.path(), &[], "nordland", Path::new("/runs/quick"))
            .unwrap()
            .unwrap_err();
        assert!(
            why.contains("no finished viper run (gem, seed 0) in /runs/quick/nordland"),
            "{why}"
        );
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    }
}
