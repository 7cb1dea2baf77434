//! The evaluation matrix of one run as a heatmap: rows = "before training" then "after `<env>`",
//! columns = the environment evaluated on, each cell coloured by R@100P and labelled with it.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::canvas::{label_width, plot_err, ramp, text_colour_on, SANS};

/// Smallest pixel size of one cell.
const CELL: (u32, u32) = (96, 44);
/// Room for the title, axis descriptions and tick labels.
const TOP: u32 = 44;
const BOTTOM: u32 = 80;
const RIGHT: u32 = 20;

/// A heatmap of `values` (rows × columns) in [0, 1].
pub struct Heatmap<'a> {
    /// Title line.
    pub title: &'a str,
    /// One label per row, top to bottom.
    pub rows: &'a [String],
    /// One label per column, left to right.
    pub columns: &'a [String],
    /// `values[i][j]`; NaN draws as "n/a".
    pub values: &'a [Vec<f64>],
}

impl Heatmap<'_> {
    /// Width of the row-label area (labels plus the axis description).
    fn left(&self) -> u32 {
        label_width(self.rows) + 50
    }

    /// Canvas size: cells wide enough for the column labels.
    pub fn size(&self) -> (u32, u32) {
        let (r, c) = (self.rows.len() as u32, self.columns.len() as u32);
        let cell_w = CELL.0.max(label_width(self.columns) + 12);
        (
            (self.left() + c * cell_w + RIGHT).max(420),
            TOP + r * CELL.1 + BOTTOM,
        )
    }

    /// Draws the heatmap on `root` (sized by [`Heatmap::size`]).
    pub fn draw(&self, root: &DrawingArea<BitMapBackend<'_>, Shift>) -> anyhow::Result<()> {
        let (nr, nc) = (self.rows.len() as i32, self.columns.len() as i32);
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, (SANS, 17))
            .margin_top(8)
            .margin_left(8)
            .margin_right(RIGHT)
            .x_label_area_size(BOTTOM - 20)
            .y_label_area_size(self.left())
            // plotters integer ranges include their end: 0..nc - 1 is nc segments.
            .build_cartesian_2d((0..nc - 1).into_segmented(), (0..nr - 1).into_segmented())
            .map_err(plot_err)?;
        let columns = self.columns;
        let rows = self.rows;
        // Row 0 is drawn at the top: plot row i at y = nr - 1 - i.
        let column_label = |v: &SegmentValue<i32>| match v {
            SegmentValue::CenterOf(j) if (0..nc).contains(j) => columns[*j as usize].clone(),
            _ => String::new(),
        };
        let row_label = |v: &SegmentValue<i32>| match v {
            SegmentValue::CenterOf(y) if (0..nr).contains(y) => {
                rows[(nr - 1 - *y) as usize].clone()
            }
            _ => String::new(),
        };
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(nc as usize + 1)
            .y_labels(nr as usize + 1)
            .x_label_formatter(&column_label)
            .y_label_formatter(&row_label)
            .x_desc("evaluated on environment")
            .y_desc("model")
            .label_style((SANS, 13))
            .axis_desc_style((SANS, 14))
            .draw()
            .map_err(plot_err)?;
        for (i, row) in self.values.iter().enumerate() {
            let y = nr - 1 - i as i32;
            for (j, &v) in row.iter().enumerate() {
                let j = j as i32;
                let fill = ramp(v);
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [
                            (SegmentValue::Exact(j), SegmentValue::Exact(y)),
                            (SegmentValue::Exact(j + 1), SegmentValue::Exact(y + 1)),
                        ],
                        fill.filled(),
                    )))
                    .map_err(plot_err)?;
                let label = if v.is_finite() {
                    format!("{v:.3}")
                } else {
                    "n/a".into()
                };
                let style = (SANS, 14)
                    .into_font()
                    .color(&text_colour_on(fill))
                    .pos(Pos::new(HPos::Center, VPos::Center));
                chart
                    .draw_series(std::iter::once(Text::new(
                        label,
                        (SegmentValue::CenterOf(j), SegmentValue::CenterOf(y)),
                        style,
                    )))
                    .map_err(plot_err)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::canvas::{ink_in, render};
    use super::*;

    fn pixel(buf: &[u8], w: u32, x: u32, y: u32) -> [u8; 3] {
        let i = 3 * (y as usize * w as usize + x as usize);
        [buf[i], buf[i + 1], buf[i + 2]]
    }

    #[test]
    fn cells_are_coloured_by_value_and_labelled() {
        let rows = vec!["before training".to_string(), "after a".to_string()];
        let columns = vec!["a".to_string(), "b".to_string()];
        let values = vec![vec![0.0, 1.0], vec![0.5, f64::NAN]];
        let map = Heatmap {
            title: "Evaluation matrix",
            rows: &rows,
            columns: &columns,
            values: &values,
        };
        let (w, h) = map.size();
        let buf = render((w, h), |root| map.draw(root)).unwrap();
        // Each cell is filled with its value's colour (around its centred label).
        let find = |colour: RGBColor| {
            (0..w * h).any(|p| pixel(&buf, w, p % w, p / w) == [colour.0, colour.1, colour.2])
        };
        assert!(find(ramp(0.0)) && find(ramp(1.0)) && find(ramp(0.5)));
        // The title is centred in the top 30 px: ink there.
        assert!(ink_in(&buf, w, (0, 0), (w, 30)) > 100);
        // The row labels sit left of the plot area.
        assert!(ink_in(&buf, w, (0, TOP), (map.left() - 20, h - BOTTOM)) > 100);
    }
}
