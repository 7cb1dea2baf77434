//! The fast (no-sort) metrics against straightforward sorting reference implementations, on
//! random matrices with many ties and negative similarities.

use proptest::prelude::*;
use viper_metrics::{r100p_global, r100p_per_query, recall_at_k, SquareMatrix};

/// Sorts `(similarity, relevant)` entries best first; among equal similarities the irrelevant
/// entries come first (the documented pessimistic tie rule).
fn rank(entries: &mut [(f32, bool)]) {
    entries.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
}

/// Number of relevant entries before the first irrelevant one in a ranked list.
fn leading_run(ranked: &[(f32, bool)]) -> usize {
    ranked.iter().take_while(|e| e.1).count()
}

/// AirLoop's procedure: set the diagonal of S and G to 0, sort each row, walk down it.
fn reference_per_query(sim: &[f32], rel: &[bool], n: usize) -> f64 {
    let mut total = 0.0;
    for q in 0..n {
        let mut row: Vec<(f32, bool)> = (0..n)
            .map(|j| {
                if j == q {
                    (0.0, false)
                } else {
                    (sim[q * n + j], rel[q * n + j])
                }
            })
            .collect();
        let relevant = row.iter().filter(|e| e.1).count();
        rank(&mut row);
        if relevant > 0 {
            total += leading_run(&row) as f64 / relevant as f64;
        }
    }
    total / n as f64
}

/// Sort all off-diagonal pairs, sweep the threshold down to the first false positive.
fn reference_global(sim: &[f32], rel: &[bool], n: usize) -> f64 {
    let mut pairs: Vec<(f32, bool)> = (0..n)
        .flat_map(|q| (0..n).filter(move |&j| j != q).map(move |j| (q, j)))
        .map(|(q, j)| (sim[q * n + j], rel[q * n + j]))
        .collect();
    let relevant = pairs.iter().filter(|e| e.1).count();
    rank(&mut pairs);
    if relevant == 0 {
        0.0
    } else {
        leading_run(&pairs) as f64 / relevant as f64
    }
}

/// Sort each row (self left out), hit when a relevant frame is among the first k.
fn reference_recall(sim: &[f32], rel: &[bool], n: usize, k: usize) -> (f64, usize) {
    let mut hits = 0;
    let mut evaluated = 0;
    for q in 0..n {
        let mut row: Vec<(f32, bool)> = (0..n)
            .filter(|&j| j != q)
            .map(|j| (sim[q * n + j], rel[q * n + j]))
            .collect();
        if !row.iter().any(|e| e.1) {
            continue;
        }
        evaluated += 1;
        rank(&mut row);
        if row.iter().take(k).any(|e| e.1) {
            hits += 1;
        }
    }
    let recall = if evaluated == 0 {
        0.0
    } else {
        hits as f64 / evaluated as f64
    };
    (recall, evaluated)
}

/// A random N×N problem. Half the time similarities come from 9 levels in [−1, 1] (many
/// ties, including ties with the self entry at 0), otherwise continuous in [−1, 1]. N up to
/// 150 and relevance densities down to 0.5 % so the kernels' block paths (64 entries with or
/// without a relevant frame) are exercised as well as the short-row remainders.
fn problem() -> impl Strategy<Value = (usize, Vec<f32>, Vec<bool>)> {
    let density = prop_oneof![0.005f64..0.05, 0.05f64..0.95];
    (1usize..=150, any::<bool>(), density).prop_flat_map(|(n, coarse, density)| {
        let value = if coarse {
            (-4i8..=4).prop_map(|v| f32::from(v) / 4.0).boxed()
        } else {
            (-1.0f32..=1.0).boxed()
        };
        (
            Just(n),
            proptest::collection::vec(value, n * n),
            proptest::collection::vec(proptest::bool::weighted(density), n * n),
        )
    })
}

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

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn per_query_matches_sorting((n, sim, rel) in problem()) {
        let (s, r) = views(&sim, &rel, n);
        let fast = r100p_per_query(s, r).unwrap();
        let slow = reference_per_query(&sim, &rel, n);
        prop_assert!((fast - slow).abs() < 1e-12, "fast {fast} vs sorted {slow}");
        // Same values as f64 give the same answer.
        let sim64: Vec<f64> = sim.iter().map(|&v| f64::from(v)).collect();
        let fast64 = r100p_per_query(SquareMatrix::new(&sim64, n).unwrap(), r).unwrap();
        prop_assert_eq!(fast64, fast);
    }

    #[test]
    fn global_matches_sorting((n, sim, rel) in problem()) {
        let (s, r) = views(&sim, &rel, n);
        let fast = r100p_global(s, r).unwrap();
        let slow = reference_global(&sim, &rel, n);
        prop_assert!((fast - slow).abs() < 1e-12, "fast {fast} vs sorted {slow}");
    }

    #[test]
    fn recall_at_k_matches_sorting((n, sim, rel) in problem()) {
        let (s, r) = views(&sim, &rel, n);
        let ks = [1, 2, 5, 10];
        let fast = recall_at_k(s, r, &ks).unwrap();
        for (i, &k) in ks.iter().enumerate() {
            let (slow, evaluated) = reference_recall(&sim, &rel, n, k);
            prop_assert_eq!(fast.evaluated_queries, evaluated);
            prop_assert!((fast.recall[i] - slow).abs() < 1e-12, "k={} fast {} vs sorted {}",
                k, fast.recall[i], slow);
        }
    }

    /// Recall@k cannot decrease with k, and R@100P ≤ recall@1-style bounds hold per query:
    /// the per-query R@100P is in [0, 1].
    #[test]
    fn ranges_and_monotonicity((n, sim, rel) in problem()) {
        let (s, r) = views(&sim, &rel, n);
        let per_query = r100p_per_query(s, r).unwrap();
        let global = r100p_global(s, r).unwrap();
        prop_assert!((0.0..=1.0).contains(&per_query));
        prop_assert!((0.0..=1.0).contains(&global));
        let rec = recall_at_k(s, r, &[1, 3, 7, 40]).unwrap();
        prop_assert!(rec.recall.windows(2).all(|w| w[0] <= w[1]));
    }
}
