//! Relevance between frames and the cut rules that turn it into positives and negatives.
//!
//! Raw relevance (AirLoop's "adjacency"), row = query/anchor, column = candidate:
//! - RobotCar: `[|Δyaw| < tol] / (distance + 1)` (metres, degrees; wrapped Δyaw unless the
//!   heading policy is `airloop-index`);
//! - Nordland: `1 / (|Δn| + 1)` on frame numbers;
//! - TartanAir: `sIoU(a → b)`, asymmetric; frames of different worlds are never relevant (0).
//!
//! RobotCar and Nordland frames of different environments share coordinates, so their pairs get
//! real values. The replay memory stores [`FrameGeometry`] per slot and calls
//! [`RelevanceRule::relevance`]`(old, new)` on insert (AirLoop's direction: earlier-inserted → new).

use crate::siou::{siou, CovisFrame};
use crate::spec::{DatasetSpec, Format, HeadingPolicy, TrainCuts};
use rayon::prelude::*;
use std::sync::Arc;

/// What relevance needs to know about one frame. Cheap to clone (TartanAir data is shared).
#[derive(Debug, Clone)]
pub enum FrameGeometry {
    /// RobotCar: UTM position (m) and heading (degrees).
    Place {
        /// Northing, m.
        northing: f64,
        /// Easting, m.
        easting: f64,
        /// Heading, degrees.
        heading_deg: f64,
    },
    /// Nordland: the frame number.
    FrameNumber(i64),
    /// TartanAir: the world (environment) and the frame's depth, pose and probe points.
    Covisibility {
        /// Environment name; frames of different worlds have relevance 0.
        world: Arc<str>,
        /// sIoU data at network size.
        frame: Arc<CovisFrame>,
    },
}

/// One threshold: `value` with its comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cut {
    /// `r > value`.
    Above(f32),
    /// `r >= value`.
    AtLeast(f32),
    /// `r < value`.
    Below(f32),
    /// `r <= value`.
    AtMost(f32),
}

impl Cut {
    /// Whether `r` passes the threshold.
    pub fn admits(self, r: f32) -> bool {
        match self {
            Cut::Above(v) => r > v,
            Cut::AtLeast(v) => r >= v,
            Cut::Below(v) => r < v,
            Cut::AtMost(v) => r <= v,
        }
    }
}

/// Training cuts of one anchor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairCuts {
    /// Positive threshold.
    pub positive: Cut,
    /// Negative threshold.
    pub negative: Cut,
}

impl PairCuts {
    /// `r` makes a positive for this anchor.
    pub fn is_positive(&self, r: f32) -> bool {
        self.positive.admits(r)
    }
    /// `r` makes a negative for this anchor.
    pub fn is_negative(&self, r: f32) -> bool {
        self.negative.admits(r)
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Rule {
    Robotcar {
        wrap: bool,
        yaw_tol_deg: f64,
        pos_dist_m: f64,
        neg_dist_m: f64,
        test_dist_m: f64,
    },
    Nordland {
        pos_window: u32,
        neg_window: u32,
        test_window: u32,
    },
    Tartanair {
        cuts: TrainCuts,
        pos: f32,
        neg: f32,
        test: f32,
    },
}

/// A dataset's relevance function with its training and test cuts, from the spec.
#[derive(Debug, Clone, PartialEq)]
pub struct RelevanceRule {
    rule: Rule,
}

/// NumPy's default (linear) quantile of sorted values.
fn quantile_sorted(sorted: &[f32], q: f64) -> f32 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let frac = (pos - lo as f64) as f32;
    sorted[lo] + frac * (sorted[hi] - sorted[lo])
}

impl RelevanceRule {
    /// The rule of `spec`'s format with its thresholds.
    pub fn from_spec(spec: &DatasetSpec) -> Self {
        let rule = match spec.format {
            Format::Robotcar => {
                let r = spec.robotcar();
                Rule::Robotcar {
                    wrap: r.heading == HeadingPolicy::Interpolated,
                    yaw_tol_deg: r.yaw_tol_deg,
                    pos_dist_m: r.train_pos_dist_m,
                    neg_dist_m: r.train_neg_dist_m,
                    test_dist_m: r.test_dist_m,
                }
            }
            Format::Nordland => {
                let n = spec.nordland();
                Rule::Nordland {
                    pos_window: n.train_pos_window,
                    neg_window: n.train_neg_window,
                    test_window: n.test_window,
                }
            }
            Format::Tartanair => {
                let t = spec.tartanair();
                Rule::Tartanair {
                    cuts: t.train_cuts,
                    pos: t.train_pos_siou,
                    neg: t.train_neg_siou,
                    test: t.test_siou,
                }
            }
        };
        RelevanceRule { rule }
    }

    /// Raw relevance of `b` for anchor/query `a`. Geometries of another format give 0.
    pub fn relevance(&self, a: &FrameGeometry, b: &FrameGeometry) -> f32 {
        match (&self.rule, a, b) {
            (
                Rule::Robotcar {
                    wrap, yaw_tol_deg, ..
                },
                FrameGeometry::Place {
                    northing: na,
                    easting: ea,
                    heading_deg: ha,
                },
                FrameGeometry::Place {
                    northing: nb,
                    easting: eb,
                    heading_deg: hb,
                },
            ) => {
                let raw = (ha - hb).abs();
                let dyaw = if *wrap {
                    let m = raw.rem_euclid(360.0);
                    m.min(360.0 - m)
                } else {
                    raw
                };
                if dyaw < *yaw_tol_deg {
                    let d = ((na - nb).powi(2) + (ea - eb).powi(2)).sqrt();
                    (1.0 / (d + 1.0)) as f32
                } else {
                    0.0
                }
            }
            (
                Rule::Nordland { .. },
                FrameGeometry::FrameNumber(x),
                FrameGeometry::FrameNumber(y),
            ) => 1.0 / ((x - y).unsigned_abs() as f32 + 1.0),
            (
                Rule::Tartanair { .. },
                FrameGeometry::Covisibility {
                    world: wa,
                    frame: fa,
                },
                FrameGeometry::Covisibility {
                    world: wb,
                    frame: fb,
                },
            ) if wa == wb => siou(fa, fb),
            // Other worlds, or geometries of another format.
            _ => 0.0,
        }
    }

    /// Evaluation relevance of a raw value (the diagonal is excluded by the caller/masks):
    /// RobotCar `> 1/(test_dist+1)` (distance < 10 m and yaw within tolerance), Nordland
    /// `> 1/(window+1.5)` (|Δn| ≤ window), TartanAir `sIoU > test_siou`.
    pub fn test_cut(&self) -> Cut {
        match &self.rule {
            Rule::Robotcar { test_dist_m, .. } => Cut::Above((1.0 / (test_dist_m + 1.0)) as f32),
            Rule::Nordland { test_window, .. } => Cut::Above(1.0 / (*test_window as f32 + 1.5)),
            Rule::Tartanair { test, .. } => Cut::Above(*test),
        }
    }

    /// Training cuts for an anchor whose raw relevance row (over the candidates) is `row`.
    /// `None` when no cut exists (adaptive TartanAir with no non-zero relevance: AirLoop retries).
    /// RobotCar: positive ≥ 1/(pos+1), negative ≤ 1/(neg+1); Nordland: positive |Δn| ≤ pos window,
    /// negative |Δn| ≥ neg window; TartanAir fixed: positive > pos, negative < neg; adaptive:
    /// over the non-zero values, positive ≥ clamp(q90, 0.4, 0.7), negative ≤ q10.
    pub fn train_cuts(&self, row: &[f32]) -> Option<PairCuts> {
        Some(match &self.rule {
            Rule::Robotcar {
                pos_dist_m,
                neg_dist_m,
                ..
            } => PairCuts {
                positive: Cut::AtLeast((1.0 / (pos_dist_m + 1.0)) as f32),
                negative: Cut::AtMost((1.0 / (neg_dist_m + 1.0)) as f32),
            },
            Rule::Nordland {
                pos_window,
                neg_window,
                ..
            } => PairCuts {
                positive: Cut::Above(1.0 / (*pos_window as f32 + 1.5)),
                negative: Cut::Below(1.0 / (*neg_window as f32 + 0.5)),
            },
            Rule::Tartanair {
                cuts: TrainCuts::Fixed,
                pos,
                neg,
                ..
            } => PairCuts {
                positive: Cut::Above(*pos),
                negative: Cut::Below(*neg),
            },
            Rule::Tartanair {
                cuts: TrainCuts::Adaptive,
                ..
            } => {
                let mut nonzero: Vec<f32> = row
                    .iter()
                    .copied()
                    .filter(|r| *r != 0.0 && !r.is_nan())
                    .collect();
                if nonzero.is_empty() {
                    return None;
                }
                nonzero.sort_by(f32::total_cmp);
                PairCuts {
                    positive: Cut::AtLeast(quantile_sorted(&nonzero, 0.9).clamp(0.4, 0.7)),
                    negative: Cut::AtMost(quantile_sorted(&nonzero, 0.1)),
                }
            }
        })
    }

    /// A stable text form of the rule, part of the relevance cache key.
    pub fn describe(&self) -> String {
        format!("{:?}", self.rule)
    }

    /// Raw relevance matrix (row-major `N×N`, row = query) over `frames`, in parallel.
    /// Work is split by column (database frame): one worker projects every query's probes into
    /// the same destination, whose depth plane then stays in cache (sIoU is bound by those
    /// depth reads). `progress` is called with the number of columns finished so far.
    pub fn matrix(&self, frames: &[FrameGeometry], progress: &(dyn Fn(usize) + Sync)) -> Vec<f32> {
        let n = frames.len();
        let done = std::sync::atomic::AtomicUsize::new(0);
        let mut columns = vec![0.0f32; n * n];
        columns
            .par_chunks_mut(n.max(1))
            .enumerate()
            .for_each(|(c, column)| {
                for (r, value) in column.iter_mut().enumerate() {
                    *value = self.relevance(&frames[r], &frames[c]);
                }
                progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            });
        let mut out = vec![0.0f32; n * n];
        out.par_chunks_mut(n.max(1))
            .enumerate()
            .for_each(|(r, row)| {
                for (c, value) in row.iter_mut().enumerate() {
                    *value = columns[c * n + r];
                }
            });
        out
    }

    /// Evaluation mask of a raw `N×N` matrix: `test_cut` passes, diagonal excluded.
    pub fn test_mask(&self, matrix: &[f32], n: usize) -> Vec<bool> {
        let cut = self.test_cut();
        (0..n * n)
            .map(|i| i / n != i % n && cut.admits(matrix[i]))
            .collect()
    }

    /// Training masks `(positive, negative)` of a raw `N×N` matrix, each row with its anchor's
    /// cuts (a row without cuts has neither). The diagonal is kept: AirLoop lets an anchor be its
    /// own positive.
    pub fn train_masks(&self, matrix: &[f32], n: usize) -> (Vec<bool>, Vec<bool>) {
        let mut pos = vec![false; n * n];
        let mut neg = vec![false; n * n];
        for r in 0..n {
            let row = &matrix[r * n..(r + 1) * n];
            if let Some(cuts) = self.train_cuts(row) {
                for (c, &v) in row.iter().enumerate() {
                    pos[r * n + c] = cuts.is_positive(v);
                    neg[r * n + c] = cuts.is_negative(v);
                }
            }
        }
        (pos, neg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adaptive_rule() -> RelevanceRule {
        let mut spec = DatasetSpec::builtin("tartanair").expect("embedded spec");
        spec.tartanair = Some(crate::spec::TartanairSpec {
            train_cuts: TrainCuts::Adaptive,
            ..Default::default()
        });
        RelevanceRule::from_spec(&spec)
    }

    #[test]
    fn adaptive_cuts_use_linear_quantiles_of_the_non_zero_row() {
        let rule = adaptive_rule();
        // Non-zero values 0.2 … 1.0 (n = 5): q90 at position 0.9·4 = 3.6 → 0.8 + 0.6·0.2 = 0.92,
        // clamped to 0.7; q10 at 0.4 → 0.2 + 0.4·0.2 = 0.28.
        let row = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0];
        let cuts = rule.train_cuts(&row).unwrap();
        assert_eq!(cuts.positive, Cut::AtLeast(0.7));
        let Cut::AtMost(neg) = cuts.negative else {
            panic!("{cuts:?}")
        };
        assert!((neg - 0.28).abs() < 1e-6);
        let pos: Vec<bool> = row.iter().map(|&r| cuts.is_positive(r)).collect();
        let negs: Vec<bool> = row.iter().map(|&r| cuts.is_negative(r)).collect();
        assert_eq!(pos, [false, false, false, false, true, true]);
        assert_eq!(
            negs,
            [true, true, false, false, false, false],
            "zeros are negatives"
        );
        // q90 of 0.1, 0.2, 0.3 is 0.28 (position 1.8), clamped up to 0.4; q10 = 0.12.
        let low = rule.train_cuts(&[0.3, 0.0, 0.1, 0.2]).unwrap();
        assert_eq!(low.positive, Cut::AtLeast(0.4));
        assert!(matches!(low.negative, Cut::AtMost(v) if (v - 0.12).abs() < 1e-6));
        // No overlap at all: no cut (AirLoop retries with other anchors).
        assert_eq!(rule.train_cuts(&[0.0, 0.0]), None);
    }

    #[test]
    fn fixed_cuts_are_strict() {
        let spec = DatasetSpec::builtin("tartanair").expect("embedded spec");
        let cuts = RelevanceRule::from_spec(&spec).train_cuts(&[]).unwrap();
        assert!(!cuts.is_positive(0.7) && cuts.is_positive(0.7001));
        assert!(!cuts.is_negative(0.1) && cuts.is_negative(0.0999));
    }
}
