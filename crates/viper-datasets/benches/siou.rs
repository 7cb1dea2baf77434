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

/// CPU time of the calling thread, from `/proc/thread-self/schedstat` (ns on CPU), if available.
fn thread_cpu_seconds() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    Some(text.split_whitespace().next()?.parse::<f64>().ok()? * 1e-9)
}

/// CPU time of the whole process (all threads), from `/proc/self/stat` (clock ticks of 10 ms).
fn process_cpu_seconds() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/self/stat").ok()?;
    let after = text.rsplit_once(')')?.1;
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// On a shared machine wall time mostly measures the neighbours; projections per CPU-second of
/// this process is the number that compares across runs. Printed once before criterion's groups.
fn cpu_time_report(frames: &[CovisFrame], rule: &RelevanceRule, geometries: &[FrameGeometry]) {
    let probes = frames[0].probe_count() as f64;
    let (Some(t0), Some(p0)) = (thread_cpu_seconds(), process_cpu_seconds()) else {
        return;
    };
    // Best of 40 windows of all frames against one destination: neighbours only ever slow a window.
    let mut best = 0.0f64;
    for window in 0..40 {
        let start = thread_cpu_seconds().unwrap_or(t0);
        let mut pairs = 0usize;
        for _ in 0..20 {
            for src in frames {
                black_box(overlap(src, black_box(&frames[window % frames.len()])));
            }
            pairs += frames.len();
        }
        let spent = thread_cpu_seconds().unwrap_or(start) - start;
        if spent > 0.0 {
            best = best.max(pairs as f64 * probes / spent);
        }
    }
    let p1 = process_cpu_seconds().unwrap_or(p0);
    let mut matrices = 0usize;
    let wall = std::time::Instant::now();
    while wall.elapsed().as_secs_f64() < 3.0 {
        black_box(rule.matrix(black_box(geometries), &|_| {}));
        matrices += 1;
    }
    let wall_s = wall.elapsed().as_secs_f64();
    let multi = process_cpu_seconds().unwrap_or(p1) - p1;
    let n = geometries.len() as f64;
    let projections = matrices as f64 * n * n * probes;
    println!(
        "sIoU CPU-time throughput: single thread {best:.3e} projections per CPU-second (best \
         window); rayon matrix ({} threads) {:.3e} per CPU-second, {:.3e} per wall-second",
        rayon::current_num_threads(),
        projections / multi,
        projections / wall_s,
    );
}

fn bench(c: &mut Criterion) {
    let frames: Vec<CovisFrame> = (0..64)
        .map(|i| plane_frame((i % 8) as f64 * 0.5, (i / 8) as f64 * 5.0 - 20.0))
        .collect();
    let probes = frames[0].probe_count() as u64;

    let mut single = c.benchmark_group("siou_single_thread");
    single.throughput(Throughput::Elements(probes * 64));
    single.bench_function("64_sources_vs_one", |b| {
        b.iter(|| {
            let mut acc = 0.0f32;
            for src in &frames {
                acc += overlap(src, black_box(&frames[3])).siou;
            }
            acc
        })
    });
    single.finish();

    let spec = DatasetSpec::builtin("tartanair").expect("embedded spec");
    let rule = RelevanceRule::from_spec(&spec);
    let world: Arc<str> = Arc::from("bench");
    let geometries: Vec<FrameGeometry> = frames
        .iter()
        .map(|f| FrameGeometry::Covisibility {
            world: world.clone(),
            frame: Arc::new(f.clone()),
        })
        .collect();
    cpu_time_report(&frames, &rule, &geometries);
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
