//! R@100P on a capped RobotCar-sized environment (N = 12 000, 144 M pairs) against the time to
//! read the similarity matrix once.
//!
//! `cargo bench -p viper-metrics` runs the criterion groups, then prints one summary line per
//! kernel in pairs/s and its ratio to the read-once baseline (goal: per-query R@100P within
//! 1.5× of reading the matrix once). Set `VIPER_BENCH_N` to change N.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use viper_metrics::{r100p_global, r100p_per_query, recall_at_k, SquareMatrix, DEFAULT_KS};

struct Problem {
    n: usize,
    sim: Vec<f32>,
    relevant: Vec<bool>,
}

impl Problem {
    /// Uniform cosines in [−1, 1]; frames within 3 indices of each other are relevant (a
    /// sequence-like ground truth, so a few relevant frames per query as in the real data).
    fn new(n: usize) -> Self {
        let mut sim = vec![0.0f32; n * n];
        sim.par_chunks_mut(n).enumerate().for_each(|(i, row)| {
            let mut rng = ChaCha8Rng::seed_from_u64(0x5eed ^ i as u64);
            row.iter_mut()
                .for_each(|v| *v = rng.random_range(-1.0f32..=1.0));
        });
        let relevant = (0..n * n).map(|k| (k / n).abs_diff(k % n) <= 3).collect();
        Self { n, sim, relevant }
    }

    fn views(&self) -> (SquareMatrix<'_, f32>, SquareMatrix<'_, bool>) {
        (
            SquareMatrix::new(&self.sim, self.n).expect("n×n"),
            SquareMatrix::new(&self.relevant, self.n).expect("n×n"),
        )
    }
}

/// Sum of every similarity, rows in parallel, 16 lanes so it vectorises like the metric
/// kernels: the cost of streaming the matrix from memory once.
fn read_once(sim: &[f32], n: usize) -> f32 {
    sim.par_chunks(n)
        .map(|row| {
            let (chunks, tail) = row.as_chunks::<16>();
            let mut acc = [0.0f32; 16];
            for c in chunks {
                for l in 0..16 {
                    acc[l] += c[l];
                }
            }
            acc.iter().sum::<f32>() + tail.iter().sum::<f32>()
        })
        .sum()
}

/// Reads the similarity matrix and the relevance mask once: the data the metric must touch.
fn read_once_with_mask(sim: &[f32], rel: &[bool], n: usize) -> f32 {
    sim.par_chunks(n)
        .zip(rel.par_chunks(n))
        .map(|(row, mask)| {
            let (chunks, tail) = row.as_chunks::<16>();
            let (mchunks, mtail) = mask.as_chunks::<16>();
            let mut acc = [0.0f32; 16];
            for (c, m) in chunks.iter().zip(mchunks) {
                for l in 0..16 {
                    acc[l] += if m[l] { c[l] } else { 0.0 };
                }
            }
            let tail: f32 = tail
                .iter()
                .zip(mtail)
                .filter(|(_, &m)| m)
                .map(|(v, _)| v)
                .sum();
            acc.iter().sum::<f32>() + tail
        })
        .sum()
}

/// Times each job `repeats` times, interleaved (job 0, 1, .., 0, 1, ..) so background load
/// hits all of them alike; returns (minimum, median) per job. The minimum is the robust
/// estimate on a shared machine.
fn interleaved_times(repeats: usize, jobs: &mut [&mut dyn FnMut()]) -> Vec<(Duration, Duration)> {
    for job in jobs.iter_mut() {
        job(); // warm up (page faults, caches)
    }
    let mut times = vec![Vec::with_capacity(repeats); jobs.len()];
    for _ in 0..repeats {
        for (job, t) in jobs.iter_mut().zip(&mut times) {
            let start = Instant::now();
            job();
            t.push(start.elapsed());
        }
    }
    times
        .into_iter()
        .map(|mut t| {
            t.sort();
            (t[0], t[t.len() / 2])
        })
        .collect()
}

fn criterion_groups(c: &mut Criterion, p: &Problem) {
    let (sim, rel) = p.views();
    let mut group = c.benchmark_group(format!("n{}", p.n));
    group.sample_size(10);
    group.throughput(Throughput::Elements((p.n * p.n) as u64));
    group.bench_function("read_once", |b| {
        b.iter(|| read_once(black_box(&p.sim), p.n))
    });
    group.bench_function("read_once_with_mask", |b| {
        b.iter(|| read_once_with_mask(black_box(&p.sim), &p.relevant, p.n))
    });
    group.bench_function("r100p_per_query", |b| {
        b.iter(|| r100p_per_query(black_box(sim), rel))
    });
    group.bench_function("r100p_global", |b| {
        b.iter(|| r100p_global(black_box(sim), rel))
    });
    group.bench_function("recall_at_1_5_10", |b| {
        b.iter(|| recall_at_k(black_box(sim), rel, &DEFAULT_KS))
    });
    group.finish();
}

fn summary(p: &Problem) {
    let (sim, rel) = p.views();
    let pairs = (p.n * p.n) as f64;
    let repeats = 11;
    let names = [
        "read_once",
        "read_once_with_mask",
        "r100p_per_query",
        "r100p_global",
        "recall_at_1_5_10",
    ];
    let times = interleaved_times(
        repeats,
        &mut [
            &mut || {
                black_box(read_once(&p.sim, p.n));
            },
            &mut || {
                black_box(read_once_with_mask(&p.sim, &p.relevant, p.n));
            },
            &mut || {
                black_box(r100p_per_query(sim, rel).ok());
            },
            &mut || {
                black_box(r100p_global(sim, rel).ok());
            },
            &mut || {
                black_box(recall_at_k(sim, rel, &DEFAULT_KS).ok());
            },
        ],
    );
    println!(
        "\nsummary: N = {}, {} rayon threads, {repeats} interleaved runs (min / median)",
        p.n,
        rayon::current_num_threads()
    );
    let base = times[0].0.as_secs_f64();
    for (name, (min, median)) in names.iter().zip(&times) {
        println!(
            "  {:<20} {:>7.1} / {:>7.1} ms  {:>6.3} Gpairs/s  {:>5.2}× read_once (min)",
            name,
            min.as_secs_f64() * 1e3,
            median.as_secs_f64() * 1e3,
            pairs / min.as_secs_f64() / 1e9,
            min.as_secs_f64() / base
        );
    }
}

fn main() {
    // `cargo test --benches` runs this binary without `--bench`: keep that run tiny.
    let benchmarking = std::env::args().any(|a| a == "--bench");
    let n = std::env::var("VIPER_BENCH_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if benchmarking { 12_000 } else { 64 });
    let problem = Problem::new(n);
    let mut criterion = Criterion::default().configure_from_args();
    criterion_groups(&mut criterion, &problem);
    criterion.final_summary();
    if benchmarking {
        summary(&problem);
    }
}
