//! Fig. 3: top-1 retrieval on the first environment after training on all of them, for VIPeR,
//! AirLoop and InCloud (GeM). Each row is one query of the first environment's test set; each
//! method's column shows the test frame its final model ranks first (the query itself left out),
//! framed green when it is relevant by the test rule and red when not, with its distance from the
//! query (Δ frames, metres or sIoU, as in the paper) and cosine similarity.

use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use serde_json::json;
use viper_runner::retrieval::{display_image, FinalModel, Match, RgbImage, TestJudge};

use super::canvas::{plot_err, SANS};

/// The methods of Fig. 3: (method name in the run spec, label).
pub const METHODS: &[(&str, &str)] = &[
    ("viper", "VIPeR"),
    ("airloop", "AirLoop"),
    ("incloud", "InCloud"),
];

/// Queries shown.
pub const QUERIES: usize = 5;

const GREEN: RGBColor = RGBColor(30, 150, 60);
const RED: RGBColor = RGBColor(205, 35, 35);
const TILE_H: usize = 150;
const BORDER: u32 = 5;
const GAP: u32 = 16;
const HEADER: u32 = 96;
const CAPTION: u32 = 26;

/// One method's retrieval on the first environment.
struct MethodTop1 {
    label: String,
    run: PathBuf,
    matches: Vec<Match>,
    correct: Vec<bool>,
}

/// `k` queries, deterministic: evenly spaced among those where the methods disagree (some
/// right, some wrong), topped up with evenly spaced others; in index order.
pub fn choose_queries(correct: &[Vec<bool>], k: usize) -> Vec<usize> {
    let n = correct.first().map_or(0, Vec::len);
    let (disagree, agree): (Vec<usize>, Vec<usize>) =
        (0..n).partition(|&q| correct.iter().any(|c| c[q]) && correct.iter().any(|c| !c[q]));
    let spaced = |from: &[usize], m: usize| -> Vec<usize> {
        let m = m.min(from.len());
        // (i + ½)·len/m: the centres of m equal slices.
        (0..m)
            .map(|i| from[((2 * i + 1) * from.len()) / (2 * m)])
            .collect()
    };
    let mut chosen = spaced(&disagree, k);
    chosen.extend(spaced(&agree, k - chosen.len()));
    chosen.sort_unstable();
    chosen
}

/// Draws `fig3-<dataset>.png` and writes `fig3-<dataset>.json` from the three finished runs
/// (`runs` in [`METHODS`] order); returns the PNG path.
pub fn fig3(out: &Path, dataset: &str, runs: &[(String, PathBuf)]) -> anyhow::Result<PathBuf> {
    let mut models = Vec::new();
    for (label, run) in runs {
        let model = FinalModel::load(run)
            .with_context(|| format!("Fig. 3: the {label} run in {}", run.display()))?;
        models.push((label.clone(), run.clone(), model));
    }
    let first = &models[0].2;
    let envs = first.dataset().spec().environments.clone();
    let env = envs
        .first()
        .context("the dataset has no environments")?
        .clone();
    let judge = TestJudge::new(first.dataset(), &env)?;
    let mut methods = Vec::new();
    for (label, run, model) in &models {
        let theirs = TestJudge::new(model.dataset(), &env)
            .with_context(|| format!("{label} run in {}", run.display()))?;
        anyhow::ensure!(
            theirs.frames() == judge.frames(),
            "the {label} run ({}) has other test frames on {env} than the {} run ({}): \
             they were trained on different datasets",
            run.display(),
            models[0].0,
            models[0].1.display()
        );
        let matches = model.top1(&env)?;
        let correct = matches
            .iter()
            .enumerate()
            .map(|(q, m)| judge.relevant(q, m.index))
            .collect();
        methods.push(MethodTop1 {
            label: label.clone(),
            run: run.clone(),
            matches,
            correct,
        });
    }
    let correct: Vec<Vec<bool>> = methods.iter().map(|m| m.correct.clone()).collect();
    let queries = choose_queries(&correct, QUERIES);
    let [h, w] = first.dataset().spec().image_size;
    let tile = [TILE_H, (TILE_H * w).div_ceil(h)];
    let ds = first.dataset();
    let frames = judge.frames();
    let mut rows = Vec::new();
    for &q in &queries {
        let query = display_image(ds, &frames[q], tile)?;
        let mut cells = Vec::new();
        for m in &methods {
            let hit = m.matches[q];
            cells.push(display_image(ds, &frames[hit.index], tile)?);
        }
        rows.push((query, cells));
    }
    let title = format!(
        "Top-1 retrieval on {env} ({dataset}) after training on all {} environments",
        envs.len()
    );
    let png = out.join(format!("fig3-{dataset}.png"));
    let layout = Layout {
        tile: (tile[1] as u32, tile[0] as u32),
        columns: 1 + methods.len() as u32,
        rows: queries.len() as u32,
    };
    super::canvas::write_png(&png, layout.size(), |root| {
        draw(root, &layout, &title, &methods, &queries, &judge, &rows)
    })?;
    let record = json!({
        "dataset": dataset,
        "environment": env,
        "trained_on": envs,
        "rule": "top-1 = the most similar other test frame (cosine of the final model's L2-normalised descriptors); correct = relevant by the dataset's test rule",
        "methods": methods.iter().map(|m| json!({
            "method": m.label,
            "run": m.run,
            "top1_correct": m.correct.iter().filter(|&&c| c).count() as f64 / m.correct.len() as f64,
            "queries": m.correct.len(),
        })).collect::<Vec<_>>(),
        "shown": queries.iter().map(|&q| json!({
            "query": q,
            "frame": frames[q].image,
            "matches": methods.iter().map(|m| {
                let hit = m.matches[q];
                json!({
                    "method": m.label,
                    "index": hit.index,
                    "frame": frames[hit.index].image,
                    "similarity": hit.similarity,
                    "correct": m.correct[q],
                    "separation": judge.separation(q, hit.index).to_string(),
                })
            }).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    });
    viper_runner::atomic::write_json(&out.join(format!("fig3-{dataset}.json")), &record)?;
    Ok(png)
}

/// Pixel geometry of the grid.
struct Layout {
    /// Image tile (w, h).
    tile: (u32, u32),
    columns: u32,
    rows: u32,
}

impl Layout {
    fn cell(&self) -> (u32, u32) {
        (
            self.tile.0 + 2 * BORDER + GAP,
            self.tile.1 + 2 * BORDER + CAPTION + GAP / 2,
        )
    }

    fn size(&self) -> (u32, u32) {
        let (cw, ch) = self.cell();
        (
            (GAP + self.columns * cw).max(760),
            HEADER + self.rows * ch + GAP,
        )
    }

    /// Top-left corner of the tile (inside its border) at (row, column).
    fn origin(&self, row: u32, column: u32) -> (i32, i32) {
        let (cw, ch) = self.cell();
        let left = (self.size().0 - self.columns * cw) / 2 + GAP / 2;
        (
            (left + column * cw + BORDER) as i32,
            (HEADER + row * ch + BORDER) as i32,
        )
    }
}

fn blit(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    img: &RgbImage,
    (x0, y0): (i32, i32),
) -> anyhow::Result<()> {
    for (p, [r, g, b]) in img.pixels.iter().enumerate() {
        let (x, y) = ((p % img.width) as i32, (p / img.width) as i32);
        root.draw_pixel((x0 + x, y0 + y), &RGBColor(*r, *g, *b))
            .map_err(plot_err)?;
    }
    Ok(())
}

fn draw(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    layout: &Layout,
    title: &str,
    methods: &[MethodTop1],
    queries: &[usize],
    judge: &TestJudge,
    rows: &[(RgbImage, Vec<RgbImage>)],
) -> anyhow::Result<()> {
    let centre = Pos::new(HPos::Center, VPos::Top);
    let (w, _) = layout.size();
    root.draw(&Text::new(
        title.to_string(),
        (w as i32 / 2, 10),
        (SANS, 18).into_font().color(&BLACK).pos(centre),
    ))
    .map_err(plot_err)?;
    let (tw, th) = (layout.tile.0 as i32, layout.tile.1 as i32);
    let mut headers = vec![("query".to_string(), String::new())];
    for m in methods {
        let hits = m.correct.iter().filter(|&&c| c).count();
        headers.push((
            m.label.clone(),
            format!("top-1 correct {hits}/{}", m.correct.len()),
        ));
    }
    for (c, (name, note)) in headers.iter().enumerate() {
        let (x, y) = layout.origin(0, c as u32);
        let mid = x + tw / 2;
        root.draw(&Text::new(
            name.clone(),
            (mid, y - 58),
            (SANS, 17).into_font().color(&BLACK).pos(centre),
        ))
        .map_err(plot_err)?;
        root.draw(&Text::new(
            note.clone(),
            (mid, y - 34),
            (SANS, 13)
                .into_font()
                .color(&RGBColor(80, 80, 80))
                .pos(centre),
        ))
        .map_err(plot_err)?;
    }
    let b = BORDER as i32;
    let caption = |text: String, (x, y): (i32, i32), colour: RGBColor| {
        Text::new(
            text,
            (x + tw / 2, y + th + b + 5),
            (SANS, 13).into_font().color(&colour).pos(centre),
        )
    };
    for (r, ((query, cells), &q)) in rows.iter().zip(queries).enumerate() {
        let (x, y) = layout.origin(r as u32, 0);
        root.draw(&Rectangle::new(
            [(x - b, y - b), (x + tw + b - 1, y + th + b - 1)],
            RGBColor(60, 60, 60).filled(),
        ))
        .map_err(plot_err)?;
        blit(root, query, (x, y))?;
        root.draw(&caption(format!("test frame {q}"), (x, y), BLACK))
            .map_err(plot_err)?;
        for (c, (m, img)) in methods.iter().zip(cells).enumerate() {
            let (x, y) = layout.origin(r as u32, c as u32 + 1);
            let ok = m.correct[q];
            let colour = if ok { GREEN } else { RED };
            root.draw(&Rectangle::new(
                [(x - b, y - b), (x + tw + b - 1, y + th + b - 1)],
                colour.filled(),
            ))
            .map_err(plot_err)?;
            blit(root, img, (x, y))?;
            let hit = m.matches[q];
            let text = format!(
                "{} {}  cos {:.3}",
                if ok { "✓" } else { "✗" },
                judge.separation(q, hit.index),
                hit.similarity
            );
            root.draw(&caption(text, (x, y), colour))
                .map_err(plot_err)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queries_prefer_disagreement_then_spread() {
        // 10 queries, two methods; they disagree on 2, 5 and 7 only.
        let mut a = vec![true; 10];
        let mut b = vec![true; 10];
        a[2] = false;
        b[5] = false;
        a[7] = false;
        b[0] = false;
        a[0] = false; // both wrong on 0: agreement
        let chosen = choose_queries(&[a, b], 5);
        // the 3 disagreements, then 2 of the 7 others [0, 1, 3, 4, 6, 8, 9] at the centres of
        // two halves: indices (1·7)/4 = 1 → 1 and (3·7)/4 = 5 → 8.
        assert_eq!(chosen, vec![1, 2, 5, 7, 8]);
        // Fewer queries than asked for: all of them.
        assert_eq!(choose_queries(&[vec![true, false]], 5), vec![0, 1]);
        // Evenly spaced among 6 disagreements when 3 are asked: (2i+1)·6/6 = 1, 3, 5.
        let x = vec![true; 6];
        let y = vec![false; 6];
        assert_eq!(choose_queries(&[x, y], 3), vec![1, 3, 5]);
    }
}
