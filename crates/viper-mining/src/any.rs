//! One serialisable type over all miners, chosen by configuration.

use serde::{Deserialize, Serialize};

use crate::{
    AdaptiveConfig, AdaptiveMiner, HardMiner, Miner, RandomMiner, Selection, Similarities,
    SmartConfig, SmartMiner,
};

/// Which miner to build, as it appears in a method config, e.g. `{"kind": "adaptive",
/// "t_d": 0.08}` or, in TOML, `kind = "random"` with `seed = 7`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MinerConfig {
    /// [`RandomMiner`] with this seed.
    Random {
        /// Seed of the miner's generator.
        seed: u64,
    },
    /// [`HardMiner`].
    Hard,
    /// [`AdaptiveMiner`] with these thresholds.
    Adaptive(AdaptiveConfig),
    /// [`SmartMiner`] with these settings.
    Smart(SmartConfig),
}

impl MinerConfig {
    /// A fresh miner in its initial state.
    pub fn build(&self) -> AnyMiner {
        match self {
            MinerConfig::Random { seed } => AnyMiner::Random(RandomMiner::new(*seed)),
            MinerConfig::Hard => AnyMiner::Hard(HardMiner),
            MinerConfig::Adaptive(config) => AnyMiner::Adaptive(AdaptiveMiner::new(*config)),
            MinerConfig::Smart(config) => AnyMiner::Smart(SmartMiner::new(*config)),
        }
    }
}

/// Any of the miners, with its state: what a trainer holds and checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AnyMiner {
    /// A [`RandomMiner`].
    Random(RandomMiner),
    /// A [`HardMiner`].
    Hard(HardMiner),
    /// An [`AdaptiveMiner`].
    Adaptive(AdaptiveMiner),
    /// A [`SmartMiner`].
    Smart(SmartMiner),
}

impl AnyMiner {
    fn inner(&mut self) -> &mut dyn Miner {
        match self {
            AnyMiner::Random(m) => m,
            AnyMiner::Hard(m) => m,
            AnyMiner::Adaptive(m) => m,
            AnyMiner::Smart(m) => m,
        }
    }
}

impl Miner for AnyMiner {
    fn select(&mut self, similarities: &Similarities<'_>) -> Selection {
        self.inner().select(similarities)
    }

    fn observe(&mut self, triplet_losses: &[f32]) {
        self.inner().observe(triplet_losses)
    }

    fn name(&self) -> &'static str {
        match self {
            AnyMiner::Random(m) => m.name(),
            AnyMiner::Hard(m) => m.name(),
            AnyMiner::Adaptive(m) => m.name(),
            AnyMiner::Smart(m) => m.name(),
        }
    }
}
