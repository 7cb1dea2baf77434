//! The machine's practical fp32 GEMM rate with the `gemm` crate (the one the kernels use), as a
//! yardstick for `cargo xtask bench-train`'s GFLOP/s: a 2048³ product, best of 5.
//!
//! `cargo run --release -p viper-kernels --example gemm_peak -- [threads]`

use std::time::Instant;

fn main() {
    let threads: usize = std::env::args()
        .nth(1)
        .map(|t| t.parse().expect("threads"))
        .unwrap_or(2);
    let n = 2048;
    let a: Vec<f32> = (0..n * n).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..n * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut c = vec![0.0f32; n * n];
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("rayon pool");
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        // SAFETY: a, b and c are n×n row-major matrices.
        unsafe {
            gemm::gemm(
                n,
                n,
                n,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                n as isize,
                b.as_ptr(),
                1,
                n as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                par,
            )
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    let flops = 2.0 * (n * n * n) as f64;
    println!(
        "gemm {n}x{n}x{n} f32, {threads} threads: {:.1} ms, {:.0} GFLOP/s (checksum {})",
        best * 1e3,
        flops / best / 1e9,
        c[n * n / 2 + 7]
    );
}
