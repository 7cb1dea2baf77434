//! Tuple sampling (masks, anchors, failure cases), the cut rules, and InCloud's pair memory.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use viper_memory::{
    BalancedPairConfig, BalancedPairMemory, CutRule, Cuts, NaiveQueue, NaiveQueueConfig,
    QuantileCuts, ReplayMemory, SampleError, TupleSpec,
};

type Frame = (usize, i64);

fn nordland(a: &Frame, b: &Frame) -> f32 {
    1.0 / ((a.1 - b.1).abs() as f32 + 1.0)
}

/// Nordland's training cuts: positive |Δ| ≤ 4 (1/(Δ+1) ≥ 1/5.5), negative |Δ| ≥ 5.
const NORDLAND: Cuts = Cuts {
    pos: 1.0 / 5.5,
    neg: 1.0 / 5.5,
};

fn queue_of(positions: impl IntoIterator<Item = i64>, capacity: usize) -> NaiveQueue<Frame> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut queue = NaiveQueue::new(NaiveQueueConfig { capacity });
    queue.insert_batch(
        positions.into_iter().map(|p| (0, p)).collect(),
        &nordland,
        &mut rng,
    );
    queue
}

#[test]
fn sampled_tuples_respect_the_masks() {
    let queue = queue_of(0..40, 40);
    let spec = TupleSpec {
        anchors: 4,
        positives: 2,
        negatives: 5,
        max_tries: 10,
        require_distinct_candidates: true,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut self_positive = 0;
    for _ in 0..300 {
        let batch = queue.sample(&spec, &NORDLAND, &mut rng).unwrap();
        assert_eq!(
            (
                batch.anchors.len(),
                batch.positives.len(),
                batch.negatives.len()
            ),
            (4, 8, 20)
        );
        assert_eq!(batch.slots().len(), 32);
        for (a, &anchor) in batch.anchors.iter().enumerate() {
            let anchor_pos = batch.item(anchor).1;
            for &p in batch.positives_of(a) {
                assert!(
                    (batch.item(p).1 - anchor_pos).abs() <= 4,
                    "positive within 4 frames"
                );
                self_positive += usize::from(p == anchor);
            }
            for &n in batch.negatives_of(a) {
                assert!(
                    (batch.item(n).1 - anchor_pos).abs() >= 5,
                    "negative at least 5 frames away"
                );
            }
        }
        assert_eq!(batch.items()[0], batch.item(batch.anchors[0]));
    }
    // each anchor has 5 to 9 positives, itself included, so it is its own positive sometimes
    assert!(self_positive > 0, "the anchor may be its own positive");
}

#[test]
fn anchors_are_uniform_over_occupied_slots() {
    // 10 occupied slots of 16, 20 000 anchors: chi-square against uniform, df = 9,
    // critical value at p = 0.001: 27.877
    let queue = queue_of(0..10, 16);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut counts = [0f64; 10];
    let everything = Cuts { pos: 0.0, neg: 1.0 };
    let spec = TupleSpec {
        anchors: 100,
        ..TupleSpec::default()
    };
    for _ in 0..200 {
        for &a in &queue.sample(&spec, &everything, &mut rng).unwrap().anchors {
            counts[a] += 1.0;
        }
    }
    let expected = 20_000.0 / 10.0;
    let chi: f64 = counts
        .iter()
        .map(|c| (c - expected).powi(2) / expected)
        .sum();
    assert!(chi < 27.877, "chi-square {chi:.2}: {counts:?}");
}

#[test]
fn no_valid_tuple_and_empty_are_typed_results() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let empty = NaiveQueue::<Frame>::new(NaiveQueueConfig::default());
    assert_eq!(
        empty
            .sample(&TupleSpec::default(), &NORDLAND, &mut rng)
            .unwrap_err(),
        SampleError::Empty
    );
    // 5 frames within 4 of each other: every frame is a positive of every other, none is a negative
    let close = queue_of(0..5, 10);
    let err = close
        .sample(&TupleSpec::default(), &NORDLAND, &mut rng)
        .unwrap_err();
    assert_eq!(err, SampleError::NoValidTuple { tries: 10 });
    assert!(err.to_string().contains("10 tries"));
    // non-finite cuts fail the try
    let far = queue_of((0..5).map(|p| p * 10), 10);
    let nan = |_: &[f32]| Cuts {
        pos: f32::NAN,
        neg: 0.5,
    };
    let spec = TupleSpec {
        max_tries: 3,
        ..TupleSpec::default()
    };
    assert_eq!(
        far.sample(&spec, &nan, &mut rng).unwrap_err(),
        SampleError::NoValidTuple { tries: 3 }
    );
}

#[test]
fn retries_until_every_anchor_is_valid() {
    // positions 0, 1 and 100: frame 100's only positive is itself, but 0 and 1 are its
    // negatives, so all anchors are valid; with positives requiring a *different* close
    // frame (a per-anchor rule) frame 100 never is, and tries are needed until no anchor is 100
    let queue = queue_of([0, 1, 100], 3);
    let not_alone = |row: &[f32]| {
        let close = row.iter().filter(|&&r| r >= 0.5).count();
        if close >= 2 {
            Cuts { pos: 0.5, neg: 0.1 }
        } else {
            Cuts {
                pos: f32::NAN,
                neg: 0.1,
            }
        }
    };
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let spec = TupleSpec {
        anchors: 2,
        max_tries: 50,
        ..TupleSpec::default()
    };
    let mut retried = false;
    for _ in 0..50 {
        let batch = queue.sample(&spec, &not_alone, &mut rng).unwrap();
        assert!(batch.anchors.iter().all(|&a| batch.item(a).1 != 100));
        retried |= batch.tries > 1;
    }
    assert!(
        retried,
        "P(first try valid) = (2/3)² = 4/9, so 50 samples retry at some point"
    );
}

#[test]
fn an_anchor_needs_as_many_distinct_candidates_as_the_tuple_draws() {
    // positions 0, 1, 2 and 20, 21: from frame 0 the negatives are 20 and 21 (two slots),
    // from 20 they are 0, 1, 2 (three). With n = 3 negatives, only anchors among 20, 21 are
    // valid, so the official rule never anchors at 0, 1 or 2; the relaxed rule does.
    let queue = queue_of([0, 1, 2, 20, 21], 5);
    let spec = TupleSpec {
        anchors: 1,
        positives: 1,
        negatives: 3,
        max_tries: 100,
        require_distinct_candidates: true,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..100 {
        let batch = queue.sample(&spec, &NORDLAND, &mut rng).unwrap();
        assert!(batch.item(batch.anchors[0]).1 >= 20);
        // the three negatives are drawn (with replacement) from the three frames 0, 1, 2
        assert!(batch.negatives.iter().all(|&n| batch.item(n).1 <= 2));
    }
    let relaxed = TupleSpec {
        require_distinct_candidates: false,
        ..spec
    };
    let low_anchors = (0..100)
        .filter(|_| {
            let batch = queue.sample(&relaxed, &NORDLAND, &mut rng).unwrap();
            batch.item(batch.anchors[0]).1 <= 2
        })
        .count();
    // P(anchor in {0, 1, 2}) = 3/5 per draw: 100 draws give 60 ± 5, never 0
    assert!(low_anchors > 30, "{low_anchors}");
    // an anchor with too few candidates everywhere: no valid try at all
    let tiny = queue_of([0, 1, 20], 3);
    assert_eq!(
        tiny.sample(&spec, &NORDLAND, &mut rng).unwrap_err(),
        SampleError::NoValidTuple { tries: 100 }
    );
}

#[test]
fn quantile_cuts_follow_airloop() {
    // positive values sorted: [0.2, 0.5, 0.9, 1.0] (0 and NaN left out)
    // q0.9: position 0.9·3 = 2.7 → 0.9 + 0.7·(1.0 − 0.9) = 0.97, clamped to 0.7
    // q0.1: position 0.3 → 0.2 + 0.3·(0.5 − 0.2) = 0.29
    let row = [0.0, 0.9, 0.2, f32::NAN, 1.0, 0.5];
    let cuts = QuantileCuts::default().cuts(&row);
    assert_eq!(cuts.pos, 0.7);
    assert!((cuts.neg - 0.29).abs() < 1e-6, "{}", cuts.neg);
    // low overlaps: q0.9 of [0.1, 0.2, 0.3] = 0.2 + 0.8·0.1 = 0.28 → clamped up to 0.4
    assert_eq!(QuantileCuts::default().cuts(&[0.1, 0.2, 0.3]).pos, 0.4);
    // mid: q0.9 of [0.1, 0.5, 0.6] = 0.5 + 0.8·0.1 = 0.58, inside [0.4, 0.7]
    assert!((QuantileCuts::default().cuts(&[0.1, 0.5, 0.6]).pos - 0.58).abs() < 1e-6);
    assert!(
        QuantileCuts::default().cuts(&[0.0, 0.0]).pos.is_nan(),
        "no overlap: the try fails"
    );
}

fn route(env: usize, n: i64) -> Vec<Frame> {
    (0..n).map(|p| (env, p)).collect()
}

fn close(a: &Frame, b: &Frame) -> bool {
    (a.1 - b.1).abs() <= 2
}

#[test]
fn balanced_pairs_stay_balanced_over_environments() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut memory = BalancedPairMemory::new(BalancedPairConfig::default());
    // K = 256, quota K/(t+1): 256, 128, 85, 64, 51. Replacements take from the most
    // represented earlier environment (ties: smallest label):
    //   env 1: 128 from env 0            → 128, 128
    //   env 2: 85 alternating 0, 1, …    → 85, 86, 85
    //   env 3: 1 from env 1, then 21 each → 64, 64, 64, 64
    //   env 4: 12 rounds of 4 + 3 more    → 51, 51, 51, 52, 51
    let expected: [&[usize]; 5] = [
        &[256],
        &[128, 128],
        &[85, 86, 85],
        &[64, 64, 64, 64],
        &[51, 51, 51, 52, 51],
    ];
    for (env, counts) in expected.iter().enumerate() {
        let frames = route(env, 700);
        let added = memory.add_environment(env, &frames, &close, &mut rng);
        assert_eq!(added, 256 / (env + 1));
        let got: Vec<usize> = memory
            .counts_per_environment()
            .into_iter()
            .map(|(_, n)| n)
            .collect();
        assert_eq!(&got, counts, "after environment {env}");
        assert_eq!(memory.len(), 256);
        // no double dipping: the pairs of this environment use distinct frames
        let mut used: Vec<i64> = memory
            .pairs()
            .iter()
            .filter(|p| p.environment == env)
            .flat_map(|p| [p.anchor.1, p.positive.1])
            .collect();
        let total = used.len();
        used.sort_unstable();
        used.dedup();
        assert_eq!(used.len(), total, "a frame is used once per environment");
        assert!(memory
            .pairs()
            .iter()
            .all(|p| close(&p.anchor, &p.positive) && p.anchor != p.positive));
    }
    assert_eq!(memory.sample(10, &mut rng).len(), 10);
}

#[test]
fn balanced_pairs_take_what_the_frames_allow() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut memory = BalancedPairMemory::new(BalancedPairConfig { capacity: 8 });
    // 5 mutually close frames: at most 2 disjoint pairs
    assert_eq!(memory.add_environment(0, &route(0, 5), &close, &mut rng), 2);
    // frames 30 apart: no positives at all
    let far: Vec<Frame> = (0..10).map(|p| (1, p * 30)).collect();
    assert_eq!(memory.add_environment(1, &far, &close, &mut rng), 0);
    assert_eq!(memory.counts_per_environment(), vec![(0, 2)]);
    assert!(
        BalancedPairMemory::<Frame>::new(BalancedPairConfig::default())
            .sample(3, &mut rng)
            .is_empty()
    );
    let json = serde_json::to_string(&memory).unwrap();
    assert_eq!(
        serde_json::from_str::<BalancedPairMemory<Frame>>(&json).unwrap(),
        memory
    );
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig { cases: 32, ..Default::default() })]

    /// With enough frames per environment, the memory is full after the first environment
    /// and every environment holds ⌊K/(t+1)⌋ or that + 1 pairs: the old environments share
    /// K − q pairs within one of each other, and K − (t+1)·q ≤ t. A greedy disjoint
    /// matching on 4K + 8 frames in a line (positives |Δ| ≤ 2) has at least K + 2 pairs.
    #[test]
    fn pair_memory_stays_full_and_balanced(capacity in 1usize..64, environments in 1usize..7, seed in 0u64..1000) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut memory = BalancedPairMemory::new(BalancedPairConfig { capacity });
        for env in 0..environments {
            let quota = capacity / (env + 1);
            let added = memory.add_environment(env, &route(env, 4 * capacity as i64 + 8), &close, &mut rng);
            proptest::prop_assert_eq!(added, quota);
            proptest::prop_assert_eq!(memory.len(), capacity);
            let counts: Vec<usize> = memory.counts_per_environment().into_iter().map(|(_, n)| n).collect();
            let (min, max) = (*counts.iter().min().unwrap(), *counts.iter().max().unwrap());
            proptest::prop_assert!(max - min <= 1 || quota == 0, "{:?}", counts);
        }
    }
}
