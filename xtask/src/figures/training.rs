//! Training curves of one run from its per-step log `steps.jsonl` (one JSON object per
//! optimizer step), drawn the way TensorBoard users expect: the loss terms over the global step,
//! smoothed with TensorBoard's debiased exponential moving average (smoothing 0.6) over the faint
//! raw values, then the adaptive miner's ranks and the memory sizes in panels below sharing the
//! x axis, with a dashed line and the environment's name where each environment starts.
//!
//! Only these fields of a line are read (each may be null or absent; others are ignored):
//!
//! ```text
//! {"env":"spring","env_index":0,"step":57,
//!  "losses":{"triplet":0.81,"rmas":0.0012},"total":0.812,
//!  "miner_rank":{"positive":0,"negative":2},"memory":{"sensory":500,"working":120}}
//! ```
//!
//! A step at or before one already read (a resumed run that repeats steps after its last
//! checkpoint) replaces the records from that step on.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::ops::Range;
use std::path::Path;

use anyhow::Context;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Deserialize;

use super::canvas::{label_width, plot_err, SANS};

/// TensorBoard's default smoothing weight.
pub const SMOOTHING: f64 = 0.6;
/// The most points drawn per raw series (longer series are decimated).
pub const MAX_POINTS: usize = 2000;

/// The most points of a smoothed line (about the plot's width in pixels).
pub const SMOOTH_POINTS: usize = 1000;

/// Canvas width and the parts of its height.
const WIDTH: u32 = 1100;
const TITLE_H: u32 = 34;
const LOSS_H: u32 = 360;
const LOWER_H: u32 = 190;
const X_LABELS_H: u32 = 46;
/// Width of the legend column right of the panels.
const LEGEND_W: u32 = 170;
/// Width of the y tick labels and description.
const Y_LABELS_W: u32 = 78;
/// Height of the strip above the loss panel holding the environment names.
const ENV_STRIP_H: u32 = 22;

/// One line of `steps.jsonl` (the fields drawn).
#[derive(Deserialize)]
struct Record {
    env: Option<String>,
    env_index: Option<u64>,
    step: Option<u64>,
    losses: Option<BTreeMap<String, Option<f64>>>,
    total: Option<f64>,
    miner_rank: Option<Ranks>,
    memory: Option<BTreeMap<String, Option<f64>>>,
}

#[derive(Deserialize)]
struct Ranks {
    positive: Option<f64>,
    negative: Option<f64>,
}

/// A named series of (step, value) points, in step order.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend label (the JSON key).
    pub name: String,
    /// (global step, value); steps where the value is null are left out.
    pub points: Vec<(f64, f64)>,
}

/// Where an environment's training starts.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvStart {
    /// Environment name (`env`, or `environment <env_index>` when null).
    pub name: String,
    /// Its first global step.
    pub step: u64,
}

/// The series of one `steps.jsonl`.
#[derive(Debug, Clone, PartialEq)]
pub struct Training {
    /// First and last global step.
    pub steps: (u64, u64),
    /// Each weighted loss term (`triplet` first, then by name), then `total` when there is more
    /// than one term.
    pub losses: Vec<Series>,
    /// The adaptive miner's `negative` then `positive` rank (empty for other miners).
    pub ranks: Vec<Series>,
    /// Memory sizes by stage (empty when never logged).
    pub memory: Vec<Series>,
    /// Every environment in training order with its first step (a boundary is drawn at each but
    /// the first).
    pub environments: Vec<EnvStart>,
}

/// Reads `steps.jsonl` (`None` when it holds no step); a line that is not a JSON object of
/// the expected shape is an error naming `path:line`. Blank lines are skipped.
pub fn read_steps(path: &Path) -> anyhow::Result<Option<Training>> {
    let records = read_records(path)?;
    Ok((!records.is_empty()).then(|| series(&records)))
}

/// The records of `steps.jsonl` with their global steps, repeated steps replaced.
fn read_records(path: &Path) -> anyhow::Result<Vec<(u64, Record)>> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut records: Vec<(u64, Record)> = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("reading {}:{}", path.display(), i + 1))?;
        if line.trim().is_empty() {
            continue;
        }
        let record: Record = serde_json::from_str(&line)
            .with_context(|| format!("{}:{}: not a steps.jsonl record", path.display(), i + 1))?;
        let last = records.last().map(|(s, _)| *s);
        let step = record.step.unwrap_or(last.map_or(1, |s| s + 1));
        if last.is_some_and(|s| step <= s) {
            // A resumed run repeats the steps after its checkpoint: the later records win.
            records.retain(|(s, _)| *s < step);
        }
        records.push((step, record));
    }
    Ok(records)
}

/// Pushes `value` at `step` onto the series `name` of `map`.
fn push(map: &mut BTreeMap<String, Vec<(f64, f64)>>, name: &str, step: u64, value: Option<f64>) {
    if let Some(v) = value.filter(|v| v.is_finite()) {
        map.entry(name.to_string())
            .or_default()
            .push((step as f64, v));
    }
}

/// `map`'s series, those named in `first` first (in that order), the others by name.
fn ordered(map: BTreeMap<String, Vec<(f64, f64)>>, first: &[&str]) -> Vec<Series> {
    let mut out: Vec<Series> = map
        .into_iter()
        .map(|(name, points)| Series { name, points })
        .collect();
    out.sort_by_key(|s| {
        first
            .iter()
            .position(|f| *f == s.name)
            .unwrap_or(first.len())
    });
    out
}

fn series(records: &[(u64, Record)]) -> Training {
    let mut losses = BTreeMap::new();
    let mut total = Vec::new();
    let mut ranks = BTreeMap::new();
    let mut memory = BTreeMap::new();
    let mut environments: Vec<EnvStart> = Vec::new();
    let mut current: Option<(Option<u64>, Option<&str>)> = None;
    for (step, r) in records {
        let step = *step;
        let env = (r.env_index, r.env.as_deref());
        // A new environment where env_index changes (the name when there is no index).
        let changed = match current {
            None => true,
            Some((Some(i), _)) if r.env_index.is_some() => r.env_index != Some(i),
            Some((_, name)) => r.env.is_some() && r.env.as_deref() != name,
        };
        if changed {
            let name = match (r.env.as_deref(), r.env_index) {
                (Some(n), _) => n.to_string(),
                (None, Some(i)) => format!("environment {i}"),
                (None, None) => "?".to_string(),
            };
            environments.push(EnvStart { name, step });
        }
        current = Some(env);
        for (name, v) in r.losses.iter().flatten() {
            push(&mut losses, name, step, *v);
        }
        if let Some(v) = r.total.filter(|v| v.is_finite()) {
            total.push((step as f64, v));
        }
        if let Some(m) = &r.miner_rank {
            push(&mut ranks, "negative", step, m.negative);
            push(&mut ranks, "positive", step, m.positive);
        }
        for (name, v) in r.memory.iter().flatten() {
            push(&mut memory, name, step, *v);
        }
    }
    let mut losses = ordered(losses, &["triplet"]);
    if losses.len() > 1 && !total.is_empty() {
        losses.push(Series {
            name: "total".into(),
            points: total,
        });
    }
    Training {
        steps: (records[0].0, records[records.len() - 1].0),
        losses,
        ranks: ordered(ranks, &["negative", "positive"]),
        memory: ordered(
            memory,
            &["sensory", "working", "long_term", "queue", "pairs"],
        ),
        environments,
    }
}

/// TensorBoard's smoothing: an exponential moving average with weight `w` on the previous
/// value, debiased by `1 − w^n` after `n` values (so the first smoothed value is the first raw
/// one).
pub fn ema(values: &[f64], w: f64) -> Vec<f64> {
    let mut last = 0.0;
    let mut n = 0;
    values
        .iter()
        .map(|&v| {
            last = last * w + (1.0 - w) * v;
            n += 1;
            let debias = 1.0 - w.powi(n);
            if debias > 0.0 {
                last / debias
            } else {
                v
            }
        })
        .collect()
}

/// At most `max` points of `points` (≥ 2): the lowest and highest of each of `max / 2` equal
/// runs of points, in step order, so spikes survive.
pub fn decimate(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    if points.len() <= max {
        return points.to_vec();
    }
    let buckets = (max / 2).max(1);
    let mut out = Vec::with_capacity(2 * buckets);
    for b in 0..buckets {
        let run = &points[b * points.len() / buckets..(b + 1) * points.len() / buckets];
        let lo = run
            .iter()
            .enumerate()
            .min_by(|a, b| a.1 .1.total_cmp(&b.1 .1));
        let hi = run
            .iter()
            .enumerate()
            .max_by(|a, b| a.1 .1.total_cmp(&b.1 .1));
        if let (Some((i, &l)), Some((j, &h))) = (lo, hi) {
            match i.cmp(&j) {
                std::cmp::Ordering::Less => out.extend([l, h]),
                std::cmp::Ordering::Greater => out.extend([h, l]),
                std::cmp::Ordering::Equal => out.push(l),
            }
        }
    }
    out
}

/// At most `max` points of `points`: the mean step and value of each of `max` equal runs of
/// points (for smoothed lines: about one point per pixel column reads as a line, where
/// several zigzag into a band).
pub fn decimate_mean(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    if points.len() <= max {
        return points.to_vec();
    }
    let buckets = max.max(1);
    (0..buckets)
        .map(|b| {
            let run = &points[b * points.len() / buckets..(b + 1) * points.len() / buckets];
            let n = run.len() as f64;
            let (x, y) = run.iter().fold((0.0, 0.0), |(x, y), p| (x + p.0, y + p.1));
            (x / n, y / n)
        })
        .collect()
}

/// Tab10 colours after blue; `triplet` (blue) and `total` (grey) keep theirs in every figure.
const PALETTE: &[RGBColor] = &[
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];
const TRIPLET: RGBColor = RGBColor(31, 119, 180);
const TOTAL: RGBColor = RGBColor(150, 150, 150);

/// Colours of `series` in order: `triplet` blue, `total` grey, the rest from the palette.
fn colours(series: &[Series]) -> Vec<RGBColor> {
    let mut next = 0;
    series
        .iter()
        .map(|s| match s.name.as_str() {
            "triplet" => TRIPLET,
            "total" => TOTAL,
            _ => {
                next += 1;
                PALETTE[(next - 1) % PALETTE.len()]
            }
        })
        .collect()
}

/// A tick label: integers plainly, small and large values in short scientific notation.
fn tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        return "0".into();
    }
    if !(1e-3..1e5).contains(&a) {
        let s = format!("{v:.1e}");
        return s.replace(".0e", "e");
    }
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

/// One line to draw.
struct Line {
    points: Vec<(f64, f64)>,
    style: ShapeStyle,
}

/// One panel: its lines, legend and y axis.
struct Panel {
    y_desc: String,
    lines: Vec<Line>,
    legend: Vec<(String, RGBColor)>,
    /// A grey note under the legend.
    note: Option<String>,
    /// (lo, hi) of the y axis; log scale when `log`.
    y: (f64, f64),
    log: bool,
    /// Counts (ranks, sizes): no tick labels below 0.
    counts: bool,
}

/// The y range of `lines` padded by 5 % of the span (log: by a factor).
fn y_range(lines: &[Line], log: bool) -> (f64, f64) {
    let values = || {
        lines
            .iter()
            .flat_map(|l| l.points.iter().map(|p| p.1))
            .filter(|v| v.is_finite() && (!log || *v > 0.0))
    };
    let lo = values().fold(f64::INFINITY, f64::min);
    let hi = values().fold(f64::NEG_INFINITY, f64::max);
    if lo > hi {
        return if log { (0.1, 1.0) } else { (0.0, 1.0) };
    }
    if log {
        let (lo, hi) = if hi / lo < 1.5 {
            (lo / 1.5, hi * 1.5)
        } else {
            (lo, hi)
        };
        return (lo / 1.25, hi * 1.25);
    }
    let pad = if hi > lo {
        0.05 * (hi - lo)
    } else {
        0.5_f64.max(0.05 * hi.abs())
    };
    (lo - pad, hi + pad)
}

impl Training {
    /// The loss panel: raw values faint, EMA-smoothed solid; log y when the positive values
    /// span more than two decades.
    fn loss_panel(&self) -> Panel {
        let colours = colours(&self.losses);
        let positive = || {
            self.losses
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.1))
                .filter(|v| *v > 0.0)
        };
        let lo = positive().fold(f64::INFINITY, f64::min);
        let hi = positive().fold(f64::NEG_INFINITY, f64::max);
        let log = lo <= hi && hi / lo > 100.0;
        let mut lines = Vec::new();
        let mut smoothed = Vec::new();
        for (s, &colour) in self.losses.iter().zip(&colours) {
            let is_total = s.name == "total";
            let raw: Vec<f64> = s.points.iter().map(|p| p.1).collect();
            let ema: Vec<(f64, f64)> = s
                .points
                .iter()
                .zip(ema(&raw, SMOOTHING))
                .map(|(p, v)| (p.0, v))
                .collect();
            let keep = |p: &&(f64, f64)| !log || p.1 > 0.0;
            let raw: Vec<(f64, f64)> = s.points.iter().filter(keep).copied().collect();
            let ema: Vec<(f64, f64)> = ema.iter().filter(keep).copied().collect();
            let ema = Line {
                points: decimate_mean(&ema, SMOOTH_POINTS),
                style: colour.stroke_width(2),
            };
            if is_total {
                // The total (close to the largest term) smoothed only, under the terms: it
                // shows where the terms' sum departs from the largest.
                lines.insert(0, ema);
                continue;
            }
            lines.push(Line {
                points: decimate(&raw, MAX_POINTS),
                style: colour.mix(0.22).stroke_width(1),
            });
            smoothed.push(ema);
        }
        // The smoothed lines over every raw one.
        lines.extend(smoothed);
        let y = y_range(&lines, log);
        Panel {
            y_desc: if log {
                "weighted loss (log scale)".into()
            } else {
                "weighted loss".into()
            },
            lines,
            legend: self
                .losses
                .iter()
                .zip(colours)
                .map(|(s, c)| (s.name.clone(), c))
                .collect(),
            note: Some(format!("faint: raw, solid: EMA {SMOOTHING}")),
            y,
            log,
            counts: false,
        }
    }

    /// A panel of unsmoothed lines (miner ranks, memory sizes) from 0 up.
    fn plain_panel(series: &[Series], y_desc: &str, palette_from: usize) -> Panel {
        let colours: Vec<RGBColor> = (0..series.len())
            .map(|i| {
                if palette_from == 0 && i == 0 {
                    TRIPLET
                } else {
                    PALETTE[(palette_from + i) % PALETTE.len()]
                }
            })
            .collect();
        let lines: Vec<Line> = series
            .iter()
            .zip(&colours)
            .map(|(s, c)| Line {
                points: decimate(&s.points, MAX_POINTS),
                style: c.stroke_width(2),
            })
            .collect();
        // Padded below 0 too: a series at 0 stays off the x axis.
        let y = y_range(&lines, false);
        Panel {
            y_desc: y_desc.into(),
            legend: series
                .iter()
                .zip(colours)
                .map(|(s, c)| (s.name.clone(), c))
                .collect(),
            lines,
            note: None,
            y,
            log: false,
            counts: true,
        }
    }

    fn panels(&self) -> Vec<Panel> {
        let mut panels = vec![self.loss_panel()];
        if !self.ranks.is_empty() {
            panels.push(Self::plain_panel(&self.ranks, "miner rank", 2));
        }
        if !self.memory.is_empty() {
            panels.push(Self::plain_panel(&self.memory, "memory size", 0));
        }
        panels
    }

    /// Heights of the panels (the last one with room for the x labels).
    fn heights(&self) -> Vec<u32> {
        let n = 1 + usize::from(!self.ranks.is_empty()) + usize::from(!self.memory.is_empty());
        let mut h: Vec<u32> = (0..n)
            .map(|i| if i == 0 { LOSS_H } else { LOWER_H })
            .collect();
        h[n - 1] += X_LABELS_H;
        h
    }

    /// Canvas size.
    pub fn size(&self) -> (u32, u32) {
        (WIDTH, TITLE_H + self.heights().iter().sum::<u32>())
    }

    /// Draws the figure with `title` on `root` (sized by [`Training::size`]).
    pub fn draw(
        &self,
        title: &str,
        root: &DrawingArea<BitMapBackend<'_>, Shift>,
    ) -> anyhow::Result<()> {
        let root = root.titled(title, (SANS, 17)).map_err(plot_err)?;
        let heights = self.heights();
        let breaks: Vec<u32> = heights
            .iter()
            .scan(0, |acc, h| {
                *acc += h;
                Some(*acc)
            })
            .take(heights.len() - 1)
            .collect();
        let rows = root.split_by_breakpoints([] as [u32; 0], breaks);
        let (first, last) = self.steps;
        let x = if last > first {
            first as f64..last as f64
        } else {
            first as f64 - 0.5..first as f64 + 0.5
        };
        let n = rows.len();
        for (i, (row, panel)) in rows.iter().zip(self.panels()).enumerate() {
            let (chart, legend) = row.split_horizontally(WIDTH - LEGEND_W);
            let opts = PanelOptions {
                x: x.clone(),
                x_labels: i + 1 == n,
                env_names: i == 0,
            };
            let (lo, hi) = panel.y;
            if panel.log {
                self.draw_panel(&chart, (lo..hi).log_scale(), &panel, &opts)?;
            } else {
                self.draw_panel(&chart, lo..hi, &panel, &opts)?;
            }
            draw_legend(&legend, &panel, opts.env_names)?;
        }
        Ok(())
    }

    fn draw_panel<Y>(
        &self,
        area: &DrawingArea<BitMapBackend<'_>, Shift>,
        y: Y,
        panel: &Panel,
        opts: &PanelOptions,
    ) -> anyhow::Result<()>
    where
        Y: AsRangedCoord<Value = f64>,
        Y::CoordDescType: ValueFormatter<f64>,
    {
        let mut chart = ChartBuilder::on(area)
            .margin_top(if opts.env_names { ENV_STRIP_H + 4 } else { 6 })
            .margin_bottom(6)
            .margin_left(10)
            .margin_right(8)
            .x_label_area_size(if opts.x_labels { X_LABELS_H } else { 0 })
            .y_label_area_size(Y_LABELS_W)
            .build_cartesian_2d(opts.x.clone(), y)
            .map_err(plot_err)?;
        let y_label = |v: &f64| {
            if panel.counts && *v < 0.0 {
                String::new()
            } else {
                tick(*v)
            }
        };
        let mut mesh = chart.configure_mesh();
        mesh.x_labels(10)
            .y_labels(6)
            .max_light_lines(3)
            .y_label_formatter(&y_label)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_desc(panel.y_desc.as_str())
            .label_style((SANS, 13))
            .axis_desc_style((SANS, 14))
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(218, 218, 218));
        if opts.x_labels {
            mesh.x_desc("optimizer step (global)");
        }
        mesh.draw().map_err(plot_err)?;
        for line in &panel.lines {
            chart
                .draw_series(LineSeries::new(line.points.iter().copied(), line.style))
                .map_err(plot_err)?;
        }
        // Environment boundaries: a dashed line where each environment but the first starts,
        // and (top panel) every environment's name above the plot, left out where it would
        // run into the previous one.
        let (y_lo, y_hi) = panel.y;
        let grey = RGBColor(90, 90, 90);
        for env in self.environments.iter().skip(1) {
            let s = env.step as f64 - 0.5;
            chart
                .draw_series(DashedLineSeries::new(
                    [(s, y_lo), (s, y_hi)],
                    6,
                    4,
                    grey.stroke_width(1),
                ))
                .map_err(plot_err)?;
        }
        if opts.env_names {
            let base = area.get_base_pixel();
            let font = (SANS, 13).into_font().color(&grey);
            let mut free_from = i32::MIN;
            for (k, env) in self.environments.iter().enumerate() {
                let s = if k == 0 {
                    opts.x.start
                } else {
                    env.step as f64 - 0.5
                };
                let (px, py) = chart.backend_coord(&(s, y_hi));
                let x = px - base.0 + 4;
                if x < free_from {
                    continue;
                }
                let y = py - base.1 - ENV_STRIP_H as i32 + 2;
                area.draw(&Text::new(env.name.clone(), (x, y), font.clone()))
                    .map_err(plot_err)?;
                free_from = x + label_width(std::slice::from_ref(&env.name)) as i32 + 8;
            }
        }
        Ok(())
    }
}

struct PanelOptions {
    x: Range<f64>,
    x_labels: bool,
    env_names: bool,
}

/// The legend of `panel` in its column: a line sample and the name per series.
fn draw_legend(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    panel: &Panel,
    below_strip: bool,
) -> anyhow::Result<()> {
    let top = if below_strip {
        ENV_STRIP_H as i32 + 8
    } else {
        8
    };
    let font = (SANS, 13).into_font();
    for (k, (name, colour)) in panel.legend.iter().enumerate() {
        let y = top + 20 * k as i32;
        area.draw(&PathElement::new(
            vec![(4, y + 7), (28, y + 7)],
            colour.stroke_width(2),
        ))
        .map_err(plot_err)?;
        area.draw(&Text::new(name.clone(), (34, y), font.clone()))
            .map_err(plot_err)?;
    }
    if let Some(note) = &panel.note {
        let y = top + 20 * panel.legend.len() as i32 + 6;
        let grey = (SANS, 12).into_font().color(&RGBColor(110, 110, 110));
        area.draw(&Text::new(note.clone(), (4, y), grey))
            .map_err(plot_err)?;
    }
    Ok(())
}

/// Draws the training curves of `steps` (a `steps.jsonl`) to the PNG `png`; `Ok(false)`, and
/// nothing written, when `steps` does not exist (a run from before the per-step log) or holds
/// no step (every step skipped).
pub fn draw(png: &Path, steps: &Path, title: &str) -> anyhow::Result<bool> {
    if !steps.is_file() {
        return Ok(false);
    }
    let Some(training) = read_steps(steps)? else {
        return Ok(false);
    };
    super::canvas::write_png(png, training.size(), |root| training.draw(title, root))?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::super::canvas::render;
    use super::*;

    fn write(dir: &Path, text: &str) -> std::path::PathBuf {
        let path = dir.join("steps.jsonl");
        std::fs::write(&path, text).unwrap();
        path
    }

    fn line(env: &str, index: u64, step: u64, losses: &str, rank: &str, memory: &str) -> String {
        format!(
            "{{\"env\":\"{env}\",\"env_index\":{index},\"epoch\":0,\"batch\":{step},\"step\":{step},\
             \"images\":28,\"losses\":{losses},\"total\":1.0,\"grad_norm\":1.2,\
             \"miner_rank\":{rank},\"memory\":{memory},\"seconds\":0.2}}\n"
        )
    }

    fn values(s: &Series) -> Vec<(f64, f64)> {
        s.points.clone()
    }

    #[test]
    fn a_hand_written_log_parses_into_series_and_boundaries() {
        let dir = tempfile::tempdir().unwrap();
        let mut text = String::new();
        text += &line(
            "spring",
            0,
            1,
            r#"{"triplet":0.8,"rmas":0.0}"#,
            r#"{"positive":0,"negative":0}"#,
            r#"{"sensory":10,"working":0,"long_term":0}"#,
        );
        text += &line(
            "spring",
            0,
            2,
            r#"{"triplet":0.6,"rmas":null}"#,
            r#"{"positive":0,"negative":1}"#,
            r#"{"sensory":20,"working":5,"long_term":0}"#,
        );
        // blank lines are skipped; unknown fields (here `extra`) are ignored
        text += "\n";
        text += "{\"env\":\"summer\",\"env_index\":1,\"step\":3,\"losses\":{\"triplet\":0.5,\"rmas\":0.01},\"total\":0.51,\"miner_rank\":null,\"memory\":null,\"extra\":[1,2]}\n";
        text += &line(
            "summer",
            1,
            4,
            r#"{"triplet":0.4,"rmas":0.02}"#,
            r#"{"positive":null,"negative":2}"#,
            r#"{"sensory":30,"working":9,"long_term":4}"#,
        );
        text += &line(
            "fall",
            2,
            5,
            r#"{"triplet":0.3,"rmas":0.03}"#,
            "null",
            r#"{"sensory":40,"working":9,"long_term":8}"#,
        );
        let t = read_steps(&write(dir.path(), &text)).unwrap().unwrap();
        assert_eq!(t.steps, (1, 5));
        let names: Vec<&str> = t.losses.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["triplet", "rmas", "total"]);
        assert_eq!(
            values(&t.losses[0]),
            [(1.0, 0.8), (2.0, 0.6), (3.0, 0.5), (4.0, 0.4), (5.0, 0.3)]
        );
        // the null at step 2 is left out
        assert_eq!(
            values(&t.losses[1]),
            [(1.0, 0.0), (3.0, 0.01), (4.0, 0.02), (5.0, 0.03)]
        );
        assert_eq!(t.losses[2].points[2], (3.0, 0.51));
        let names: Vec<&str> = t.ranks.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["negative", "positive"]);
        assert_eq!(values(&t.ranks[0]), [(1.0, 0.0), (2.0, 1.0), (4.0, 2.0)]);
        assert_eq!(values(&t.ranks[1]), [(1.0, 0.0), (2.0, 0.0)]);
        let names: Vec<&str> = t.memory.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["sensory", "working", "long_term"]);
        assert_eq!(
            values(&t.memory[2]),
            [(1.0, 0.0), (2.0, 0.0), (4.0, 4.0), (5.0, 8.0)]
        );
        let envs: Vec<(&str, u64)> = t
            .environments
            .iter()
            .map(|e| (e.name.as_str(), e.step))
            .collect();
        assert_eq!(envs, [("spring", 1), ("summer", 3), ("fall", 5)]);
    }

    #[test]
    fn one_term_has_no_total_line_and_no_miner_panel() {
        let dir = tempfile::tempdir().unwrap();
        let text = line("a", 0, 1, r#"{"triplet":0.8}"#, "null", r#"{"queue":3}"#)
            + &line("a", 0, 2, r#"{"triplet":0.7}"#, "null", r#"{"queue":6}"#);
        let t = read_steps(&write(dir.path(), &text)).unwrap().unwrap();
        assert_eq!(t.losses.len(), 1);
        assert!(t.ranks.is_empty());
        assert_eq!(t.memory[0].name, "queue");
        assert_eq!(t.panels().len(), 2);
        assert_eq!(t.heights(), [LOSS_H, LOWER_H + X_LABELS_H]);
    }

    #[test]
    fn a_resumed_run_s_repeated_steps_replace_the_old_ones() {
        let dir = tempfile::tempdir().unwrap();
        let text = (1..=4)
            .map(|s| line("a", 0, s, r#"{"triplet":1.0}"#, "null", "null"))
            .chain((3..=5).map(|s| line("a", 0, s, r#"{"triplet":2.0}"#, "null", "null")))
            .collect::<String>();
        let t = read_steps(&write(dir.path(), &text)).unwrap().unwrap();
        assert_eq!(
            values(&t.losses[0]),
            [(1.0, 1.0), (2.0, 1.0), (3.0, 2.0), (4.0, 2.0), (5.0, 2.0)]
        );
        assert_eq!(t.environments.len(), 1);
    }

    #[test]
    fn a_malformed_line_names_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let text = line("a", 0, 1, r#"{"triplet":1.0}"#, "null", "null")
            + "\n"
            + "{\"env\":\"a\",\"step\":2,\"losses\":{\"triplet\":\n";
        let path = write(dir.path(), &text);
        let err = format!("{:#}", read_steps(&path).unwrap_err());
        let at = format!("{}:3:", path.display());
        assert!(err.contains(&at), "{err}");
        // a wrongly typed field too
        let path = write(dir.path(), r#"{"step":"one"}"#);
        let err = format!("{:#}", read_steps(&path).unwrap_err());
        assert!(err.contains(&format!("{}:1:", path.display())), "{err}");
    }

    #[test]
    fn ema_matches_tensorboard_by_hand() {
        // w = 0.6: last = 0.4·1 = 0.4, /(1 − 0.6) = 1;
        // last = 0.6·0.4 + 0.4·2 = 1.04, /(1 − 0.36) = 1.625;
        // last = 0.6·1.04 + 0.4·4 = 2.224, /(1 − 0.216) = 2.836734…
        let s = ema(&[1.0, 2.0, 4.0], 0.6);
        let want = [1.0, 1.625, 2.224 / 0.784];
        for (a, b) in s.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{s:?}");
        }
        // smoothing 0: the raw values
        assert_eq!(ema(&[3.0, 1.0], 0.0), [3.0, 1.0]);
    }

    #[test]
    fn decimation_keeps_the_ends_and_spikes() {
        let mut points: Vec<(f64, f64)> = (0..10_000).map(|i| (i as f64, 1.0)).collect();
        points[4321].1 = 50.0;
        points[777].1 = -3.0;
        let d = decimate(&points, MAX_POINTS);
        assert!(d.len() <= MAX_POINTS, "{}", d.len());
        assert!(d.contains(&(4321.0, 50.0)) && d.contains(&(777.0, -3.0)));
        assert!(d.windows(2).all(|w| w[0].0 < w[1].0));
        assert_eq!(decimate(&points[..10], MAX_POINTS), points[..10]);
    }

    #[test]
    fn smoothed_lines_decimate_to_bucket_means() {
        let points: Vec<(f64, f64)> = (0..3000).map(|i| (i as f64, (i % 3) as f64)).collect();
        let d = decimate_mean(&points, SMOOTH_POINTS);
        assert_eq!(d.len(), SMOOTH_POINTS);
        // buckets of 3: steps (0, 1, 2) → 1, values (0, 1, 2) → 1
        assert_eq!(d[0], (1.0, 1.0));
        assert_eq!(d[999], (2998.0, 1.0));
    }

    #[test]
    fn ticks_are_short() {
        assert_eq!(tick(0.0), "0");
        assert_eq!(tick(2.0), "2");
        assert_eq!(tick(0.25), "0.25");
        assert_eq!(tick(0.0012), "0.0012");
        assert_eq!(tick(0.0001), "1e-4");
        assert_eq!(tick(0.00025), "2.5e-4");
        assert_eq!(tick(120_000.0), "1.2e5");
    }

    /// A `steps.jsonl` of `n` steps over 3 environments: a decaying noisy triplet loss,
    /// regularizers from the second environment on (three decades below), a random-walk miner
    /// rank and growing memory stages.
    fn synthetic(n: u64) -> String {
        let mut seed = 12345u64;
        let mut noise = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let envs = ["spring", "summer", "winter"];
        let mut negative = 0i64;
        let mut text = String::new();
        for step in 1..=n {
            let e = ((step - 1) * 3 / n) as usize;
            let t = (step - 1) % (n / 3);
            let triplet = (0.9 * (-(t as f64) / 60.0).exp() + 0.05) * (0.5 + noise());
            let (rmas, pkd) = if e == 0 {
                (0.0, 0.0)
            } else {
                (0.002 * (0.5 + noise()), 0.0004 * (0.5 + noise()))
            };
            let r = noise();
            negative = (negative
                + if r < 0.4 {
                    1
                } else if r < 0.75 {
                    -1
                } else {
                    0
                })
            .clamp(0, 15);
            let working = (step * 2).min(400);
            let long_term = if e == 0 { 0 } else { (step - n / 3) / 2 };
            text += &format!(
                "{{\"env\":\"{}\",\"env_index\":{e},\"epoch\":0,\"batch\":{t},\"step\":{step},\
                 \"images\":28,\"losses\":{{\"triplet\":{triplet},\"rmas\":{rmas},\"pkd\":{pkd}}},\
                 \"total\":{},\"grad_norm\":1.0,\"miner_rank\":{{\"positive\":0,\"negative\":{negative}}},\
                 \"memory\":{{\"sensory\":500,\"working\":{working},\"long_term\":{long_term}}},\
                 \"seconds\":0.2}}\n",
                envs[e],
                triplet + rmas + pkd
            );
        }
        text
    }

    #[test]
    fn three_decades_of_terms_draw_on_a_log_axis() {
        let dir = tempfile::tempdir().unwrap();
        let t = read_steps(&write(dir.path(), &synthetic(60)))
            .unwrap()
            .unwrap();
        let panel = t.loss_panel();
        assert!(panel.log && panel.y.0 > 0.0, "{:?}", panel.y);
        let text = line("a", 0, 1, r#"{"triplet":0.8,"kd":0.1}"#, "null", "null");
        let t = read_steps(&write(dir.path(), &text)).unwrap().unwrap();
        assert!(!t.loss_panel().log);
    }

    #[test]
    fn a_run_draws_to_a_png() {
        let dir = tempfile::tempdir().unwrap();
        let steps = write(dir.path(), &synthetic(600));
        let t = read_steps(&steps).unwrap().unwrap();
        let envs: Vec<u64> = t.environments.iter().map(|e| e.step).collect();
        assert_eq!(envs, [1, 201, 401]);
        assert_eq!(t.panels().len(), 3);
        let png = dir.path().join("curves-synth-run.png");
        assert!(draw(&png, &steps, "Training · synth · viper (gem, seed 0) · run").unwrap());
        assert!(std::fs::metadata(&png).unwrap().len() > 0);
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), t.size());
        // The smoothed triplet line is drawn in its colour.
        let (w, h) = t.size();
        let buf = render((w, h), |root| t.draw("title", root)).unwrap();
        let blue = buf
            .chunks(3)
            .filter(|p| p == &[TRIPLET.0, TRIPLET.1, TRIPLET.2])
            .count();
        assert!(blue > 500, "{blue}");
        // No steps.jsonl: nothing drawn, no error.
        let none = dir.path().join("none.png");
        assert!(!draw(&none, &dir.path().join("missing.jsonl"), "t").unwrap());
        assert!(!none.exists());
        // An empty one: the same.
        let empty = write(dir.path(), "\n");
        assert!(!draw(&none, &empty, "t").unwrap());
        assert!(read_steps(&empty).unwrap().is_none());
        assert!(!none.exists());
        if let Some(keep) = std::env::var_os("VIPER_CURVES_PNG") {
            std::fs::copy(&png, keep).unwrap();
        }
    }
}
