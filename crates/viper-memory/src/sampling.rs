//! Drawing training tuples (anchor, positives, negatives) from a memory.

use std::fmt;

use rand::{Rng, RngCore};
use serde::{Deserialize, Serialize};

use crate::{CutRule, SlotStore};

/// How many tuples to draw and how hard to try.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TupleSpec {
    /// Anchors per step (4).
    pub anchors: usize,
    /// Positives per anchor, `m` (1).
    pub positives: usize,
    /// Negatives per anchor, `n` (1 for the baselines, 5 for VIPeR).
    pub negatives: usize,
    /// Tries before giving up (10, as AirLoop).
    pub max_tries: usize,
    /// A try is valid only when every anchor has at least `positives` distinct positive and
    /// `negatives` distinct negative candidate slots, as the official sampler requires (true);
    /// `false`: one of each suffices.
    pub require_distinct_candidates: bool,
}

impl Default for TupleSpec {
    fn default() -> Self {
        TupleSpec {
            anchors: 4,
            positives: 1,
            negatives: 1,
            max_tries: 10,
            require_distinct_candidates: true,
        }
    }
}

/// Why no tuples came back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleError {
    /// The memory holds nothing.
    Empty,
    /// Every try drew at least one anchor with no positive, no negative or non-finite cuts.
    NoValidTuple {
        /// Tries made.
        tries: usize,
    },
}

impl fmt::Display for SampleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SampleError::Empty => write!(f, "the memory is empty"),
            SampleError::NoValidTuple { tries } => {
                write!(
                    f,
                    "no valid tuple in {tries} tries: some anchor had no positive or no negative"
                )
            }
        }
    }
}

impl std::error::Error for SampleError {}

/// Sampled tuples: slot indices, and the items they hold.
///
/// `positives` is anchors × m row-major, `negatives` anchors × n: anchor `a`'s positives
/// are `positives[a*m..(a+1)*m]`. Slots may repeat (everything is drawn with replacement,
/// and an anchor may be its own positive).
#[derive(Debug, Clone)]
pub struct TupleBatch<'a, T> {
    /// Anchor slots.
    pub anchors: Vec<usize>,
    /// Positive slots, anchors × m.
    pub positives: Vec<usize>,
    /// Negative slots, anchors × n.
    pub negatives: Vec<usize>,
    /// Positives per anchor, `m`.
    pub positives_per_anchor: usize,
    /// Negatives per anchor, `n`.
    pub negatives_per_anchor: usize,
    /// Tries it took (1 = first).
    pub tries: usize,
    store: &'a SlotStore<T>,
}

impl<'a, T> TupleBatch<'a, T> {
    /// The item in a slot of this batch.
    ///
    /// # Panics
    /// If `slot` is not one of this batch's slots (they are all occupied while the batch
    /// borrows the memory).
    pub fn item(&self, slot: usize) -> &'a T {
        self.store.item(slot).expect("a sampled slot is occupied")
    }

    /// Anchor `a`'s positive slots.
    pub fn positives_of(&self, a: usize) -> &[usize] {
        &self.positives[a * self.positives_per_anchor..(a + 1) * self.positives_per_anchor]
    }

    /// Anchor `a`'s negative slots.
    pub fn negatives_of(&self, a: usize) -> &[usize] {
        &self.negatives[a * self.negatives_per_anchor..(a + 1) * self.negatives_per_anchor]
    }

    /// All slots in batch order: anchors, then positives, then negatives (4 + 4 + 20 = 28
    /// images for VIPeR's 4 × 1 × 5).
    pub fn slots(&self) -> Vec<usize> {
        self.anchors
            .iter()
            .chain(&self.positives)
            .chain(&self.negatives)
            .copied()
            .collect()
    }

    /// The items of [`slots`](Self::slots), in the same order.
    pub fn items(&self) -> Vec<&'a T> {
        self.slots().into_iter().map(|s| self.item(s)).collect()
    }
}

/// Draws tuples from `store`: anchors uniform over occupied slots (with replacement); per
/// anchor, cuts from `cuts` on its relevance row, then `m` positives and `n` negatives
/// uniform (with replacement) over the slots passing the cuts. A try fails if any anchor
/// has non-finite cuts or too few candidates (fewer than `m` positive or `n` negative slots
/// with [`TupleSpec::require_distinct_candidates`], else none); all anchors are then redrawn.
pub fn sample_tuples<'a, T>(
    store: &'a SlotStore<T>,
    spec: &TupleSpec,
    cuts: &dyn CutRule,
    rng: &mut dyn RngCore,
) -> Result<TupleBatch<'a, T>, SampleError> {
    let occupied = store.occupied_slots();
    if occupied.is_empty() {
        return Err(SampleError::Empty);
    }
    for attempt in 1..=spec.max_tries {
        let anchors: Vec<usize> = (0..spec.anchors)
            .map(|_| occupied[rng.random_range(0..occupied.len())])
            .collect();
        let need = if spec.require_distinct_candidates {
            (spec.positives.max(1), spec.negatives.max(1))
        } else {
            (1, 1)
        };
        let Some(candidates) = candidates_per_anchor(store, &occupied, &anchors, cuts, need) else {
            continue;
        };
        let mut positives = Vec::with_capacity(spec.anchors * spec.positives);
        let mut negatives = Vec::with_capacity(spec.anchors * spec.negatives);
        for (pos, neg) in &candidates {
            positives.extend((0..spec.positives).map(|_| pos[rng.random_range(0..pos.len())]));
            negatives.extend((0..spec.negatives).map(|_| neg[rng.random_range(0..neg.len())]));
        }
        return Ok(TupleBatch {
            anchors,
            positives,
            negatives,
            positives_per_anchor: spec.positives,
            negatives_per_anchor: spec.negatives,
            tries: attempt,
            store,
        });
    }
    Err(SampleError::NoValidTuple {
        tries: spec.max_tries,
    })
}

/// (positive slots, negative slots) per anchor, or `None` if some anchor has fewer than
/// `need` = (positives, negatives) of them.
fn candidates_per_anchor<T>(
    store: &SlotStore<T>,
    occupied: &[usize],
    anchors: &[usize],
    cuts: &dyn CutRule,
    need: (usize, usize),
) -> Option<Vec<(Vec<usize>, Vec<usize>)>> {
    anchors
        .iter()
        .map(|&anchor| {
            let row = store.relevance_row(anchor, occupied);
            let c = cuts.cuts(&row);
            if !(c.pos.is_finite() && c.neg.is_finite()) {
                return None;
            }
            let pick = |keep: &dyn Fn(f32) -> bool| -> Vec<usize> {
                occupied
                    .iter()
                    .zip(&row)
                    .filter(|&(_, &r)| keep(r))
                    .map(|(&s, _)| s)
                    .collect()
            };
            let positives = pick(&|r| r >= c.pos);
            let negatives = pick(&|r| r <= c.neg);
            (positives.len() >= need.0 && negatives.len() >= need.1)
                .then_some((positives, negatives))
        })
        .collect()
}
