//! Tuple miners for triplet training: which of an anchor's candidate positives and negatives
//! go into the loss.
//!
//! The trainer draws, for each of `A` anchors, `m` candidate positives and `n` candidate
//! negatives from its replay memory, embeds them, and computes the cosine similarities
//! `s_ap` (A×m) and `s_an` (A×n). A [`Miner`] then picks one positive and one negative per
//! anchor ([`Miner::select`]); after the loss is computed the trainer reports the step's
//! triplet losses back ([`Miner::observe`]), which is what the stateful miners learn from.
//!
//! Implementations:
//! - [`RandomMiner`]: uniform choice, seeded (Finetune/EWC/SI/AirLoop with m = n = 1 make the
//!   choice trivial; with n > 1 it is the "random" ablation).
//! - [`HardMiner`]: the hardest candidates (highest `s_an`, lowest `s_ap`); "hard-5" and
//!   "hard-10" are this miner with n = 5 and n = 10 candidates.
//! - [`AdaptiveMiner`]: VIPeR's loss-difference controller over a rank shared by all anchors.
//! - [`SmartMiner`]: an *approximation* of Harwood et al.'s smart mining (ICCV 2017): a
//!   controller that moves the shared negative rank to keep the fraction of active triplets
//!   at a target.
//!
//! "Rank" means position in hardness order: rank 0 is the hardest candidate (for negatives
//! the highest similarity, for positives the lowest), rank 1 the next, and so on. Ties keep
//! the candidates' original order (lower index first).
//!
//! Every miner is plain data (serde), so its state goes into training checkpoints: a miner
//! restored from a snapshot continues exactly as the original would have ([`AnyMiner`] wraps
//! them in one serialisable type chosen by a [`MinerConfig`]).
//!
//! This crate has no tensor dependency: it works on `f32` slices.
//!
//! ```
//! use viper_mining::{AdaptiveConfig, AdaptiveMiner, Miner, Similarities};
//!
//! let mut miner = AdaptiveMiner::new(AdaptiveConfig::default());
//! // 2 anchors, 1 positive and 3 negatives each (row-major)
//! let sims = Similarities::new(2, 1, 3, &[0.9, 0.8], &[0.1, 0.7, 0.3, 0.6, 0.2, 0.4])?;
//! let chosen = miner.select(&sims);
//! assert_eq!(chosen.negative, vec![1, 0]); // rank 0: each anchor's most similar negative
//! let losses: Vec<f32> = chosen
//!     .chosen_similarities(&sims)
//!     .iter()
//!     .map(|(ap, an)| (an - ap + 1.0).max(0.0))
//!     .collect();
//! miner.observe(&losses); // the first step only records the loss
//! # Ok::<(), viper_mining::ShapeError>(())
//! ```
#![warn(missing_docs)]

mod adaptive;
mod any;
mod hard;
mod random;
mod ranking;
mod smart;
mod tuples;

pub use adaptive::{AdaptiveConfig, AdaptiveMiner};
pub use any::{AnyMiner, MinerConfig};
pub use hard::HardMiner;
pub use random::RandomMiner;
pub use ranking::{hardest_negative_at_rank, hardest_positive_at_rank};
pub use smart::{SmartConfig, SmartMiner};
pub use tuples::{Selection, ShapeError, Similarities};

/// Chooses one positive and one negative per anchor from its candidates.
///
/// A training step calls [`select`](Miner::select) once over all anchors, computes the loss
/// on the chosen triplets, then calls [`observe`](Miner::observe) with those triplet losses.
/// A step that is skipped (no valid tuple) calls neither.
pub trait Miner {
    /// Picks, for every anchor, the index of one of its `m` positives and one of its `n`
    /// negatives.
    fn select(&mut self, similarities: &Similarities<'_>) -> Selection;

    /// Reports the losses of the triplets the last [`select`](Miner::select) chose (one value
    /// per triplet; the batch-mean loss is their mean). Empty or non-finite feedback is
    /// ignored, so a NaN step cannot freeze a controller.
    fn observe(&mut self, triplet_losses: &[f32]);

    /// Short name for logs and result files (`"random"`, `"hard"`, `"adaptive"`, `"smart"`).
    fn name(&self) -> &'static str;
}

/// Mean of the losses, or `None` when there are none or the mean is not finite.
pub(crate) fn finite_mean(losses: &[f32]) -> Option<f32> {
    if losses.is_empty() {
        return None;
    }
    // accumulate in f64 so the mean does not depend on summation order for small batches
    let sum: f64 = losses.iter().map(|&l| f64::from(l)).sum();
    let mean = (sum / losses.len() as f64) as f32;
    mean.is_finite().then_some(mean)
}
