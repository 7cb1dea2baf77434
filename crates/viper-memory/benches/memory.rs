//! Cost of the memory's bookkeeping at the paper's sizes (500/400/100, 1000 slots): one
//! training step's insert (8 frames), one tuple draw (4 × 1 × 5), and a JSON checkpoint.
//! The relevance is Nordland's 1/(|Δ|+1), so the numbers are the memory's own overhead.
//!
//! `cargo bench -p viper-memory`

use criterion::{criterion_group, criterion_main, Criterion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use viper_memory::{Cuts, MultiStageBank, MultiStageConfig, ReplayMemory, TupleSpec};

type Frame = (usize, i64);

fn nordland(a: &Frame, b: &Frame) -> f32 {
    1.0 / ((a.1 - b.1).abs() as f32 + 1.0)
}

fn full_bank(rng: &mut ChaCha8Rng) -> MultiStageBank<Frame> {
    let mut bank =
        MultiStageBank::new(MultiStageConfig::default()).expect("default config is valid");
    for env in 0..2 {
        bank.begin_environment(rng);
        for start in (0..3000).step_by(8) {
            bank.insert_batch(
                (start..start + 8).map(|p| (env, p)).collect(),
                &nordland,
                rng,
            );
        }
    }
    assert_eq!(bank.len(), 1000);
    bank
}

fn bench(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut bank = full_bank(&mut rng);
    let mut next = 3000i64;
    c.bench_function("multi_stage insert 8 frames (1000 slots full)", |b| {
        b.iter(|| {
            bank.insert_batch(
                (next..next + 8).map(|p| (1, p)).collect(),
                &nordland,
                &mut rng,
            );
            next += 8;
        })
    });
    let spec = TupleSpec {
        negatives: 5,
        ..TupleSpec::default()
    };
    let cuts = Cuts {
        pos: 1.0 / 5.5,
        neg: 1.0 / 5.5,
    };
    c.bench_function("multi_stage sample 4x1x5 (1000 slots)", |b| {
        b.iter(|| {
            bank.sample(&spec, &cuts, &mut rng)
                .map(|t| t.anchors[0])
                .ok()
        })
    });
    let json = serde_json::to_string(&bank).expect("serialisable");
    println!("checkpoint of a full bank: {} bytes of JSON", json.len());
    c.bench_function("multi_stage snapshot to JSON (1000 slots)", |b| {
        b.iter(|| serde_json::to_string(&bank).map(|s| s.len()).ok())
    });
    c.bench_function("multi_stage restore from JSON (1000 slots)", |b| {
        b.iter(|| {
            serde_json::from_str::<MultiStageBank<Frame>>(&json)
                .map(|m| m.len())
                .ok()
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
