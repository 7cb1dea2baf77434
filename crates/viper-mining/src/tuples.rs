//! The miner's input (similarities of each anchor to its candidates) and output.

use std::fmt;

/// Similarities of `A` anchors to their `m` candidate positives and `n` candidate negatives,
/// both row-major: `sim_ap[a * m + i]` is anchor `a` against its `i`-th positive,
/// `sim_an[a * n + j]` against its `j`-th negative.
#[derive(Debug, Clone, Copy)]
pub struct Similarities<'a> {
    anchors: usize,
    positives: usize,
    negatives: usize,
    sim_ap: &'a [f32],
    sim_an: &'a [f32],
}

/// Why a [`Similarities`] could not be built.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ShapeError {
    /// `m` or `n` is zero: every anchor needs at least one candidate of each kind.
    NoCandidates {
        /// Positives per anchor that were given.
        positives: usize,
        /// Negatives per anchor that were given.
        negatives: usize,
    },
    /// A slice's length is not `anchors × per_anchor`.
    Length {
        /// `"sim_ap"` or `"sim_an"`.
        which: &'static str,
        /// `anchors × per_anchor`.
        expected: usize,
        /// The slice's length.
        actual: usize,
    },
}

impl fmt::Display for ShapeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ShapeError::NoCandidates {
                positives,
                negatives,
            } => write!(
                f,
                "every anchor needs at least one positive and one negative candidate \
                 (got {positives} positives and {negatives} negatives per anchor)"
            ),
            ShapeError::Length {
                which,
                expected,
                actual,
            } => {
                write!(
                    f,
                    "{which} has {actual} values, expected {expected} (anchors × candidates)"
                )
            }
        }
    }
}

impl std::error::Error for ShapeError {}

impl<'a> Similarities<'a> {
    /// Wraps the two row-major similarity slices of `anchors` anchors with `positives` (m)
    /// and `negatives` (n) candidates each, checking the lengths.
    pub fn new(
        anchors: usize,
        positives: usize,
        negatives: usize,
        sim_ap: &'a [f32],
        sim_an: &'a [f32],
    ) -> Result<Self, ShapeError> {
        if positives == 0 || negatives == 0 {
            return Err(ShapeError::NoCandidates {
                positives,
                negatives,
            });
        }
        for (which, slice, per_anchor) in
            [("sim_ap", sim_ap, positives), ("sim_an", sim_an, negatives)]
        {
            let expected = anchors * per_anchor;
            if slice.len() != expected {
                return Err(ShapeError::Length {
                    which,
                    expected,
                    actual: slice.len(),
                });
            }
        }
        Ok(Similarities {
            anchors,
            positives,
            negatives,
            sim_ap,
            sim_an,
        })
    }

    /// Number of anchors `A`.
    pub fn anchors(&self) -> usize {
        self.anchors
    }

    /// Candidate positives per anchor (`m`).
    pub fn positives(&self) -> usize {
        self.positives
    }

    /// Candidate negatives per anchor (`n`).
    pub fn negatives(&self) -> usize {
        self.negatives
    }

    /// Anchor `a`'s similarities to its `m` positives.
    pub fn positive_row(&self, a: usize) -> &'a [f32] {
        &self.sim_ap[a * self.positives..(a + 1) * self.positives]
    }

    /// Anchor `a`'s similarities to its `n` negatives.
    pub fn negative_row(&self, a: usize) -> &'a [f32] {
        &self.sim_an[a * self.negatives..(a + 1) * self.negatives]
    }
}

/// The miner's choice: for anchor `a`, `positive[a]` ∈ `0..m` and `negative[a]` ∈ `0..n`
/// index into that anchor's candidates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Selection {
    /// Chosen positive per anchor (index into the anchor's `m` candidates).
    pub positive: Vec<usize>,
    /// Chosen negative per anchor (index into the anchor's `n` candidates).
    pub negative: Vec<usize>,
}

impl Selection {
    /// The chosen similarities `(s_ap, s_an)` per anchor, e.g. to compute the triplet loss.
    pub fn chosen_similarities(&self, similarities: &Similarities<'_>) -> Vec<(f32, f32)> {
        (0..similarities.anchors())
            .map(|a| {
                (
                    similarities.positive_row(a)[self.positive[a]],
                    similarities.negative_row(a)[self.negative[a]],
                )
            })
            .collect()
    }
}
