//! Hardest candidates.

use serde::{Deserialize, Serialize};

use crate::{hardest_negative_at_rank, hardest_positive_at_rank, Miner, Selection, Similarities};

/// Picks, for every anchor, the hardest negative (highest `s_an`) and the hardest positive
/// (lowest `s_ap`). The ablations "hard-5" and "hard-10" are this miner given 5 or 10
/// candidate negatives per anchor. Stateless.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct HardMiner;

impl Miner for HardMiner {
    fn select(&mut self, similarities: &Similarities<'_>) -> Selection {
        select_at_ranks(similarities, 0, 0)
    }

    fn observe(&mut self, _triplet_losses: &[f32]) {}

    fn name(&self) -> &'static str {
        "hard"
    }
}

/// The candidates at hardness `positive_rank` / `negative_rank` (clamped) for every anchor.
pub(crate) fn select_at_ranks(
    similarities: &Similarities<'_>,
    positive_rank: usize,
    negative_rank: usize,
) -> Selection {
    let anchors = 0..similarities.anchors();
    Selection {
        positive: anchors
            .clone()
            .map(|a| hardest_positive_at_rank(similarities.positive_row(a), positive_rank))
            .collect(),
        negative: anchors
            .map(|a| hardest_negative_at_rank(similarities.negative_row(a), negative_rank))
            .collect(),
    }
}
