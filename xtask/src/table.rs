//! Paper-style result tables: rows of methods, for each dataset the columns AP, BWT, FWT.
//! Rendered as markdown (best bold), LaTeX (best bold, second underlined), CSV and JSON.
//! Larger is better for every column (BWT is usually negative: closer to 0 is better).

use serde::Serialize;

/// Mean ± sample standard deviation over seeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stat {
    /// Mean over seeds.
    pub mean: f64,
    /// Sample standard deviation (n − 1); 0 for one seed.
    pub std: f64,
    /// Number of seeds.
    pub n: usize,
}

impl Stat {
    /// Mean and sample standard deviation of `values` (`None` when empty).
    pub fn of(values: &[f64]) -> Option<Self> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let std = if n > 1 {
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        Some(Self { mean, std, n })
    }

    fn text(&self) -> String {
        if self.n > 1 {
            format!("{:.3} ± {:.3}", self.mean, self.std)
        } else {
            format!("{:.3}", self.mean)
        }
    }

    fn latex(&self) -> String {
        if self.n > 1 {
            format!("{:.3} $\\pm$ {:.3}", self.mean, self.std)
        } else {
            format!("{:.3}", self.mean)
        }
    }
}

/// One table row.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// Block the row belongs to (the aggregator in Table I); ranks are computed per block.
    pub group: String,
    /// Method label.
    pub label: String,
    /// One cell per (dataset, metric), dataset-major; `None` = missing run.
    pub cells: Vec<Option<Stat>>,
}

/// A whole table.
#[derive(Debug, Clone, Serialize)]
pub struct Table {
    /// Caption.
    pub title: String,
    /// Header of the first column (the row groups: "Aggregator" in Table I).
    pub group_header: String,
    /// Column groups.
    pub datasets: Vec<String>,
    /// Columns within each group.
    pub metrics: Vec<String>,
    /// Rows in display order.
    pub rows: Vec<Row>,
}

/// Rank of a cell within its group and column: 0 = best, 1 = second, larger otherwise.
fn ranks(table: &Table) -> Vec<Vec<Option<usize>>> {
    let columns = table.datasets.len() * table.metrics.len();
    // Three-decimal display: ties in what is printed share a rank.
    let shown = |s: Stat| (s.mean * 1000.0).round() as i64;
    table
        .rows
        .iter()
        .map(|row| {
            (0..columns)
                .map(|c| {
                    let mine = row.cells.get(c).copied().flatten()?;
                    let better = table
                        .rows
                        .iter()
                        .filter(|r| r.group == row.group)
                        .filter_map(|r| r.cells.get(c).copied().flatten())
                        .map(shown)
                        .filter(|&v| v > shown(mine))
                        .collect::<std::collections::BTreeSet<_>>()
                        .len();
                    Some(better)
                })
                .collect()
        })
        .collect()
}

impl Table {
    /// GitHub markdown; the best value of each column (per group) in bold.
    pub fn markdown(&self) -> String {
        let ranks = ranks(self);
        let mut s = format!("**{}**\n\n| {} | Method |", self.title, self.group_header);
        for d in &self.datasets {
            for m in &self.metrics {
                s += &format!(" {d} {m} |");
            }
        }
        s += "\n|---|---|";
        for _ in 0..self.datasets.len() * self.metrics.len() {
            s += "---:|";
        }
        s.push('\n');
        for (row, rank) in self.rows.iter().zip(&ranks) {
            s += &format!("| {} | {} |", row.group, row.label);
            for (cell, r) in row.cells.iter().zip(rank) {
                match cell {
                    None => s += " — |",
                    Some(v) if *r == Some(0) => s += &format!(" **{}** |", v.text()),
                    Some(v) => s += &format!(" {} |", v.text()),
                }
            }
            s.push('\n');
        }
        s
    }

    /// A LaTeX `tabular` (booktabs); best bold, second underlined (per group).
    pub fn latex(&self) -> String {
        let ranks = ranks(self);
        let ncols = self.datasets.len() * self.metrics.len();
        let mut s = format!(
            "% {}\n\\begin{{tabular}}{{ll{}}}\n\\toprule\n",
            self.title,
            "c".repeat(ncols)
        );
        s += " & ";
        for d in &self.datasets {
            s += &format!(
                " & \\multicolumn{{{}}}{{c}}{{{}}}",
                self.metrics.len(),
                latex_escape(d)
            );
        }
        s += &format!(" \\\\\n {} & Method", latex_escape(&self.group_header));
        for _ in &self.datasets {
            for m in &self.metrics {
                s += &format!(" & {}", latex_escape(m));
            }
        }
        s += " \\\\\n\\midrule\n";
        let mut previous_group: Option<&str> = None;
        for (row, rank) in self.rows.iter().zip(&ranks) {
            if previous_group.is_some_and(|g| g != row.group) {
                s += "\\midrule\n";
            }
            previous_group = Some(&row.group);
            s += &format!(
                "{} & {}",
                latex_escape(&row.group),
                latex_escape(&row.label)
            );
            for (cell, r) in row.cells.iter().zip(rank) {
                s += &match (cell, r) {
                    (None, _) => " & --".to_string(),
                    (Some(v), Some(0)) => format!(" & \\textbf{{{}}}", v.latex()),
                    (Some(v), Some(1)) => format!(" & \\underline{{{}}}", v.latex()),
                    (Some(v), _) => format!(" & {}", v.latex()),
                };
            }
            s += " \\\\\n";
        }
        s += "\\bottomrule\n\\end{tabular}\n";
        s
    }

    /// CSV: one line per (row, dataset, metric) with mean, std and seed count.
    pub fn csv(&self) -> String {
        let mut s = String::from("group,method,dataset,metric,mean,std,seeds\n");
        for row in &self.rows {
            for (d, dataset) in self.datasets.iter().enumerate() {
                for (m, metric) in self.metrics.iter().enumerate() {
                    let cell = row.cells.get(d * self.metrics.len() + m).copied().flatten();
                    match cell {
                        Some(v) => {
                            s += &format!(
                                "{},{},{},{},{:.6},{:.6},{}\n",
                                row.group, row.label, dataset, metric, v.mean, v.std, v.n
                            )
                        }
                        None => {
                            s +=
                                &format!("{},{},{},{},,,0\n", row.group, row.label, dataset, metric)
                        }
                    }
                }
            }
        }
        s
    }
}

fn latex_escape(text: &str) -> String {
    text.replace('\\', "\\textbackslash{}")
        .replace('&', "\\&")
        .replace('%', "\\%")
        .replace('_', "\\_")
        .replace('#', "\\#")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(v: f64) -> Option<Stat> {
        Stat::of(&[v])
    }

    fn sample() -> Table {
        Table {
            title: "Table I".into(),
            group_header: "Aggregator".into(),
            datasets: vec!["Nordland".into()],
            metrics: vec!["AP".into(), "BWT".into()],
            rows: vec![
                Row {
                    group: "GeM".into(),
                    label: "Finetune".into(),
                    cells: vec![one(0.5), one(-0.2)],
                },
                Row {
                    group: "GeM".into(),
                    label: "VIPeR".into(),
                    cells: vec![one(0.7), one(-0.05)],
                },
                Row {
                    group: "GeM".into(),
                    label: "AirLoop".into(),
                    cells: vec![one(0.6), None],
                },
                Row {
                    group: "NetVLAD".into(),
                    label: "Finetune".into(),
                    cells: vec![one(0.4), one(-0.3)],
                },
            ],
        }
    }

    #[test]
    fn stat_uses_the_sample_standard_deviation() {
        // mean(1, 2, 3) = 2; var = ((1)² + 0 + (1)²) / (3 − 1) = 1 → std 1
        let s = Stat::of(&[1.0, 2.0, 3.0]).unwrap();
        assert_eq!((s.mean, s.std, s.n), (2.0, 1.0, 3));
        assert_eq!(Stat::of(&[0.25]).unwrap().std, 0.0);
        assert!(Stat::of(&[]).is_none());
        assert_eq!(s.text(), "2.000 ± 1.000");
    }

    #[test]
    fn markdown_bolds_the_best_per_group_and_column() {
        let md = sample().markdown();
        assert!(
            md.contains("| GeM | VIPeR | **0.700** | **-0.050** |"),
            "{md}"
        );
        assert!(md.contains("| GeM | AirLoop | 0.600 | — |"), "{md}");
        // NetVLAD is its own block: its only row is the best there.
        assert!(
            md.contains("| NetVLAD | Finetune | **0.400** | **-0.300** |"),
            "{md}"
        );
        assert!(md.contains("| GeM | Finetune | 0.500 | -0.200 |"), "{md}");
    }

    #[test]
    fn latex_bolds_best_and_underlines_second() {
        let tex = sample().latex();
        assert!(
            tex.contains("GeM & VIPeR & \\textbf{0.700} & \\textbf{-0.050} \\\\"),
            "{tex}"
        );
        assert!(
            tex.contains("GeM & AirLoop & \\underline{0.600} & -- \\\\"),
            "{tex}"
        );
        // Finetune is second on BWT among the two GeM rows that have it.
        assert!(
            tex.contains("GeM & Finetune & 0.500 & \\underline{-0.200} \\\\"),
            "{tex}"
        );
        assert_eq!(tex.matches("\\midrule").count(), 2);
    }

    #[test]
    fn ties_at_display_precision_share_the_rank() {
        let mut t = sample();
        t.rows[0].cells[0] = one(0.7001);
        let md = t.markdown();
        assert!(md.contains("| GeM | Finetune | **0.700** |"), "{md}");
        assert!(md.contains("| GeM | VIPeR | **0.700** |"), "{md}");
    }

    #[test]
    fn csv_has_one_line_per_cell_with_empty_missing_values() {
        let csv = sample().csv();
        assert_eq!(csv.lines().count(), 1 + 4 * 2);
        assert!(csv.contains("GeM,VIPeR,Nordland,AP,0.700000,0.000000,1\n"));
        assert!(csv.contains("GeM,AirLoop,Nordland,BWT,,,0\n"));
    }

    #[test]
    fn seeds_show_mean_and_std() {
        let mut t = sample();
        t.rows[1].cells[0] = Stat::of(&[0.6, 0.8]);
        // mean 0.7, std = sqrt((0.01 + 0.01) / 1) = 0.1414
        assert!(t.markdown().contains("**0.700 ± 0.141**"));
        assert!(t.latex().contains("\\textbf{0.700 $\\pm$ 0.141}"));
    }
}
