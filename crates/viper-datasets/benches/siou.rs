//! sIoU throughput in probe projections per second (one projection = one source probe tested in one
//! destination frame). `cargo bench -p viper-datasets --bench siou`.
//!
//! Frames: 64 cameras at 240×320 looking at the plane x_NED = 10 m from a grid of positions and
//! yaws, so about half the probes pass the image test and hit the depth sampler.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use std::hint::black_box;
use std::sync::Arc;
use viper_datasets::siou::{overlap, CovisFrame, Intrinsics};
use viper_datasets::tartanair::pose_to_extrinsic;
use viper_datasets::{DatasetSpec, FrameGeometry, RelevanceRule};

fn plane_frame(y: f64, yaw_deg: f64) -> CovisFrame {
    let (h, w) = (240usize, 320usize);
    let k = Intrinsics {
        fx: 160.0,
        fy: 160.0,
        cx: 160.0,
        cy: 120.0,
    };
    let half = yaw_deg.to_radians() / 2.0;
    let pose = [0.0, y, 0.0, 0.0, 0.0, half.sin(), half.cos()];
    let (s, c) = yaw_deg.to_radians().sin_cos();
    let mut depth = vec![0.0f32; h * w];
    for v in 0..h {
        for u in 0..w {
            let xo = (u as f64 - 160.0) / 160.0;
            let forward = c - s * xo; // world-x component of the ray with unit z-depth
            depth[v * w + u] = if forward > 1e-6 {
                (10.0 / forward) as f32
            } else {
                1e4
            };
        }
    }
    CovisFrame::new(depth, h, w, pose_to_extrinsic(&pose), k)
}

fn bench(c: &mut Criterion) {
    let frames: Vec<CovisFrame> = (0..64)
        .map(|i| plane_frame((i % 8) as f64 * 0.5, (i / 8) as f64 * 5.0 - 20.0))
        .collect();
    let probes = frames[0].probe_count() as u64;

    let mut single = c.benchmark_group("siou_single_thread");
    single.throughput(Throughput::Elements(probes * 64));
    single.bench_function("one_source_vs_64", |b| {
        b.iter(|| {
            let mut acc = 0.0f32;
            for dst in &frames {
                acc += overlap(black_box(&frames[3]), dst).siou;
            }
            acc
        })
    });
    single.finish();

    let spec = DatasetSpec::builtin("tartanair").expect("embedded spec");
    let rule = RelevanceRule::from_spec(&spec);
    let world: Arc<str> = Arc::from("bench");
    let geometries: Vec<FrameGeometry> = frames
        .into_iter()
        .map(|f| FrameGeometry::Covisibility {
            world: world.clone(),
            frame: Arc::new(f),
        })
        .collect();
    let n = geometries.len() as u64;
    let mut matrix = c.benchmark_group("siou_matrix_rayon");
    matrix.throughput(Throughput::Elements(probes * n * n));
    matrix.bench_function("64x64", |b| {
        b.iter(|| rule.matrix(black_box(&geometries), &|_| {}))
    });
    matrix.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
