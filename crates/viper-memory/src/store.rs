//! Fixed slots holding items, with the relevance between every pair of occupied slots.

use serde::{Deserialize, Serialize};

/// The relevance of stored item `a` to stored item `b` (larger = closer). It may be
/// asymmetric (TartanAir's sIoU(a → b)); both directions are computed and stored.
pub type RelevanceFn<'a, T> = &'a dyn Fn(&T, &T) -> f32;

/// `capacity` slots, each empty or holding one item, and the matrix
/// `R[i][j] = relevance(item_i, item_j)` for every pair of occupied slots.
///
/// The matrix is maintained incrementally: putting an item into a slot computes only that
/// slot's row and column against the occupied slots; moving an item between slots copies
/// its row and column (no relevance calls). Entries involving an empty slot are stale and
/// never read. Infinite relevances are stored as `±f32::MAX` (so comparisons with finite
/// cuts are unchanged and snapshots stay valid JSON); NaN is stored as NaN and is neither
/// positive nor negative under any cut.
#[derive(Debug, Clone, Deserialize)]
#[serde(try_from = "StoreRepr<T>")]
#[serde(bound(deserialize = "T: Deserialize<'de>"))]
pub struct SlotStore<T> {
    items: Vec<Option<T>>,
    relevance: Vec<f32>,
    occupied: usize,
}

impl<T> SlotStore<T> {
    /// `capacity` empty slots.
    pub fn new(capacity: usize) -> Self {
        SlotStore {
            items: (0..capacity).map(|_| None).collect(),
            relevance: vec![f32::NAN; capacity * capacity],
            occupied: 0,
        }
    }

    /// Number of slots.
    pub fn capacity(&self) -> usize {
        self.items.len()
    }

    /// Number of occupied slots.
    pub fn len(&self) -> usize {
        self.occupied
    }

    /// Whether no slot is occupied.
    pub fn is_empty(&self) -> bool {
        self.occupied == 0
    }

    /// The item in `slot`, if any (`None` also for a slot past the capacity).
    pub fn item(&self, slot: usize) -> Option<&T> {
        self.items.get(slot).and_then(Option::as_ref)
    }

    /// The occupied slots in increasing order.
    pub fn occupied_slots(&self) -> Vec<usize> {
        (0..self.capacity())
            .filter(|&s| self.items[s].is_some())
            .collect()
    }

    /// `R[from][to]` = relevance(item in `from` → item in `to`); `None` unless both slots are
    /// occupied.
    pub fn relevance(&self, from: usize, to: usize) -> Option<f32> {
        (self.item(from).is_some() && self.item(to).is_some())
            .then(|| self.relevance[from * self.capacity() + to])
    }

    /// Anchor `from`'s relevance to each slot of `slots`, in that order (the slots must be
    /// occupied; used by sampling, which passes the occupied list).
    pub(crate) fn relevance_row(&self, from: usize, slots: &[usize]) -> Vec<f32> {
        let row = &self.relevance[from * self.capacity()..(from + 1) * self.capacity()];
        slots.iter().map(|&s| row[s]).collect()
    }

    /// Puts `item` into `slot` (dropping what was there) and computes its relevance row and
    /// column against every occupied slot, itself included: `2·len − 1` relevance calls.
    pub(crate) fn put(&mut self, slot: usize, item: T, relevance: RelevanceFn<'_, T>) {
        self.take(slot);
        let cap = self.capacity();
        for other in 0..cap {
            if let Some(other_item) = &self.items[other] {
                self.relevance[slot * cap + other] = sanitize(relevance(&item, other_item));
                self.relevance[other * cap + slot] = sanitize(relevance(other_item, &item));
            }
        }
        self.relevance[slot * cap + slot] = sanitize(relevance(&item, &item));
        self.items[slot] = Some(item);
        self.occupied += 1;
    }

    /// Moves the item in `from` to `to` (dropping what was in `to`), carrying its relevance
    /// row and column along. No-op if `from` is empty or equals `to`.
    pub(crate) fn relocate(&mut self, from: usize, to: usize) {
        if from == to || self.items[from].is_none() {
            return;
        }
        self.take(to);
        let cap = self.capacity();
        for other in 0..cap {
            if other != from && other != to && self.items[other].is_some() {
                self.relevance[to * cap + other] = self.relevance[from * cap + other];
                self.relevance[other * cap + to] = self.relevance[other * cap + from];
            }
        }
        self.relevance[to * cap + to] = self.relevance[from * cap + from];
        self.items[to] = self.items[from].take();
    }

    /// Empties `slot`, returning its item.
    pub(crate) fn take(&mut self, slot: usize) -> Option<T> {
        let item = self.items[slot].take();
        if item.is_some() {
            self.occupied -= 1;
        }
        item
    }
}

fn sanitize(value: f32) -> f32 {
    if value.is_infinite() {
        value.signum() * f32::MAX
    } else {
        value
    }
}

/// Serialised form: items, and the matrix with NaN written as `null` (JSON has no NaN).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StoreRepr<T> {
    items: Vec<Option<T>>,
    relevance: Vec<Option<f32>>,
}

impl<T: Serialize> Serialize for SlotStore<T> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        // borrowed mirror of StoreRepr, so a snapshot never clones the items
        #[derive(Serialize)]
        struct Borrowed<'a, T> {
            items: &'a [Option<T>],
            relevance: NanAsNull<'a>,
        }
        Borrowed {
            items: &self.items,
            relevance: NanAsNull(&self.relevance),
        }
        .serialize(serializer)
    }
}

struct NanAsNull<'a>(&'a [f32]);

impl Serialize for NanAsNull<'_> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_seq(self.0.iter().map(|r| (!r.is_nan()).then_some(*r)))
    }
}

impl<T> TryFrom<StoreRepr<T>> for SlotStore<T> {
    type Error = String;

    fn try_from(repr: StoreRepr<T>) -> Result<Self, String> {
        let capacity = repr.items.len();
        if repr.relevance.len() != capacity * capacity {
            return Err(format!(
                "memory snapshot: relevance matrix has {} entries, expected {capacity}×{capacity} = {}",
                repr.relevance.len(),
                capacity * capacity
            ));
        }
        let occupied = repr.items.iter().filter(|i| i.is_some()).count();
        Ok(SlotStore {
            items: repr.items,
            relevance: repr
                .relevance
                .into_iter()
                .map(|r| r.unwrap_or(f32::NAN))
                .collect(),
            occupied,
        })
    }
}
