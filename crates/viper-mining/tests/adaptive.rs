//! The adaptive controller driven by hand-written loss sequences.
//!
//! Losses are multiples of 1/64 so every difference is exact in f32; with the default
//! thresholds (t_d = 0.05, t_e = 0.03): +4/64 = 0.0625 moves easier, +3/64 = 0.046875 holds,
//! −2/64 = −0.03125 moves harder, −1/64 = −0.015625 holds.

use viper_mining::{AdaptiveConfig, AdaptiveMiner, Miner, Similarities};

const STEP: f32 = 1.0 / 64.0;

/// Every anchor's negatives are [0.1, 0.9, 0.5, 0.7, 0.3]: in descending order the indices
/// are 1, 3, 2, 4, 0, so negative rank r is index NEG_BY_RANK[r].
const NEG_ROW: [f32; 5] = [0.1, 0.9, 0.5, 0.7, 0.3];
const NEG_BY_RANK: [usize; 5] = [1, 3, 2, 4, 0];

fn select_negative(miner: &mut AdaptiveMiner) -> Vec<usize> {
    let sim_ap = [0.8, 0.6];
    let sim_an: Vec<f32> = NEG_ROW.iter().chain(NEG_ROW.iter()).copied().collect();
    let sims = Similarities::new(2, 1, 5, &sim_ap, &sim_an).unwrap();
    let chosen = miner.select(&sims);
    assert_eq!(
        chosen.positive,
        vec![0, 0],
        "one positive: nothing to choose"
    );
    chosen.negative
}

/// Drives the miner: before each step select, then observe `loss` (as a batch of two
/// triplets whose mean is `loss`), and check the negative chosen at that step.
fn drive(miner: &mut AdaptiveMiner, steps: &[(f32, usize)]) {
    for (k, &(loss, rank_used_at_step)) in steps.iter().enumerate() {
        let chosen = select_negative(miner);
        let expected = NEG_BY_RANK[rank_used_at_step];
        assert_eq!(
            chosen,
            vec![expected, expected],
            "step {k}: rank {rank_used_at_step} shared by all anchors"
        );
        miner.observe(&[loss - STEP, loss + STEP]);
    }
}

#[test]
fn every_rank_move_of_a_hand_written_sequence() {
    let mut miner = AdaptiveMiner::new(AdaptiveConfig::default());
    // (L_k, rank used when selecting step k, i.e. the rank before observing L_k)
    let base = 64.0 * STEP; // 1.0
    let steps = [
        (base, 0),               // first step: only records L_0 (rank stays 0)
        (base + 4.0 * STEP, 0),  // ΔL = +0.0625 > 0.05 → easier: 0 → 1
        (base + 7.0 * STEP, 1),  // ΔL = +0.046875 ≤ 0.05 → hold at 1
        (base + 5.0 * STEP, 1),  // ΔL = −0.03125, −ΔL > 0.03 → harder: 1 → 0
        (base + 4.0 * STEP, 0),  // ΔL = −0.015625 → hold at 0
        (base, 0),               // ΔL = −0.0625 → harder, clamped at 0
        (base + 4.0 * STEP, 0),  // +0.0625 → 1
        (base + 8.0 * STEP, 1),  // +0.0625 → 2
        (base + 12.0 * STEP, 2), // +0.0625 → 3
        (base + 16.0 * STEP, 3), // +0.0625 → 4
        (base + 20.0 * STEP, 4), // +0.0625 → clamped at n−1 = 4
        (base + 14.0 * STEP, 4), // −0.09375 → 3
        (base + 14.0 * STEP, 3), // 0 → hold at 3
    ];
    drive(&mut miner, &steps);
    assert_eq!(miner.negative_rank(), 3);
    assert_eq!(miner.positive_rank(), 0);
    assert_eq!(miner.previous_loss(), Some(base + 14.0 * STEP));
}

#[test]
fn first_step_is_skipped_whatever_the_loss() {
    let mut miner = AdaptiveMiner::new(AdaptiveConfig::default());
    select_negative(&mut miner);
    miner.observe(&[100.0]);
    assert_eq!(miner.negative_rank(), 0, "no previous loss: no move");
    assert_eq!(miner.previous_loss(), Some(100.0));
    select_negative(&mut miner);
    miner.observe(&[101.0]); // ΔL = +1 > 0.05
    assert_eq!(miner.negative_rank(), 1);
}

#[test]
fn previous_loss_is_updated_on_steps_that_hold() {
    let mut miner = AdaptiveMiner::new(AdaptiveConfig::default());
    // 1, 1 + 3/64, 1 + 6/64: each step +0.046875 holds. Compared with L_0 the last one would
    // be +0.09375 and move, so a move here would mean L_{k−1} was not updated.
    drive(
        &mut miner,
        &[(1.0, 0), (1.0 + 3.0 * STEP, 0), (1.0 + 6.0 * STEP, 0)],
    );
    assert_eq!(miner.negative_rank(), 0);
}

#[test]
fn thresholds_are_strict_and_configurable() {
    // Nordland's official t_d = 0.08: +0.0625 holds there, +0.09375 moves
    let mut nordland = AdaptiveMiner::new(AdaptiveConfig::official_nordland());
    drive(
        &mut nordland,
        &[(1.0, 0), (1.0 + 4.0 * STEP, 0), (1.0 + 10.0 * STEP, 0)],
    );
    assert_eq!(nordland.negative_rank(), 1);

    // t_d = 4/64 exactly: ΔL = 4/64 is not > t_d
    let config = AdaptiveConfig {
        t_d: 4.0 * STEP,
        t_e: 2.0 * STEP,
    };
    let mut strict = AdaptiveMiner::new(config);
    drive(&mut strict, &[(1.0, 0), (1.0 + 4.0 * STEP, 0)]);
    assert_eq!(strict.negative_rank(), 0, "ΔL == t_d holds");
    drive(&mut strict, &[(1.0 + 9.0 * STEP, 0)]);
    assert_eq!(strict.negative_rank(), 1);
    drive(&mut strict, &[(1.0 + 7.0 * STEP, 1)]);
    assert_eq!(strict.negative_rank(), 1, "−ΔL == t_e holds");
}

#[test]
fn both_ranks_move_when_there_are_several_positives() {
    let mut miner = AdaptiveMiner::new(AdaptiveConfig::default());
    // one anchor, m = 3 positives [0.5, 0.2, 0.8] → ascending indices 1, 0, 2
    // n = 5 negatives NEG_ROW → descending indices 1, 3, 2, 4, 0
    let pos_by_rank = [1, 0, 2];
    let sim_ap = [0.5, 0.2, 0.8];
    let sims = Similarities::new(1, 3, 5, &sim_ap, &NEG_ROW).unwrap();
    // (loss, expected (i, j) used at this step)
    let steps = [
        (1.0, (0, 0)),
        (1.0 + 4.0 * STEP, (0, 0)),  // easier → (1, 1)
        (1.0 + 8.0 * STEP, (1, 1)),  // easier → (2, 2)
        (1.0 + 12.0 * STEP, (2, 2)), // easier → i clamped at m−1 = 2, j → 3
        (1.0 + 16.0 * STEP, (2, 3)), // easier → (2, 4)
        (1.0 + 20.0 * STEP, (2, 4)), // easier → both clamped (2, 4)
        (1.0 + 16.0 * STEP, (2, 4)), // harder → (1, 3)
        (1.0 + 12.0 * STEP, (1, 3)), // harder → (0, 2)
        (1.0 + 8.0 * STEP, (0, 2)),  // harder → i clamped at 0, j → 1
        (1.0 + 8.0 * STEP, (0, 1)),  // hold
    ];
    for (k, &(loss, (i, j))) in steps.iter().enumerate() {
        let chosen = miner.select(&sims);
        assert_eq!(
            chosen.positive,
            vec![pos_by_rank[i]],
            "step {k}: positive rank {i}"
        );
        assert_eq!(
            chosen.negative,
            vec![NEG_BY_RANK[j]],
            "step {k}: negative rank {j}"
        );
        miner.observe(&[loss]);
    }
    assert_eq!((miner.positive_rank(), miner.negative_rank()), (0, 1));
}

#[test]
fn empty_and_non_finite_feedback_is_ignored() {
    let mut miner = AdaptiveMiner::new(AdaptiveConfig::default());
    drive(&mut miner, &[(1.0, 0)]);
    miner.observe(&[]);
    miner.observe(&[f32::NAN, 1.0]);
    miner.observe(&[f32::INFINITY]);
    assert_eq!(miner.previous_loss(), Some(1.0));
    drive(&mut miner, &[(1.0 + 4.0 * STEP, 0)]);
    assert_eq!(
        miner.negative_rank(),
        1,
        "the controller still works after bad feedback"
    );
}

#[test]
fn ranks_are_clamped_when_fewer_negatives_arrive() {
    let mut miner = AdaptiveMiner::new(AdaptiveConfig::default());
    drive(&mut miner, &[(1.0, 0), (2.0, 0), (3.0, 1), (4.0, 2)]);
    assert_eq!(miner.negative_rank(), 3);
    // now only 2 negatives per anchor: [0.2, 0.6] → rank 1 (clamped from 3) is index 0
    let sims = Similarities::new(1, 1, 2, &[0.9], &[0.2, 0.6]).unwrap();
    assert_eq!(miner.select(&sims).negative, vec![0]);
    assert_eq!(miner.negative_rank(), 1);
}
