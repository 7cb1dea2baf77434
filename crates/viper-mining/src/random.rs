//! Uniform choice among the candidates.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::{Miner, Selection, Similarities};

/// Picks a positive and a negative uniformly at random for every anchor, ignoring the
/// similarities. The generator is the miner's own seeded ChaCha8 and is part of its
/// serialised state, so a restored miner continues the same sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RandomMiner {
    // boxed: the generator state is large next to the other miners (clippy::large_enum_variant in AnyMiner)
    rng: Box<ChaCha8Rng>,
}

impl RandomMiner {
    /// A miner whose choices are a function of `seed` alone.
    pub fn new(seed: u64) -> Self {
        RandomMiner {
            rng: Box::new(ChaCha8Rng::seed_from_u64(seed)),
        }
    }
}

impl Miner for RandomMiner {
    fn select(&mut self, similarities: &Similarities<'_>) -> Selection {
        let anchors = similarities.anchors();
        let mut positive = Vec::with_capacity(anchors);
        let mut negative = Vec::with_capacity(anchors);
        for _ in 0..anchors {
            positive.push(self.rng.random_range(0..similarities.positives()));
            negative.push(self.rng.random_range(0..similarities.negatives()));
        }
        Selection { positive, negative }
    }

    fn observe(&mut self, _triplet_losses: &[f32]) {}

    fn name(&self) -> &'static str {
        "random"
    }
}
