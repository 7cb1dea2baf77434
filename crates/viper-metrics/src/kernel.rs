//! Branch-free row kernels shared by the retrieval metrics.
//!
//! Each kernel walks a row of similarities and the matching row of the relevance mask once.
//! They keep `LANES` independent accumulators and use selects instead of branches, so the
//! compiler turns the inner loop into packed compares, selects and integer adds (SSE2 on the
//! default x86-64 target) and the per-lane reductions do not form one long dependency chain.
//! The lane accumulators are combined at the end; max and integer counts are exact in any
//! order, so the result does not depend on the lane count.

use crate::matrix::Score;

/// Accumulator lanes: four SSE registers of f32, enough to hide compare/select latency.
const LANES: usize = 16;

/// Over the entries whose relevance equals `PICK`: the maximum similarity (starting from
/// `init`) and how many such entries there are. NaN similarities never raise the maximum.
#[inline(always)]
pub(crate) fn masked_max_count<S: Score, const PICK: bool>(
    sim: &[S],
    rel: &[bool],
    init: S,
) -> (S, usize) {
    debug_assert_eq!(sim.len(), rel.len());
    let (sim_chunks, sim_tail) = sim.as_chunks::<LANES>();
    let (rel_chunks, rel_tail) = rel.as_chunks::<LANES>();
    let mut best = [init; LANES];
    let mut picked = [0u32; LANES];
    for (s, r) in sim_chunks.iter().zip(rel_chunks) {
        for l in 0..LANES {
            let take = r[l] == PICK;
            let candidate = if take { s[l] } else { S::NEG_INFINITY };
            best[l] = if candidate > best[l] {
                candidate
            } else {
                best[l]
            };
            picked[l] += take as u32;
        }
    }
    let mut max = init;
    let mut count = 0usize;
    for l in 0..LANES {
        if best[l] > max {
            max = best[l];
        }
        count += picked[l] as usize;
    }
    for (&s, &r) in sim_tail.iter().zip(rel_tail) {
        if r == PICK {
            count += 1;
            if s > max {
                max = s;
            }
        }
    }
    (max, count)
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
    let (sim_chunks, sim_tail) = sim.as_chunks::<LANES>();
    let (rel_chunks, rel_tail) = rel.as_chunks::<LANES>();
    let above = |s: S| {
        if INCLUSIVE {
            s >= threshold
        } else {
            s > threshold
        }
    };
    let mut hits = [0u32; LANES];
    for (s, r) in sim_chunks.iter().zip(rel_chunks) {
        for l in 0..LANES {
            hits[l] += ((r[l] == PICK) & above(s[l])) as u32;
        }
    }
    let mut count: usize = hits.iter().map(|&h| h as usize).sum();
    for (&s, &r) in sim_tail.iter().zip(rel_tail) {
        count += ((r == PICK) & above(s)) as usize;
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

    /// Rows longer than one chunk with a tail, so both code paths run.
    fn row() -> (Vec<f32>, Vec<bool>) {
        let sim: Vec<f32> = (0..37).map(|k| ((k * 7) % 11) as f32 - 5.0).collect();
        let rel: Vec<bool> = (0..37).map(|k| k % 3 == 0).collect();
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
        for t in [-5.0f32, 0.0, 2.0, 5.0] {
            let strict = sim.iter().zip(&rel).filter(|(&s, &r)| r && s > t).count();
            let inclusive = sim.iter().zip(&rel).filter(|(&s, &r)| !r && s >= t).count();
            assert_eq!(
                masked_count_above::<f32, true, false>(&sim, &rel, t),
                strict
            );
            assert_eq!(
                masked_count_above::<f32, false, true>(&sim, &rel, t),
                inclusive
            );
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
