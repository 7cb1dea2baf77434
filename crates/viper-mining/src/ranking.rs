//! Hardness order of an anchor's candidates.

/// Index of the negative at hardness `rank` in `row` (similarities of one anchor to its
/// negatives): rank 0 is the highest similarity. Ties keep the lower index first; NaN sorts
/// as the most similar (`f32::total_cmp`). `rank` is clamped to `row.len() - 1`.
///
/// # Panics
/// If `row` is empty ([`crate::Similarities`] never is).
pub fn hardest_negative_at_rank(row: &[f32], rank: usize) -> usize {
    nth_in_order(row, rank, |a, b| b.total_cmp(a))
}

/// Index of the positive at hardness `rank` in `row` (similarities of one anchor to its
/// positives): rank 0 is the lowest similarity. Ties keep the lower index first. `rank` is
/// clamped to `row.len() - 1`.
///
/// # Panics
/// If `row` is empty ([`crate::Similarities`] never is).
pub fn hardest_positive_at_rank(row: &[f32], rank: usize) -> usize {
    nth_in_order(row, rank, |a, b| a.total_cmp(b))
}

fn nth_in_order(
    row: &[f32],
    rank: usize,
    order: impl Fn(&f32, &f32) -> std::cmp::Ordering,
) -> usize {
    assert!(!row.is_empty(), "no candidates to rank");
    let mut indices: Vec<usize> = (0..row.len()).collect();
    // stable sort: equal similarities keep their original order
    indices.sort_by(|&i, &j| order(&row[i], &row[j]));
    indices[rank.min(row.len() - 1)]
}
