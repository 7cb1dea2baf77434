//! AirLoop's memory: a FIFO of the current environment.

use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::{RelevanceFn, ReplayMemory, SlotStore};

/// Size of a [`NaiveQueue`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NaiveQueueConfig {
    /// Frames kept (1000, AirLoop's `--mem-size`).
    pub capacity: usize,
}

impl Default for NaiveQueueConfig {
    fn default() -> Self {
        NaiveQueueConfig { capacity: 1000 }
    }
}

/// The last `capacity` frames of the current environment, as a ring buffer: frame `k` of the
/// environment goes to slot `k mod capacity`, overwriting the oldest. Emptied by
/// [`begin_environment`](ReplayMemory::begin_environment), so it never holds earlier
/// environments (AirLoop builds a fresh memory per environment).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(bound(serialize = "T: Serialize", deserialize = "T: Deserialize<'de>"))]
#[serde(try_from = "NaiveQueueRepr<T>")]
pub struct NaiveQueue<T> {
    store: SlotStore<T>,
    /// Slot of the next write.
    next: usize,
}

impl<T> NaiveQueue<T> {
    /// An empty queue; a capacity of 0 is raised to 1.
    pub fn new(config: NaiveQueueConfig) -> Self {
        NaiveQueue {
            store: SlotStore::new(config.capacity.max(1)),
            next: 0,
        }
    }

    /// The stored frames' slots, oldest first.
    pub fn slots_oldest_first(&self) -> Vec<usize> {
        let cap = self.store.capacity();
        let len = self.store.len();
        // once full, the oldest is the next to be overwritten
        let start = if len == cap { self.next } else { 0 };
        (0..len).map(|k| (start + k) % cap).collect()
    }

    /// The stored frames, oldest first.
    pub fn items_oldest_first(&self) -> Vec<&T> {
        self.slots_oldest_first()
            .into_iter()
            .filter_map(|s| self.store.item(s))
            .collect()
    }
}

impl<T> ReplayMemory<T> for NaiveQueue<T> {
    fn begin_environment(&mut self, _rng: &mut dyn RngCore) {
        for slot in 0..self.store.capacity() {
            self.store.take(slot);
        }
        self.next = 0;
    }

    fn insert_batch(
        &mut self,
        items: Vec<T>,
        relevance: RelevanceFn<'_, T>,
        _rng: &mut dyn RngCore,
    ) {
        for item in items {
            self.store.put(self.next, item, relevance);
            self.next = (self.next + 1) % self.store.capacity();
        }
    }

    fn store(&self) -> &SlotStore<T> {
        &self.store
    }
}

/// Deserialised form, checked before it becomes a [`NaiveQueue`].
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NaiveQueueRepr<T> {
    store: SlotStore<T>,
    next: usize,
}

impl<T> TryFrom<NaiveQueueRepr<T>> for NaiveQueue<T> {
    type Error = String;

    fn try_from(repr: NaiveQueueRepr<T>) -> Result<Self, String> {
        let cap = repr.store.capacity();
        if cap == 0 || repr.next >= cap {
            return Err(format!(
                "naive queue snapshot: next slot {} outside capacity {cap}",
                repr.next
            ));
        }
        // the ring fills slots 0, 1, … in order, so until it is full they are 0..len
        let len = repr.store.len();
        let expected: Vec<usize> = if len == cap {
            (0..cap).collect()
        } else {
            (0..len).collect()
        };
        if repr.store.occupied_slots() != expected || (len < cap && repr.next != len) {
            return Err(
                "naive queue snapshot: occupied slots do not match the ring position".into(),
            );
        }
        Ok(NaiveQueue {
            store: repr.store,
            next: repr.next,
        })
    }
}
