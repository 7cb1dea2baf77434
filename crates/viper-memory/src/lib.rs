//! Replay memories for continual place recognition, generic over what is stored.
//!
//! A continual place-recognition trainer sees one environment at a time, its frames in
//! sequence order. Each incoming batch is written to a replay memory, and every training
//! step draws its tuples (anchor, positives, negatives) *from the memory*. This crate holds
//! those memories; it knows nothing about images or tensors:
//!
//! - the stored item `T` is whatever the caller keeps (a frame id with its pose, an image);
//! - the caller supplies the relevance `rel(a, b) -> f32` (larger = closer; may be
//!   asymmetric, like TartanAir's sIoU) and the positive/negative [`CutRule`].
//!
//! Memories:
//! - [`NaiveQueue`]: AirLoop's FIFO of the current environment (1000 frames), cleared at
//!   every environment switch.
//! - [`MultiStageBank`]: VIPeR's sensory FIFO → working memory (reservoir) → long-term
//!   memory mixed at environment switches.
//! - [`BalancedPairMemory`]: InCloud's K positive pairs balanced over past environments.
//!
//! The first two implement [`ReplayMemory`]: they keep the relevance matrix over their
//! slots up to date incrementally ([`SlotStore`]) and draw tuples with [`sample_tuples`]
//! (AirLoop's sampler: uniform anchors, uniform positives/negatives within the cuts, up to
//! 10 tries, then [`SampleError::NoValidTuple`]). [`AnyMemory`] holds either one, chosen by
//! a [`MemoryConfig`].
//!
//! All randomness comes from the generator the caller passes in, and every memory is plain
//! data under serde: a checkpoint of (memory, caller's generator) restores to a state that
//! continues exactly as the uninterrupted run.
//!
//! ```
//! use rand::SeedableRng;
//! use rand_chacha::ChaCha8Rng;
//! use viper_memory::{Cuts, MultiStageBank, MultiStageConfig, ReplayMemory, TupleSpec};
//!
//! // items are (environment, Nordland frame number); relevance 1/(|Δ|+1)
//! let relevance = |a: &(usize, i64), b: &(usize, i64)| 1.0 / ((a.1 - b.1).abs() as f32 + 1.0);
//! let mut rng = ChaCha8Rng::seed_from_u64(0);
//! let mut bank = MultiStageBank::new(MultiStageConfig::default())?;
//! bank.begin_environment(&mut rng);
//! for start in (0..64).step_by(8) {
//!     bank.insert_batch((start..start + 8).map(|p| (0, p)).collect(), &relevance, &mut rng);
//! }
//! // VIPeR's step: 4 anchors × 1 positive × 5 negatives; Nordland's cuts |Δ| ≤ 4 / ≥ 5
//! let spec = TupleSpec { negatives: 5, ..TupleSpec::default() };
//! let tuples = bank.sample(&spec, &Cuts { pos: 1.0 / 5.5, neg: 1.0 / 5.5 }, &mut rng)?;
//! assert_eq!(tuples.items().len(), 4 + 4 + 20);
//! let anchor = tuples.item(tuples.anchors[0]);
//! assert!(tuples.negatives_of(0).iter().all(|&n| (tuples.item(n).1 - anchor.1).abs() >= 5));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![warn(missing_docs)]

mod any;
mod balanced;
mod cuts;
mod multistage;
mod naive;
mod sampling;
mod store;

pub use any::{AnyMemory, MemoryConfig};
pub use balanced::{BalancedPairConfig, BalancedPairMemory, StoredPair};
pub use cuts::{CutRule, Cuts, QuantileCuts};
pub use multistage::{
    MultiStageBank, MultiStageConfig, MultiStageConfigError, ReservoirCount, Stage,
};
pub use naive::{NaiveQueue, NaiveQueueConfig};
pub use sampling::{sample_tuples, SampleError, TupleBatch, TupleSpec};
pub use store::{RelevanceFn, SlotStore};

use rand::RngCore;

/// A replay memory of the current (and possibly earlier) environments.
///
/// Object safe, so a trainer can hold `Box<dyn ReplayMemory<T>>`; for checkpoints use the
/// concrete types or [`AnyMemory`], which are `Serialize + Deserialize`.
pub trait ReplayMemory<T> {
    /// Called when environment `t` starts (also before the first one): does the memory's
    /// environment-switch update.
    fn begin_environment(&mut self, rng: &mut dyn RngCore);

    /// Writes the frames of one incoming batch, in stream order, updating the relevance
    /// matrix with `relevance`.
    fn insert_batch(&mut self, items: Vec<T>, relevance: RelevanceFn<'_, T>, rng: &mut dyn RngCore);

    /// The slots, their items and the relevance matrix.
    fn store(&self) -> &SlotStore<T>;

    /// Number of occupied slots.
    fn len(&self) -> usize {
        self.store().len()
    }

    /// Whether nothing is stored.
    fn is_empty(&self) -> bool {
        self.store().is_empty()
    }

    /// Total number of slots.
    fn capacity(&self) -> usize {
        self.store().capacity()
    }

    /// Draws training tuples over all occupied slots (see [`sample_tuples`]).
    fn sample(
        &self,
        spec: &TupleSpec,
        cuts: &dyn CutRule,
        rng: &mut dyn RngCore,
    ) -> Result<TupleBatch<'_, T>, SampleError> {
        sample_tuples(self.store(), spec, cuts, rng)
    }
}
