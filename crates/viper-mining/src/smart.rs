//! An approximation of smart mining (Harwood et al., ICCV 2017).

use serde::{Deserialize, Serialize};

use crate::hard::select_at_ranks;
use crate::{Miner, Selection, Similarities};

/// Settings of the [`SmartMiner`] controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SmartConfig {
    /// Fraction of active triplets (loss above `active_threshold`) the controller aims for.
    pub target_active_fraction: f32,
    /// Rank units per unit of error: each step the continuous negative rank moves by
    /// `gain × (active_fraction − target)`, so with the defaults at most one rank per step.
    pub gain: f32,
    /// A triplet is active when its loss is strictly greater than this.
    pub active_threshold: f32,
}

impl Default for SmartConfig {
    fn default() -> Self {
        SmartConfig {
            target_active_fraction: 0.5,
            gain: 2.0,
            active_threshold: 0.0,
        }
    }
}

/// A documented **approximation** of Harwood et al.'s smart mining, for the VIPeR ablation.
///
/// The original indexes the whole training set with an approximate nearest-neighbour graph
/// and has an adaptive controller set how hard the mined negatives are. Here the candidates
/// are the trainer's `n` sampled negatives, and the controller is an integral controller on
/// a continuous negative rank `h ∈ [0, n−1]` shared by all anchors (0 = hardest):
/// after each step with active fraction `f` (triplets with loss > `active_threshold`),
/// `h ← clamp(h + gain·(f − target), 0, n−1)`; the negative used is the one at rank
/// `round(h)`. Too many active triplets (mining too hard) make it easier, too few make it
/// harder. Like the original (and VIPeR's official code) it only adapts negatives: the
/// positive is always the hardest. Starts at the hardest rank.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SmartMiner {
    config: SmartConfig,
    hardness: f32,
    negatives: Option<usize>,
}

impl SmartMiner {
    /// A controller at the hardest rank.
    pub fn new(config: SmartConfig) -> Self {
        SmartMiner {
            config,
            hardness: 0.0,
            negatives: None,
        }
    }

    /// Its settings.
    pub fn config(&self) -> SmartConfig {
        self.config
    }

    /// The continuous negative rank `h`.
    pub fn hardness(&self) -> f32 {
        self.hardness
    }

    /// The negative rank used at the next selection, `round(h)`.
    pub fn negative_rank(&self) -> usize {
        // h is clamped to [0, n−1], so the cast cannot wrap
        (self.hardness + 0.5).floor() as usize
    }

    fn max_rank(&self) -> f32 {
        self.negatives.map_or(0, |n| n - 1) as f32
    }
}

impl Miner for SmartMiner {
    fn select(&mut self, similarities: &Similarities<'_>) -> Selection {
        self.negatives = Some(similarities.negatives());
        self.hardness = self.hardness.min(self.max_rank());
        select_at_ranks(similarities, 0, self.negative_rank())
    }

    fn observe(&mut self, triplet_losses: &[f32]) {
        if triplet_losses.is_empty() || triplet_losses.iter().any(|l| !l.is_finite()) {
            return;
        }
        let active = triplet_losses
            .iter()
            .filter(|&&l| l > self.config.active_threshold)
            .count();
        let fraction = active as f32 / triplet_losses.len() as f32;
        let step = self.config.gain * (fraction - self.config.target_active_fraction);
        self.hardness = (self.hardness + step).clamp(0.0, self.max_rank());
    }

    fn name(&self) -> &'static str {
        "smart"
    }
}
