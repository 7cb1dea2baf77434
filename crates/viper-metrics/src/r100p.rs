//! Recall at 100 % precision: the per-query AirLoop/VIPeR definition and the global sweep.

use rayon::prelude::*;

use crate::kernel::{masked_count_above, masked_max_count, without_diagonal};
use crate::matrix::{same_side, Score, ShapeError, SquareMatrix};

/// Per-query recall at 100 % precision (AirLoop/VIPeR definition), averaged over all queries.
///
/// Every frame is a query against all frames of the same environment. For query `q`, rank all
/// frames by similarity; `k_q` is the length of the leading run of relevant frames,
/// `n_q` the number of relevant frames, `r_q = k_q / n_q` (`r_q = 0` when `n_q = 0`, and such
/// queries still count in the mean). The result is the mean of `r_q` over all `N` queries.
///
/// **Self-pairs** (AirLoop): the diagonal of `sim` and `relevant` is ignored; the query
/// itself stays in the ranking as an *irrelevant* entry with similarity 0. So relevant frames
/// whose similarity is ≤ 0 are never leading.
///
/// **Computed without sorting.** With `t_q` = the largest similarity over the irrelevant
/// entries (at least 0, the self entry), `k_q` = the number of relevant entries with
/// similarity **strictly greater** than `t_q`.
///
/// **Tie rule:** a relevant frame whose similarity equals `t_q` is *not* leading. A stable sort
/// would put the tied frames in arbitrary order; counting them as misses is the pessimistic,
/// order-independent choice, and it equals the sorted walk when ties are broken with
/// irrelevant frames first.
///
/// NaN similarities never count as leading and never raise `t_q` (callers that read user data
/// should reject NaN first).
///
/// Cost: two passes over each row (the second from cache), `O(N²)` time, `O(N)` extra memory,
/// rows in parallel with rayon. The result is deterministic (per-row values are summed in row
/// order).
///
/// ```
/// use viper_metrics::{r100p_per_query, SquareMatrix};
/// // 3 frames. Frame 0: frame 1 relevant (0.9) ahead of irrelevant frame 2 (0.5) → r = 1.
/// // Frame 1: frame 0 relevant (0.9), frame 2 irrelevant (0.2) → r = 1.
/// // Frame 2: nothing relevant → r = 0.        Mean = 2/3.
/// let sim = [1.0, 0.9, 0.5, 0.9, 1.0, 0.2, 0.5, 0.2, 1.0f32];
/// let rel = [true, true, false, true, true, false, false, false, true];
/// let r = r100p_per_query(
///     SquareMatrix::new(&sim, 3).unwrap(),
///     SquareMatrix::new(&rel, 3).unwrap(),
/// ).unwrap();
/// assert!((r - 2.0 / 3.0).abs() < 1e-12);
/// ```
pub fn r100p_per_query<S: Score>(
    sim: SquareMatrix<'_, S>,
    relevant: SquareMatrix<'_, bool>,
) -> Result<f64, ShapeError> {
    let n = same_side(&sim, &relevant)?;
    let per_query: Vec<f64> = (0..n)
        .into_par_iter()
        .map(|q| {
            let (leading, relevant_count) = leading_relevant(sim.row(q), relevant.row(q), q);
            if relevant_count == 0 {
                0.0
            } else {
                leading as f64 / relevant_count as f64
            }
        })
        .collect();
    Ok(per_query.iter().sum::<f64>() / n as f64)
}

/// `(k_q, n_q)` for query `q` given its similarity and relevance rows.
#[inline]
fn leading_relevant<S: Score>(sim: &[S], rel: &[bool], q: usize) -> (usize, usize) {
    let (sim_a, sim_b) = without_diagonal(sim, q);
    let (rel_a, rel_b) = without_diagonal(rel, q);
    // Pass 1: the self entry is an irrelevant frame with similarity 0, hence the start value.
    let (t, irrelevant_a) = masked_max_count::<S, false>(sim_a, rel_a, S::ZERO);
    let (t, irrelevant_b) = masked_max_count::<S, false>(sim_b, rel_b, t);
    let relevant_count = sim_a.len() + sim_b.len() - irrelevant_a - irrelevant_b;
    if relevant_count == 0 {
        return (0, 0);
    }
    // Pass 2: relevant frames strictly above the best irrelevant one lead the ranking.
    let leading = masked_count_above::<S, true, false>(sim_a, rel_a, t)
        + masked_count_above::<S, true, false>(sim_b, rel_b, t);
    (leading, relevant_count)
}

/// Global-sweep recall at 100 % precision: one similarity threshold for all pairs.
///
/// The candidates are all ordered pairs `(q, j)` with `q ≠ j` (self-pairs are left out
/// entirely; for symmetric matrices every unordered pair counts twice, which leaves the ratio
/// unchanged). Sorting them by similarity and sweeping a threshold down, precision stays 100 %
/// until the first false positive; with `θ*` = its similarity (the largest similarity over all
/// irrelevant pairs) the result is `#{relevant pairs with s > θ*} / #{relevant pairs}`.
///
/// **Tie rule:** relevant pairs with similarity equal to `θ*` are excluded (a threshold that
/// accepts them also accepts the false positive). With no irrelevant pair the result is 1
/// (every relevant pair is recalled); with no relevant pair it is 0, matching the per-query
/// convention for queries without relevant frames.
///
/// This is exactly the value of the sort-based sweep, computed without sorting: one pass for
/// `θ*` and one for the count, `O(N²)` time, `O(N)` extra memory, rows in parallel.
pub fn r100p_global<S: Score>(
    sim: SquareMatrix<'_, S>,
    relevant: SquareMatrix<'_, bool>,
) -> Result<f64, ShapeError> {
    let n = same_side(&sim, &relevant)?;
    let row_stats: Vec<(S, usize)> = (0..n)
        .into_par_iter()
        .map(|q| {
            let (sim_a, sim_b) = without_diagonal(sim.row(q), q);
            let (rel_a, rel_b) = without_diagonal(relevant.row(q), q);
            let (t, irrelevant_a) = masked_max_count::<S, false>(sim_a, rel_a, S::NEG_INFINITY);
            let (t, irrelevant_b) = masked_max_count::<S, false>(sim_b, rel_b, t);
            (t, (n - 1) - irrelevant_a - irrelevant_b)
        })
        .collect();
    let mut threshold = S::NEG_INFINITY;
    let mut relevant_total = 0usize;
    for &(t, count) in &row_stats {
        if t > threshold {
            threshold = t;
        }
        relevant_total += count;
    }
    if relevant_total == 0 {
        return Ok(0.0);
    }
    let recalled: usize = (0..n)
        .into_par_iter()
        .map(|q| {
            let (sim_a, sim_b) = without_diagonal(sim.row(q), q);
            let (rel_a, rel_b) = without_diagonal(relevant.row(q), q);
            masked_count_above::<S, true, false>(sim_a, rel_a, threshold)
                + masked_count_above::<S, true, false>(sim_b, rel_b, threshold)
        })
        .sum();
    Ok(recalled as f64 / relevant_total as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn views<'a>(
        sim: &'a [f32],
        rel: &'a [bool],
        n: usize,
    ) -> (SquareMatrix<'a, f32>, SquareMatrix<'a, bool>) {
        (
            SquareMatrix::new(sim, n).unwrap(),
            SquareMatrix::new(rel, n).unwrap(),
        )
    }

    #[test]
    fn ties_with_the_best_irrelevant_frame_are_not_leading() {
        // Query 0 sees: frame 1 relevant 0.8, frame 2 relevant 0.5, frame 3 irrelevant 0.5.
        // t_0 = 0.5; only frame 1 is strictly above → r_0 = 1/2.
        // Query 1: relevant 0 (0.8), irrelevant 2 and 3 (0.1, 0.1) → t = 0.1, r_1 = 1/1.
        // Query 2: relevant 0 (0.5), irrelevant 1, 3 (0.1, 0.5) → tie at 0.5 → r_2 = 0.
        // Query 3: no relevant frame → r_3 = 0.     Mean = (0.5 + 1 + 0 + 0) / 4 = 0.375.
        #[rustfmt::skip]
        let sim = [
            9.0, 0.8, 0.5, 0.5,
            0.8, 9.0, 0.1, 0.1,
            0.5, 0.1, 9.0, 0.5,
            0.5, 0.1, 0.5, 9.0,
        ];
        #[rustfmt::skip]
        let rel = [
            true,  true,  true,  false,
            true,  true,  false, false,
            true,  false, true,  false,
            false, false, false, true,
        ];
        let (s, r) = views(&sim, &rel, 4);
        assert_eq!(r100p_per_query(s, r).unwrap(), 0.375);
    }

    #[test]
    fn self_entry_at_zero_blocks_negative_relevant_frames() {
        // Query 0: frame 1 relevant at −0.2, frame 2 irrelevant at −0.5. The self entry
        // (irrelevant, similarity 0) ranks first, so k_0 = 0. Likewise query 1 (relevant
        // frame 0 at −0.2 < 0). Query 2 has no relevant frame. R@100P = 0.
        #[rustfmt::skip]
        let sim = [
            1.0, -0.2, -0.5,
            -0.2, 1.0, 0.0,
            -0.5, 0.0, 1.0,
        ];
        let rel = [true, true, false, true, true, false, false, false, true];
        let (s, r) = views(&sim, &rel, 3);
        assert_eq!(r100p_per_query(s, r).unwrap(), 0.0);
        // The global sweep leaves self-pairs out: θ* = max irrelevant off-diagonal = 0.0
        // (pairs (1,2) and (2,1)); relevant pairs (0,1), (1,0) at −0.2 are below → 0/2.
        assert_eq!(r100p_global(s, r).unwrap(), 0.0);
        // A relevant frame at exactly 0 ties with the self entry: not leading either.
        let sim = [1.0, 0.0, 0.0, 1.0];
        let (s, r) = views(&sim, &[false, true, true, false], 2);
        assert_eq!(r100p_per_query(s, r).unwrap(), 0.0);
    }

    #[test]
    fn diagonal_values_are_ignored() {
        // Same off-diagonal data, diagonal similarity and relevance changed: same result.
        let sim_a = [0.0, 0.9, 0.3, 0.9, 0.0, 0.3, 0.3, 0.3, 0.0];
        let sim_b = [5.0, 0.9, 0.3, 0.9, -5.0, 0.3, 0.3, 0.3, 0.7];
        let rel_a = [false, true, false, true, false, false, false, false, false];
        let rel_b = [true, true, false, true, true, false, false, false, true];
        // Queries 0 and 1: relevant 0.9 above irrelevant 0.3 → 1 each; query 2: 0. Mean 2/3.
        for (sim, rel) in [(&sim_a, &rel_a), (&sim_b, &rel_b), (&sim_a, &rel_b)] {
            let (s, r) = views(sim, rel, 3);
            assert!((r100p_per_query(s, r).unwrap() - 2.0 / 3.0).abs() < 1e-12);
            // Global: θ* = 0.3, relevant pairs (0,1), (1,0) at 0.9 → 2/2.
            assert_eq!(r100p_global(s, r).unwrap(), 1.0);
        }
    }

    #[test]
    fn global_threshold_is_shared_by_all_queries() {
        // Query 0: relevant 1 at 0.9, irrelevant 2 at 0.2. Query 1: relevant 0 at 0.9,
        // irrelevant 2 at 0.2. Query 2: relevant 3 at 0.6, irrelevant 0, 1 at 0.2 and 0.7.
        // Query 3: relevant 2 at 0.6, irrelevant 0, 1 at 0.1, 0.1.
        // Global θ* = 0.7 (pair (2,1)); relevant pairs above it: (0,1), (1,0) → 2 of 4 = 0.5.
        // Per-query: r = 1, 1, 0, 1 → 0.75.
        #[rustfmt::skip]
        let sim = [
            1.0, 0.9, 0.2, 0.1,
            0.9, 1.0, 0.2, 0.1,
            0.2, 0.7, 1.0, 0.6,
            0.1, 0.1, 0.6, 1.0,
        ];
        #[rustfmt::skip]
        let rel = [
            false, true,  false, false,
            true,  false, false, false,
            false, false, false, true,
            false, false, true,  false,
        ];
        let (s, r) = views(&sim, &rel, 4);
        assert_eq!(r100p_global(s, r).unwrap(), 0.5);
        assert_eq!(r100p_per_query(s, r).unwrap(), 0.75);
    }

    #[test]
    fn global_edge_cases() {
        // No irrelevant off-diagonal pair: everything recalled.
        let sim = [0.0, -0.3, -0.3, 0.0];
        let (s, r) = views(&sim, &[false, true, true, false], 2);
        assert_eq!(r100p_global(s, r).unwrap(), 1.0);
        // Per query, the self entry (0) still ranks above −0.3 → 0.
        assert_eq!(r100p_per_query(s, r).unwrap(), 0.0);
        // No relevant pair at all.
        let (s, r) = views(&sim, &[true, false, false, true], 2);
        assert_eq!(r100p_global(s, r).unwrap(), 0.0);
        assert_eq!(r100p_per_query(s, r).unwrap(), 0.0);
    }

    #[test]
    fn shape_errors() {
        let sim = [0.0f32; 4];
        let rel = [false; 9];
        let (s, r) = (
            SquareMatrix::new(&sim, 2).unwrap(),
            SquareMatrix::new(&rel, 3).unwrap(),
        );
        let mismatch = ShapeError::Mismatch {
            similarity: 2,
            relevance: 3,
        };
        assert_eq!(r100p_per_query(s, r), Err(mismatch.clone()));
        assert_eq!(r100p_global(s, r), Err(mismatch));
        let empty_s = SquareMatrix::<f32>::new(&[], 0).unwrap();
        let empty_r = SquareMatrix::<bool>::new(&[], 0).unwrap();
        assert_eq!(r100p_per_query(empty_s, empty_r), Err(ShapeError::Empty));
    }
}
