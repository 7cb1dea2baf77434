//! Fig. 4: R@100P on the first environment after each training stage, one line per mining
//! strategy, with a legend.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::canvas::{label_width, plot_err, SANS};

/// One line: legend label, colour, one value per stage.
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Line colour.
    pub colour: RGBColor,
    /// Value per stage (x positions `0..len`).
    pub values: Vec<f64>,
}

/// A line chart over discrete stages with values in [0, 1].
pub struct Curves<'a> {
    /// Title line.
    pub title: &'a str,
    /// One label per stage (x tick labels).
    pub stages: &'a [String],
    /// Y axis description.
    pub y_desc: &'a str,
    /// The lines.
    pub series: &'a [Series],
}

impl Curves<'_> {
    /// Canvas size.
    pub fn size(&self) -> (u32, u32) {
        let stage = 110.max(label_width(self.stages) + 16);
        ((140 + stage * self.stages.len() as u32).max(560), 420)
    }

    /// Draws the chart on `root`.
    pub fn draw(&self, root: &DrawingArea<BitMapBackend<'_>, Shift>) -> anyhow::Result<()> {
        let n = self.stages.len() as i32;
        let (lo, hi) = y_range(self.series);
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, (SANS, 17))
            .margin(12)
            .x_label_area_size(56)
            .y_label_area_size(56)
            // plotters integer ranges include their end: 0..n - 1 is n segments.
            .build_cartesian_2d((0..n - 1).into_segmented(), lo..hi)
            .map_err(plot_err)?;
        let stages = self.stages;
        let stage_label = |v: &SegmentValue<i32>| match v {
            SegmentValue::CenterOf(i) if (0..n).contains(i) => stages[*i as usize].clone(),
            _ => String::new(),
        };
        chart
            .configure_mesh()
            .x_labels(n as usize + 1)
            .y_labels(6)
            .x_label_formatter(&stage_label)
            .y_label_formatter(&|v| format!("{v:.2}"))
            .x_desc("model after training on")
            .y_desc(self.y_desc)
            .label_style((SANS, 13))
            .axis_desc_style((SANS, 14))
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()
            .map_err(plot_err)?;
        for s in self.series {
            let points: Vec<(SegmentValue<i32>, f64)> = s
                .values
                .iter()
                .enumerate()
                .filter(|(_, v)| v.is_finite())
                .map(|(i, &v)| (SegmentValue::CenterOf(i as i32), v.clamp(0.0, 1.0)))
                .collect();
            let colour = s.colour;
            chart
                .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))
                .map_err(plot_err)?
                .label(s.label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], colour.stroke_width(2))
                });
            chart
                .draw_series(
                    points
                        .into_iter()
                        .map(|p| Circle::new(p, 3, colour.filled())),
                )
                .map_err(plot_err)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((SANS, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()
            .map_err(plot_err)?;
        Ok(())
    }
}

/// The y range: the data's range widened by 0.05 each way and to multiples of 0.05, within
/// [0, 1] (close lines stay apart; the tick labels give the scale).
fn y_range(series: &[Series]) -> (f64, f64) {
    let finite = || {
        series
            .iter()
            .flat_map(|s| &s.values)
            .filter(|v| v.is_finite())
    };
    let min = finite().copied().fold(f64::INFINITY, f64::min);
    let max = finite().copied().fold(f64::NEG_INFINITY, f64::max);
    if min > max {
        return (0.0, 1.0);
    }
    let lo = ((min - 0.05) / 0.05).floor() * 0.05;
    let hi = ((max + 0.05) / 0.05).ceil() * 0.05;
    (lo.max(0.0), hi.min(1.0))
}

#[cfg(test)]
mod tests {
    use super::super::canvas::{ink_in, render};
    use super::*;

    fn series(values: Vec<f64>) -> Series {
        Series {
            label: String::new(),
            colour: RGBColor(0, 0, 0),
            values,
        }
    }

    #[test]
    fn y_range_pads_and_rounds_to_twentieths() {
        // 0.31 − 0.05 = 0.26 → down to 0.25; 0.33 + 0.05 = 0.38 → up to 0.40.
        let (lo, hi) = y_range(&[series(vec![0.31, f64::NAN]), series(vec![0.33])]);
        assert!(
            (lo - 0.25).abs() < 1e-9 && (hi - 0.40).abs() < 1e-9,
            "{lo} {hi}"
        );
        // Clamped to [0, 1]; no finite value: the whole range.
        assert_eq!(y_range(&[series(vec![0.0, 1.0])]), (0.0, 1.0));
        assert_eq!(y_range(&[series(vec![f64::NAN])]), (0.0, 1.0));
    }

    #[test]
    fn title_legend_and_lines_are_drawn() {
        let stages: Vec<String> = ["before", "a", "b"].iter().map(|s| s.to_string()).collect();
        let red = RGBColor(214, 39, 40);
        let series = [Series {
            label: "adaptive".into(),
            colour: red,
            values: vec![0.2, 0.8, 0.5],
        }];
        let chart = Curves {
            title: "Fig. 4",
            stages: &stages,
            y_desc: "R@100P",
            series: &series,
        };
        let (w, h) = chart.size();
        let buf = render((w, h), |root| chart.draw(root)).unwrap();
        // Title: ink in the top 30 px (nothing else is drawn there: the plot starts below it).
        assert!(ink_in(&buf, w, (0, 0), (w, 30)) > 100);
        // The line's colour appears (line, markers and the legend's sample).
        let red_pixels = buf
            .chunks(3)
            .filter(|p| p == &[red.0, red.1, red.2])
            .count();
        assert!(red_pixels > 100, "{red_pixels}");
    }
}
