//! Random, hard and smart miners, the shape checks, and checkpoint round trips.

use viper_mining::{
    hardest_negative_at_rank, hardest_positive_at_rank, AnyMiner, HardMiner, Miner, MinerConfig,
    RandomMiner, ShapeError, Similarities, SmartConfig, SmartMiner,
};

#[test]
fn shapes_are_checked() {
    assert_eq!(
        Similarities::new(2, 1, 3, &[0.0; 2], &[0.0; 5]).unwrap_err(),
        ShapeError::Length {
            which: "sim_an",
            expected: 6,
            actual: 5
        }
    );
    assert_eq!(
        Similarities::new(2, 2, 1, &[0.0; 3], &[0.0; 2]).unwrap_err(),
        ShapeError::Length {
            which: "sim_ap",
            expected: 4,
            actual: 3
        }
    );
    assert!(matches!(
        Similarities::new(2, 0, 1, &[], &[0.0; 2]),
        Err(ShapeError::NoCandidates { .. })
    ));
    let err = Similarities::new(1, 1, 0, &[0.0], &[]).unwrap_err();
    assert!(err.to_string().contains("at least one"), "{err}");
}

#[test]
fn rank_helpers_order_by_hardness_with_ties_by_index() {
    let row = [0.3, 0.7, 0.7, -0.2];
    // descending: 0.7 (1), 0.7 (2), 0.3 (0), -0.2 (3)
    let negatives: Vec<usize> = (0..4).map(|r| hardest_negative_at_rank(&row, r)).collect();
    assert_eq!(negatives, vec![1, 2, 0, 3]);
    // ascending: -0.2 (3), 0.3 (0), 0.7 (1), 0.7 (2)
    let positives: Vec<usize> = (0..4).map(|r| hardest_positive_at_rank(&row, r)).collect();
    assert_eq!(positives, vec![3, 0, 1, 2]);
    assert_eq!(
        hardest_negative_at_rank(&row, 99),
        3,
        "rank clamped to the easiest"
    );
}

#[test]
fn hard_picks_highest_negative_and_lowest_positive() {
    // anchor 0: positives [0.9, 0.4, 0.6] → lowest is index 1; negatives [0.1, 0.5, 0.3, 0.2] → highest is 1
    // anchor 1: positives [0.2, 0.8, 0.1] → lowest is 2;        negatives [0.7, 0.0, 0.9, 0.9] → highest 2 (tie with 3, lower index)
    let sim_ap = [0.9, 0.4, 0.6, 0.2, 0.8, 0.1];
    let sim_an = [0.1, 0.5, 0.3, 0.2, 0.7, 0.0, 0.9, 0.9];
    let sims = Similarities::new(2, 3, 4, &sim_ap, &sim_an).unwrap();
    let chosen = HardMiner.select(&sims);
    assert_eq!(chosen.positive, vec![1, 2]);
    assert_eq!(chosen.negative, vec![1, 2]);
    assert_eq!(
        chosen.chosen_similarities(&sims),
        vec![(0.4, 0.5), (0.1, 0.9)]
    );
}

/// Chi-square statistic of `counts` against a uniform distribution.
fn chi_square_uniform(counts: &[usize]) -> f64 {
    let total: usize = counts.iter().sum();
    let expected = total as f64 / counts.len() as f64;
    counts
        .iter()
        .map(|&c| (c as f64 - expected).powi(2) / expected)
        .sum()
}

#[test]
fn random_is_uniform_and_deterministic_per_seed() {
    let (anchors, m, n) = (100, 3, 5);
    let sim_ap = vec![0.5; anchors * m];
    let sim_an = vec![0.5; anchors * n];
    let sims = Similarities::new(anchors, m, n, &sim_ap, &sim_an).unwrap();
    let mut miner = RandomMiner::new(11);
    let (mut pos_counts, mut neg_counts) = (vec![0usize; m], vec![0usize; n]);
    for _ in 0..200 {
        let chosen = miner.select(&sims);
        chosen.positive.iter().for_each(|&i| pos_counts[i] += 1);
        chosen.negative.iter().for_each(|&j| neg_counts[j] += 1);
    }
    // 20 000 draws each. Critical values of chi-square at p = 0.001: 13.816 for df = m−1 = 2,
    // 18.467 for df = n−1 = 4 (a correct sampler fails this with probability 0.1 % per seed;
    // the seed is fixed, so the test is deterministic).
    assert!(chi_square_uniform(&pos_counts) < 13.816, "{pos_counts:?}");
    assert!(chi_square_uniform(&neg_counts) < 18.467, "{neg_counts:?}");

    let run = |seed| {
        let mut miner = RandomMiner::new(seed);
        (0..5).map(|_| miner.select(&sims)).collect::<Vec<_>>()
    };
    assert_eq!(run(3), run(3), "same seed, same choices");
    assert_ne!(run(3), run(4), "different seeds differ");
}

fn uniform_sims<'a>(sim_ap: &'a [f32], sim_an: &'a [f32], negatives: usize) -> Similarities<'a> {
    Similarities::new(1, 1, negatives, sim_ap, sim_an).unwrap()
}

#[test]
fn smart_moves_toward_the_target_active_fraction() {
    // negatives [0.9, 0.7, 0.5, 0.3, 0.1]: rank r is index r
    let (sim_ap, sim_an) = ([0.95], [0.9, 0.7, 0.5, 0.3, 0.1]);
    let sims = uniform_sims(&sim_ap, &sim_an, 5);
    let mut miner = SmartMiner::new(SmartConfig::default()); // target 0.5, gain 2
    assert_eq!(
        miner.select(&sims).negative,
        vec![0],
        "starts at the hardest"
    );

    // all 4 triplets active: f = 1, h += 2·(1 − 0.5) = 1 per step → 1, 2, 3, 4, then clamped at 4
    for expected in [1, 2, 3, 4, 4] {
        miner.observe(&[0.2, 0.3, 0.1, 0.4]);
        assert_eq!(miner.select(&sims).negative, vec![expected]);
    }
    // f = 0.5 (two of four active): on target, h stays 4
    miner.observe(&[0.2, 0.0, 0.3, 0.0]);
    assert_eq!(miner.hardness(), 4.0);
    // f = 0.25: h += 2·(0.25 − 0.5) = −0.5 → 3.5, round → 4 (ties up); again → 3.0
    miner.observe(&[0.2, 0.0, 0.0, 0.0]);
    assert_eq!(miner.hardness(), 3.5);
    assert_eq!(miner.select(&sims).negative, vec![4]);
    miner.observe(&[0.2, 0.0, 0.0, 0.0]);
    assert_eq!(miner.select(&sims).negative, vec![3]);
    // none active: −1 per step → 2, 1, 0, then clamped at 0
    for expected in [2, 1, 0, 0] {
        miner.observe(&[0.0; 4]);
        assert_eq!(miner.select(&sims).negative, vec![expected]);
    }
    // NaN feedback is ignored
    miner.observe(&[f32::NAN, 1.0]);
    assert_eq!(miner.hardness(), 0.0);
}

#[test]
fn config_parses_and_builds() {
    let adaptive: MinerConfig =
        serde_json::from_str(r#"{"kind": "adaptive", "t_d": 0.08}"#).unwrap();
    assert_eq!(
        adaptive,
        MinerConfig::Adaptive(viper_mining::AdaptiveConfig {
            t_d: 0.08,
            t_e: 0.03
        })
    );
    let hard: MinerConfig = serde_json::from_str(r#"{"kind": "hard"}"#).unwrap();
    assert_eq!(hard.build().name(), "hard");
    let random: MinerConfig = serde_json::from_str(r#"{"kind": "random", "seed": 5}"#).unwrap();
    assert_eq!(random.build(), AnyMiner::Random(RandomMiner::new(5)));
    assert!(
        serde_json::from_str::<MinerConfig>(r#"{"kind": "adaptive", "td": 0.08}"#).is_err(),
        "typo rejected"
    );
    assert!(serde_json::from_str::<MinerConfig>(r#"{"kind": "hardest"}"#).is_err());
}

/// Runs `steps` select/observe steps with losses derived from the chosen similarities.
fn run_steps(miner: &mut AnyMiner, steps: usize, offset: usize) -> Vec<(Vec<usize>, Vec<usize>)> {
    (offset..offset + steps)
        .map(|k| {
            // similarities vary per step so every miner has something to react to
            let sim_ap: Vec<f32> = (0..8)
                .map(|i| ((i * 7 + k * 3) % 11) as f32 / 11.0)
                .collect();
            let sim_an: Vec<f32> = (0..20)
                .map(|i| ((i * 5 + k * 13) % 17) as f32 / 17.0)
                .collect();
            let sims = Similarities::new(4, 2, 5, &sim_ap, &sim_an).unwrap();
            let chosen = miner.select(&sims);
            let losses: Vec<f32> = chosen
                .chosen_similarities(&sims)
                .iter()
                .map(|(ap, an)| (an - ap + 0.3).max(0.0))
                .collect();
            miner.observe(&losses);
            (chosen.positive, chosen.negative)
        })
        .collect()
}

#[test]
fn restored_miners_continue_identically() {
    let configs = [
        MinerConfig::Random { seed: 9 },
        MinerConfig::Hard,
        MinerConfig::Adaptive(Default::default()),
        MinerConfig::Smart(Default::default()),
    ];
    for config in configs {
        let mut original = config.build();
        run_steps(&mut original, 7, 0);
        let snapshot = serde_json::to_string(&original).unwrap();
        let mut restored: AnyMiner = serde_json::from_str(&snapshot).unwrap();
        assert_eq!(restored, original);
        let expected = run_steps(&mut original, 20, 7);
        assert_eq!(
            run_steps(&mut restored, 20, 7),
            expected,
            "{}",
            original.name()
        );
    }
}
