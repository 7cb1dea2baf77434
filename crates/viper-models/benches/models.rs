//! Forward and forward+backward throughput (images/s) of each profile at the training
//! protocol's batch sizes (12 = 4 anchors × a/p/n, 28 = VIPeR's 4 × (1 + 1 + 5)).
//!
//! `cargo bench -p viper-models` runs `quick` and `cpu`; set `VIPER_BENCH_PROFILES` to a
//! comma list of profile names or TOML paths for others (e.g. `paper`, which takes minutes
//! per step on 2 cores). Criterion reports "thrpt" in elements/s = images/s.

use candle_core::{DType, Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::time::Duration;
use viper_models::{AggregatorKind, Mode, Model, ModelProfile};

fn bench_models(c: &mut Criterion) {
    let names = std::env::var("VIPER_BENCH_PROFILES").unwrap_or_else(|_| "quick,cpu".into());
    for name in names.split(',').filter(|s| !s.is_empty()) {
        let p = ModelProfile::load(name).unwrap_or_else(|e| panic!("{e}"));
        let mut group = c.benchmark_group(format!("model/{}", p.name));
        group
            .sample_size(10)
            .warm_up_time(Duration::from_secs(1))
            .measurement_time(Duration::from_secs(5));
        for agg in [AggregatorKind::Gem, AggregatorKind::NetVlad] {
            let m = Model::new(&p, agg, 0, DType::F32, &Device::Cpu).expect("model");
            for batch in [12usize, 28] {
                let x = Tensor::rand(
                    0f32,
                    1f32,
                    (batch, 3, p.input_height, p.input_width),
                    &Device::Cpu,
                )
                .expect("input");
                group.throughput(Throughput::Elements(batch as u64));
                group.bench_with_input(
                    BenchmarkId::new(format!("{}/forward", agg.name()), batch),
                    &x,
                    |b, x| b.iter(|| m.forward(x, Mode::Eval).expect("forward")),
                );
                group.bench_with_input(
                    BenchmarkId::new(format!("{}/forward+backward", agg.name()), batch),
                    &x,
                    |b, x| {
                        b.iter(|| {
                            let g = m.forward(x, Mode::Train).expect("forward");
                            g.sqr()
                                .and_then(|s| s.sum_all())
                                .and_then(|l| l.backward())
                                .expect("backward")
                        })
                    },
                );
            }
        }
        group.finish();
    }
}

criterion_group!(benches, bench_models);
criterion_main!(benches);
