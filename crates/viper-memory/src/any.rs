//! One serialisable type over the replay memories, chosen by configuration.

use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::{
    MultiStageBank, MultiStageConfig, MultiStageConfigError, NaiveQueue, NaiveQueueConfig,
    RelevanceFn, ReplayMemory, SlotStore,
};

/// Which replay memory to build, as in a method config: `{"kind": "naive", "capacity": 1000}`
/// or `{"kind": "multi_stage", "sensory": 400, "working": 400, "long_term": 200}` (missing
/// fields take the defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MemoryConfig {
    /// [`NaiveQueue`].
    Naive(NaiveQueueConfig),
    /// [`MultiStageBank`].
    MultiStage(MultiStageConfig),
}

impl MemoryConfig {
    /// An empty memory of this kind.
    pub fn build<T>(&self) -> Result<AnyMemory<T>, MultiStageConfigError> {
        Ok(match self {
            MemoryConfig::Naive(config) => AnyMemory::Naive(NaiveQueue::new(*config)),
            MemoryConfig::MultiStage(config) => {
                AnyMemory::MultiStage(MultiStageBank::new(*config)?)
            }
        })
    }
}

/// A [`NaiveQueue`] or a [`MultiStageBank`]: what a trainer holds and checkpoints.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[serde(bound(serialize = "T: Serialize", deserialize = "T: Deserialize<'de>"))]
pub enum AnyMemory<T> {
    /// AirLoop's FIFO.
    Naive(NaiveQueue<T>),
    /// VIPeR's bank.
    MultiStage(MultiStageBank<T>),
}

impl<T> AnyMemory<T> {
    fn inner(&self) -> &dyn ReplayMemory<T> {
        match self {
            AnyMemory::Naive(m) => m,
            AnyMemory::MultiStage(m) => m,
        }
    }

    fn inner_mut(&mut self) -> &mut dyn ReplayMemory<T> {
        match self {
            AnyMemory::Naive(m) => m,
            AnyMemory::MultiStage(m) => m,
        }
    }
}

impl<T> ReplayMemory<T> for AnyMemory<T> {
    fn begin_environment(&mut self, rng: &mut dyn RngCore) {
        self.inner_mut().begin_environment(rng)
    }

    fn insert_batch(
        &mut self,
        items: Vec<T>,
        relevance: RelevanceFn<'_, T>,
        rng: &mut dyn RngCore,
    ) {
        self.inner_mut().insert_batch(items, relevance, rng)
    }

    fn store(&self) -> &SlotStore<T> {
        self.inner().store()
    }
}
