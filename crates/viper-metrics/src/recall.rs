//! Recall@k for within-environment self-retrieval.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::kernel::{masked_count_above, masked_max_count, without_diagonal};
use crate::matrix::{same_side, Score, ShapeError, SquareMatrix};

/// The cut-offs reported by default: recall@1, @5, @10.
pub const DEFAULT_KS: [usize; 3] = [1, 5, 10];

/// Recall@k for several `k` at once (see [`recall_at_k`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecallAtK {
    /// The cut-offs, in the order requested.
    pub ks: Vec<usize>,
    /// `recall[i]` = recall@`ks[i]`, in `[0, 1]`.
    pub recall: Vec<f64>,
    /// Queries that have at least one relevant frame: the denominator of every recall.
    pub evaluated_queries: usize,
}

impl RecallAtK {
    /// Recall at cut-off `k`, if `k` was requested.
    pub fn get(&self, k: usize) -> Option<f64> {
        self.ks.iter().position(|&x| x == k).map(|i| self.recall[i])
    }
}

/// Recall@k: the fraction of queries with at least one relevant frame among their `k` most
/// similar frames.
///
/// Every frame is a query against all *other* frames of the environment (the query itself is
/// not in the database, so the diagonal of both matrices is ignored).
///
/// - **Rank with ties:** the best relevant frame of query `q` (highest similarity `m_q`) has
///   rank `1 + #{irrelevant j ≠ q : s_qj ≥ m_q}`; an irrelevant frame tied with it is ranked
///   first (pessimistic, independent of any sort order, the same rule as
///   [`r100p_per_query`](crate::r100p_per_query)). Query `q` is a hit at `k` when that rank is
///   `≤ k`. Relevant frames never push each other out, so there is no need to sort.
/// - **Queries without a relevant frame are excluded** from the denominator
///   ([`RecallAtK::evaluated_queries`]): such a query can never be a hit whatever the
///   descriptors, so counting it would mix ground-truth coverage into a retrieval score. This
///   is the usual place-recognition convention (recall@k is measured over queries that have a
///   ground-truth match). Note the contrast with R@100P, where AirLoop counts them as 0.
/// - With no evaluated query every recall is 0. `k = 0` gives 0.
///
/// `O(N²)` time (two passes per row), `O(N)` extra memory, rows in parallel.
pub fn recall_at_k<S: Score>(
    sim: SquareMatrix<'_, S>,
    relevant: SquareMatrix<'_, bool>,
    ks: &[usize],
) -> Result<RecallAtK, ShapeError> {
    let n = same_side(&sim, &relevant)?;
    // For each query with a relevant frame: how many irrelevant frames rank before the best
    // relevant one.
    let ahead: Vec<Option<usize>> = (0..n)
        .into_par_iter()
        .map(|q| {
            let (sim_a, sim_b) = without_diagonal(sim.row(q), q);
            let (rel_a, rel_b) = without_diagonal(relevant.row(q), q);
            let (best, relevant_a) = masked_max_count::<S, true>(sim_a, rel_a, S::NEG_INFINITY);
            let (best, relevant_b) = masked_max_count::<S, true>(sim_b, rel_b, best);
            if relevant_a + relevant_b == 0 {
                return None;
            }
            Some(
                masked_count_above::<S, false, true>(sim_a, rel_a, best)
                    + masked_count_above::<S, false, true>(sim_b, rel_b, best),
            )
        })
        .collect();
    let evaluated_queries = ahead.iter().flatten().count();
    let recall = ks
        .iter()
        .map(|&k| {
            if evaluated_queries == 0 {
                return 0.0;
            }
            let hits = ahead.iter().flatten().filter(|&&before| before < k).count();
            hits as f64 / evaluated_queries as f64
        })
        .collect();
    Ok(RecallAtK {
        ks: ks.to_vec(),
        recall,
        evaluated_queries,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_ranks() {
        // 4 frames; the diagonal (9.0, relevant) must be ignored.
        // Query 0: relevant {1: 0.4}, irrelevant {2: 0.9, 3: 0.4} → 2 ahead (0.4 tie counts)
        //          → best relevant at rank 3.
        // Query 1: relevant {0: 0.4, 3: 0.8}, irrelevant {2: 0.1} → 0 ahead → rank 1.
        // Query 2: no relevant frame → excluded.
        // Query 3: relevant {1: 0.8}, irrelevant {0: 0.4, 2: 0.9} → 1 ahead → rank 2.
        // Evaluated queries: 3. R@1 = 1/3 (q1), R@2 = 2/3 (q1, q3), R@3 = R@5 = 3/3, R@0 = 0.
        #[rustfmt::skip]
        let sim = [
            9.0, 0.4, 0.9, 0.4,
            0.4, 9.0, 0.1, 0.8,
            0.9, 0.1, 9.0, 0.9,
            0.4, 0.8, 0.9, 9.0f32,
        ];
        #[rustfmt::skip]
        let rel = [
            true,  true,  false, false,
            true,  true,  false, true,
            false, false, true,  false,
            false, true,  false, true,
        ];
        let got = recall_at_k(
            SquareMatrix::new(&sim, 4).unwrap(),
            SquareMatrix::new(&rel, 4).unwrap(),
            &[1, 2, 3, 5, 0],
        )
        .unwrap();
        assert_eq!(got.evaluated_queries, 3);
        assert_eq!(got.recall, vec![1.0 / 3.0, 2.0 / 3.0, 1.0, 1.0, 0.0]);
        assert_eq!(got.get(2), Some(2.0 / 3.0));
        assert_eq!(got.get(10), None);
    }

    #[test]
    fn no_relevant_frame_anywhere_gives_zero() {
        let sim = [1.0, 0.5, 0.5, 1.0f64];
        let rel = [true, false, false, true];
        let got = recall_at_k(
            SquareMatrix::new(&sim, 2).unwrap(),
            SquareMatrix::new(&rel, 2).unwrap(),
            &DEFAULT_KS,
        )
        .unwrap();
        assert_eq!(got.evaluated_queries, 0);
        assert_eq!(got.recall, vec![0.0; 3]);
    }
}
