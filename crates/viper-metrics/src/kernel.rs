//! Row kernels shared by the retrieval metrics.
//!
//! Each kernel walks a row of similarities and the matching row of the relevance mask. Two
//! facts make them fast:
//!
//! - **Relevance is sparse.** A query has a handful of relevant frames among thousands, so
//!   the row is cut into blocks of `BLOCK` entries and each block's mask is OR-reduced first
//!   (cheap: a quarter of the bytes of the similarities, packed ORs). A block without any
//!   relevant entry takes a mask-free path (or is skipped entirely when only relevant entries
//!   matter); only the few mixed blocks pay for the per-entry selects.
//! - **No branches, many lanes.** The inner loops keep `LANES` independent accumulators and
//!   use selects instead of branches, so the compiler emits packed compares, max and integer
//!   adds (SSE2 on the default x86-64 target) without one long dependency chain. Max and
//!   integer counts are exact in any order, so the results do not depend on the blocking.

use crate::matrix::Score;

/// Accumulator lanes: four SSE registers of f32, enough to hide compare/select latency.
const LANES: usize = 16;
/// Entries per mask block (a multiple of `LANES`): 64 mask bytes, 256 similarity bytes (f32).
const BLOCK: usize = 4 * LANES;

/// Whether any entry of a mask block is relevant, as a branch-free OR (vectorises).
#[inline(always)]
fn any_relevant(mask: &[bool]) -> bool {
    mask.iter().fold(0u8, |acc, &b| acc | b as u8) != 0
}

/// Per-lane accumulators for [`masked_max_count`].
struct MaxCount<S> {
    best: [S; LANES],
    picked: [u32; LANES],
}

impl<S: Score> MaxCount<S> {
    #[inline(always)]
    fn all(&mut self, sim: &[[S; LANES]]) {
        for s in sim {
            for (best, &v) in self.best.iter_mut().zip(s) {
                *best = if v > *best { v } else { *best };
            }
        }
    }

    #[inline(always)]
    fn masked<const PICK: bool>(&mut self, sim: &[[S; LANES]], rel: &[[bool; LANES]]) {
        for (s, r) in sim.iter().zip(rel) {
            for l in 0..LANES {
                let take = r[l] == PICK;
                let candidate = if take { s[l] } else { S::NEG_INFINITY };
                self.best[l] = if candidate > self.best[l] {
                    candidate
                } else {
                    self.best[l]
                };
                self.picked[l] += take as u32;
            }
        }
    }
}

/// Over the entries whose relevance equals `PICK`: the maximum similarity (starting from
/// `init`) and how many such entries there are. NaN similarities never raise the maximum.
#[inline(always)]
pub(crate) fn masked_max_count<S: Score, const PICK: bool>(
    sim: &[S],
    rel: &[bool],
    init: S,
) -> (S, usize) {
    debug_assert_eq!(sim.len(), rel.len());
    let (sim_blocks, sim_tail) = sim.as_chunks::<BLOCK>();
    let (rel_blocks, rel_tail) = rel.as_chunks::<BLOCK>();
    let mut acc = MaxCount {
        best: [init; LANES],
        picked: [0u32; LANES],
    };
    // Entries counted without looking at the mask (whole irrelevant blocks when PICK = false).
    let mut bulk = 0usize;
    for (s, r) in sim_blocks.iter().zip(rel_blocks) {
        let (s, _) = s.as_chunks::<LANES>();
        if any_relevant(r) {
            acc.masked::<PICK>(s, r.as_chunks::<LANES>().0);
        } else if !PICK {
            acc.all(s);
            bulk += BLOCK;
        }
    }
    // The remainder (< BLOCK entries): whole lanes first, then one by one.
    let (s, s_rest) = sim_tail.as_chunks::<LANES>();
    let (r, r_rest) = rel_tail.as_chunks::<LANES>();
    acc.masked::<PICK>(s, r);
    let mut max = init;
    let mut count = bulk;
    for l in 0..LANES {
        if acc.best[l] > max {
            max = acc.best[l];
        }
        count += acc.picked[l] as usize;
    }
    for (&s, &r) in s_rest.iter().zip(r_rest) {
        if r == PICK {
            count += 1;
            if s > max {
                max = s;
            }
        }
    }
    (max, count)
}

/// Counts, per lane, entries with relevance `PICK` (or any relevance when `MASKED` is
/// false) above the threshold.
#[inline(always)]
fn count_lanes<S: Score, const PICK: bool, const INCLUSIVE: bool, const MASKED: bool>(
    hits: &mut [u32; LANES],
    sim: &[[S; LANES]],
    rel: &[[bool; LANES]],
    threshold: S,
) {
    let above = |s: S| {
        if INCLUSIVE {
            s >= threshold
        } else {
            s > threshold
        }
    };
    if MASKED {
        for (s, r) in sim.iter().zip(rel) {
            for l in 0..LANES {
                hits[l] += ((r[l] == PICK) & above(s[l])) as u32;
            }
        }
    } else {
        for s in sim {
            for l in 0..LANES {
                hits[l] += above(s[l]) as u32;
            }
        }
    }
}

/// Number of entries whose relevance equals `PICK` and whose similarity is above `threshold`
/// (`>` when `INCLUSIVE` is false, `>=` when true). NaN similarities are never counted.
#[inline(always)]
pub(crate) fn masked_count_above<S: Score, const PICK: bool, const INCLUSIVE: bool>(
    sim: &[S],
    rel: &[bool],
    threshold: S,
) -> usize {
    debug_assert_eq!(sim.len(), rel.len());
    let (sim_blocks, sim_tail) = sim.as_chunks::<BLOCK>();
    let (rel_blocks, rel_tail) = rel.as_chunks::<BLOCK>();
    let mut hits = [0u32; LANES];
    for (s, r) in sim_blocks.iter().zip(rel_blocks) {
        let (s, _) = s.as_chunks::<LANES>();
        let (r_lanes, _) = r.as_chunks::<LANES>();
        if any_relevant(r) {
            count_lanes::<S, PICK, INCLUSIVE, true>(&mut hits, s, r_lanes, threshold);
        } else if !PICK {
            count_lanes::<S, PICK, INCLUSIVE, false>(&mut hits, s, r_lanes, threshold);
        }
    }
    let (s, s_rest) = sim_tail.as_chunks::<LANES>();
    let (r, r_rest) = rel_tail.as_chunks::<LANES>();
    count_lanes::<S, PICK, INCLUSIVE, true>(&mut hits, s, r, threshold);
    let mut count: usize = hits.iter().map(|&h| h as usize).sum();
    for (&s, &r) in s_rest.iter().zip(r_rest) {
        let above = if INCLUSIVE {
            s >= threshold
        } else {
            s > threshold
        };
        count += ((r == PICK) & above) as usize;
    }
    count
}

/// Splits row `i` of a square matrix around its diagonal entry: `(before, after)`.
#[inline(always)]
pub(crate) fn without_diagonal<T>(row: &[T], i: usize) -> (&[T], &[T]) {
    let (before, rest) = row.split_at(i);
    (before, &rest[1..])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 300 entries: blocks without relevant entries (0..64, 128..192), mixed blocks, a
    /// remainder with whole lanes and a ragged end, so every code path runs.
    fn row() -> (Vec<f32>, Vec<bool>) {
        let sim: Vec<f32> = (0..300).map(|k| ((k * 7) % 11) as f32 - 5.0).collect();
        let rel: Vec<bool> = (0..300)
            .map(|k| !(0..64).contains(&k) && !(128..192).contains(&k) && k % 3 == 0)
            .collect();
        (sim, rel)
    }

    #[test]
    fn masked_max_count_matches_a_plain_loop() {
        let (sim, rel) = row();
        for pick in [false, true] {
            let picked: Vec<f32> = sim
                .iter()
                .zip(&rel)
                .filter(|(_, &r)| r == pick)
                .map(|(&s, _)| s)
                .collect();
            let expected_max = picked.iter().copied().fold(-100.0f32, f32::max);
            let got = if pick {
                masked_max_count::<f32, true>(&sim, &rel, -100.0)
            } else {
                masked_max_count::<f32, false>(&sim, &rel, -100.0)
            };
            assert_eq!(got, (expected_max, picked.len()));
        }
    }

    #[test]
    fn count_above_is_strict_or_inclusive() {
        let (sim, rel) = row();
        let reference = |pick: bool, inclusive: bool, t: f32| {
            sim.iter()
                .zip(&rel)
                .filter(|(&s, &r)| r == pick && if inclusive { s >= t } else { s > t })
                .count()
        };
        for t in [-5.0f32, 0.0, 2.0, 5.0] {
            let got = [
                masked_count_above::<f32, false, false>(&sim, &rel, t),
                masked_count_above::<f32, false, true>(&sim, &rel, t),
                masked_count_above::<f32, true, false>(&sim, &rel, t),
                masked_count_above::<f32, true, true>(&sim, &rel, t),
            ];
            let expected = [
                reference(false, false, t),
                reference(false, true, t),
                reference(true, false, t),
                reference(true, true, t),
            ];
            assert_eq!(got, expected, "threshold {t}");
        }
    }

    #[test]
    fn nan_never_counts_or_raises_the_maximum() {
        let sim = [f32::NAN, 0.5, f32::NAN];
        let rel = [false, false, false];
        assert_eq!(masked_max_count::<f32, false>(&sim, &rel, 0.0), (0.5, 3));
        assert_eq!(masked_count_above::<f32, false, true>(&sim, &rel, 0.0), 1);
    }

    #[test]
    fn diagonal_split() {
        let row = [0, 1, 2, 3];
        assert_eq!(without_diagonal(&row, 0), (&[][..], &[1, 2, 3][..]));
        assert_eq!(without_diagonal(&row, 2), (&[0, 1][..], &[3][..]));
        assert_eq!(without_diagonal(&row, 3), (&[0, 1, 2][..], &[][..]));
    }
}
