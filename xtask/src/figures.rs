//! `cargo xtask figures`: PNG figures from finished runs under `target/viper/runs/<profile>/`.
//!
//! * `matrix-<dataset>-<method>-<aggregator>-s<seed>.png`: the evaluation matrix as a heatmap,
//!   one cell per (row, environment), row 0 = before training, dark = 0, bright = 1.
//! * `fig4-<dataset>.png`: R@100P on the first environment after each environment (x = row of
//!   the matrix, before training first), one line per mining strategy; colours and data in
//!   `fig4-<dataset>.csv` (plotters is built without a font backend, so the PNGs hold no text).
//!
//! Not yet: Fig. 3 (query and top-1 images), which needs descriptors of the final models.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context};
use clap::Args;
use plotters::prelude::*;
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

/// A colour ramp from dark blue (0) through green to yellow (1).
pub fn ramp(v: f64) -> RGBColor {
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let lerp = |a: f64, b: f64, t: f64| (a + (b - a) * t).round() as u8;
    if v < 0.5 {
        let t = v / 0.5;
        RGBColor(
            lerp(68.0, 33.0, t),
            lerp(1.0, 145.0, t),
            lerp(84.0, 140.0, t),
        )
    } else {
        let t = (v - 0.5) / 0.5;
        RGBColor(
            lerp(33.0, 253.0, t),
            lerp(145.0, 231.0, t),
            lerp(140.0, 37.0, t),
        )
    }
}

fn results(profile: &str) -> anyhow::Result<Vec<(PathBuf, RunResult)>> {
    let root = cells::output_dir().join("runs").join(profile);
    let mut out = Vec::new();
    let Ok(datasets) = std::fs::read_dir(&root) else {
        return Ok(out);
    };
    for d in datasets.flatten() {
        for run in std::fs::read_dir(d.path())?.flatten() {
            let path = run.path().join("result.json");
            if path.is_file() {
                out.push((run.path(), read_json(&path)?));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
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

fn heatmap(path: &Path, values: &[Vec<f64>]) -> anyhow::Result<()> {
    const CELL: u32 = 40;
    let (h, w) = (
        values.len() as u32,
        values.first().map_or(0, Vec::len) as u32,
    );
    let root = BitMapBackend::new(path, (w * CELL, h * CELL)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
    for (i, row) in values.iter().enumerate() {
        for (j, &v) in row.iter().enumerate() {
            let (x, y) = (j as i32 * CELL as i32, i as i32 * CELL as i32);
            let rect = Rectangle::new(
                [(x, y), (x + CELL as i32 - 1, y + CELL as i32 - 1)],
                ramp(v).filled(),
            );
            root.draw(&rect).map_err(|e| anyhow!("{e:?}"))?;
        }
    }
    root.present()
        .map_err(|e| anyhow!("{}: {e:?}", path.display()))
}

fn lines(path: &Path, series: &[(RGBColor, Vec<f64>)]) -> anyhow::Result<()> {
    let (w, h, pad) = (480i32, 320i32, 20i32);
    let root = BitMapBackend::new(path, (w as u32, h as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
    let n = series.iter().map(|s| s.1.len()).max().unwrap_or(1).max(2);
    let x = |i: usize| pad + (i as i32) * (w - 2 * pad) / (n as i32 - 1);
    let y = |v: f64| h - pad - (v.clamp(0.0, 1.0) * (h - 2 * pad) as f64) as i32;
    let axis = PathElement::new(
        vec![(pad, pad), (pad, h - pad), (w - pad, h - pad)],
        BLACK.stroke_width(1),
    );
    root.draw(&axis).map_err(|e| anyhow!("{e:?}"))?;
    for (colour, values) in series {
        let points: Vec<(i32, i32)> = values
            .iter()
            .enumerate()
            .map(|(i, &v)| (x(i), y(v)))
            .collect();
        root.draw(&PathElement::new(points.clone(), colour.stroke_width(2)))
            .map_err(|e| anyhow!("{e:?}"))?;
        for p in points {
            root.draw(&Circle::new(p, 3, colour.filled()))
                .map_err(|e| anyhow!("{e:?}"))?;
        }
    }
    root.present()
        .map_err(|e| anyhow!("{}: {e:?}", path.display()))
}

/// Draws every figure for the finished runs of a profile.
pub fn run(args: FigureArgs) -> anyhow::Result<()> {
    let runs = results(&args.profile)?;
    if runs.is_empty() {
        anyhow::bail!(
            "no finished runs under {}; run `cargo xtask bench-table --profile {p}` and `cargo xtask ablation --profile {p}` first",
            cells::output_dir().join("runs").join(&args.profile).display(),
            p = args.profile
        );
    }
    let out = cells::output_dir().join("figures").join(&args.profile);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = 0;
    for (dir, r) in &runs {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let dataset = dir
            .parent()
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        heatmap(&out.join(format!("matrix-{dataset}-{name}.png")), &rows(r))?;
        written += 1;
    }
    let datasets: std::collections::BTreeSet<String> = runs
        .iter()
        .filter_map(|(d, _)| {
            d.parent()?
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
        })
        .collect();
    for dataset in datasets {
        let mut series = Vec::new();
        let mut csv = String::from("miner,colour,row,r100p_first_env\n");
        for (method, label, colour) in MINERS {
            let Some((_, r)) = runs.iter().find(|(d, r)| {
                r.spec.method.name == *method
                    && r.spec.aggregator == "gem"
                    && r.spec.seed == 0
                    && d.parent()
                        .and_then(|p| p.file_name())
                        .is_some_and(|n| n.to_string_lossy() == dataset)
            }) else {
                continue;
            };
            let first: Vec<f64> = rows(r).iter().map(|row| row[0]).collect();
            for (i, v) in first.iter().enumerate() {
                csv += &format!(
                    "{label},#{:02x}{:02x}{:02x},{i},{v:.6}\n",
                    colour.0, colour.1, colour.2
                );
            }
            series.push((*colour, first));
        }
        if series.len() > 1 {
            lines(&out.join(format!("fig4-{dataset}.png")), &series)?;
            viper_runner::atomic::write_bytes(
                &out.join(format!("fig4-{dataset}.csv")),
                csv.as_bytes(),
            )?;
            written += 1;
        }
    }
    eprintln!(
        "wrote {written} figure(s) to {} (Fig. 3 is not implemented yet)",
        out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_ends_and_middle() {
        assert_eq!(ramp(0.0), RGBColor(68, 1, 84));
        assert_eq!(ramp(0.5), RGBColor(33, 145, 140));
        assert_eq!(ramp(1.0), RGBColor(253, 231, 37));
        // out of range and NaN clamp to the ends
        assert_eq!(ramp(2.0), ramp(1.0));
        assert_eq!(ramp(f64::NAN), ramp(0.0));
    }

    #[test]
    fn heatmap_has_one_block_per_cell() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.png");
        heatmap(&path, &[vec![0.0, 1.0], vec![0.5, 0.25], vec![1.0, 0.0]]).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        // 2 columns × 3 rows of 40 px
        assert_eq!(img.dimensions(), (80, 120));
        assert_eq!(img.get_pixel(10, 10).0, [68, 1, 84]);
        assert_eq!(img.get_pixel(50, 10).0, [253, 231, 37]);
        assert_eq!(img.get_pixel(10, 50).0, [33, 145, 140]);
    }
}
