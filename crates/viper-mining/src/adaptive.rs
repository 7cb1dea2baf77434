//! VIPeR's adaptive mining: a loss-difference controller over shared hardness ranks.

use serde::{Deserialize, Serialize};

use crate::hard::select_at_ranks;
use crate::{finite_mean, Miner, Selection, Similarities};

/// Thresholds of the adaptive controller (VIPeR paper §IV; `losses/loss.py` of the official
/// code). Defaults: `t_d = 0.05`, `t_e = 0.03`. The official code uses `t_d = 0.08` on
/// Nordland ([`AdaptiveConfig::official_nordland`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptiveConfig {
    /// T_d: a loss increase `ΔL > t_d` makes mining easier (ranks move one step away from
    /// the hardest).
    pub t_d: f32,
    /// T_e: a loss decrease `−ΔL > t_e` makes mining harder (ranks move one step toward the
    /// hardest).
    pub t_e: f32,
}

impl Default for AdaptiveConfig {
    fn default() -> Self {
        AdaptiveConfig {
            t_d: 0.05,
            t_e: 0.03,
        }
    }
}

impl AdaptiveConfig {
    /// The official code's Nordland setting: `t_d = 0.08`, `t_e = 0.03`.
    pub fn official_nordland() -> Self {
        AdaptiveConfig {
            t_d: 0.08,
            t_e: 0.03,
        }
    }
}

/// VIPeR's adaptive miner.
///
/// One negative rank `j` and one positive rank `i` are shared by all anchors; both start at
/// 0 (the hardest: highest `s_an`, lowest `s_ap`). After each observed step with batch-mean
/// triplet loss `L_k`, `ΔL = L_k − L_{k−1}`:
/// - `ΔL > t_d` → easier: `j += 1`, and `i += 1` (only matters when m > 1);
/// - `−ΔL > t_e` → harder: `j −= 1`, `i −= 1`;
/// - otherwise the ranks stay.
///
/// Ranks are clamped to `[0, n−1]` and `[0, m−1]` (the shape of the last
/// [`select`](Miner::select)). The first observed step only records `L_0`. `L_{k−1}` is
/// updated at every observed step, whether or not the ranks moved. Moving the positive rank
/// follows the paper's text (read as "both ranks away from the hardest"); with one positive,
/// as in the paper and the official code, only the negative rank moves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdaptiveMiner {
    config: AdaptiveConfig,
    positive_rank: usize,
    negative_rank: usize,
    previous_loss: Option<f32>,
    /// (m, n) of the last selection: the clamping range.
    shape: Option<(usize, usize)>,
}

impl AdaptiveMiner {
    /// A controller at the hardest ranks with no previous loss.
    pub fn new(config: AdaptiveConfig) -> Self {
        AdaptiveMiner {
            config,
            positive_rank: 0,
            negative_rank: 0,
            previous_loss: None,
            shape: None,
        }
    }

    /// Its thresholds.
    pub fn config(&self) -> AdaptiveConfig {
        self.config
    }

    /// Current shared positive rank `i` (0 = lowest `s_ap`).
    pub fn positive_rank(&self) -> usize {
        self.positive_rank
    }

    /// Current shared negative rank `j` (0 = highest `s_an`).
    pub fn negative_rank(&self) -> usize {
        self.negative_rank
    }

    /// `L_{k−1}`, the last observed batch-mean loss (`None` before the first step).
    pub fn previous_loss(&self) -> Option<f32> {
        self.previous_loss
    }

    fn clamp_ranks(&mut self) {
        let (m, n) = self.shape.unwrap_or((1, 1));
        self.positive_rank = self.positive_rank.min(m - 1);
        self.negative_rank = self.negative_rank.min(n - 1);
    }
}

impl Miner for AdaptiveMiner {
    fn select(&mut self, similarities: &Similarities<'_>) -> Selection {
        self.shape = Some((similarities.positives(), similarities.negatives()));
        self.clamp_ranks();
        select_at_ranks(similarities, self.positive_rank, self.negative_rank)
    }

    fn observe(&mut self, triplet_losses: &[f32]) {
        let Some(loss) = finite_mean(triplet_losses) else {
            return;
        };
        if let Some(previous) = self.previous_loss {
            let delta = loss - previous;
            if delta > self.config.t_d {
                self.positive_rank += 1;
                self.negative_rank += 1;
            } else if -delta > self.config.t_e {
                self.positive_rank = self.positive_rank.saturating_sub(1);
                self.negative_rank = self.negative_rank.saturating_sub(1);
            }
            self.clamp_ranks();
        }
        self.previous_loss = Some(loss);
    }

    fn name(&self) -> &'static str {
        "adaptive"
    }
}
