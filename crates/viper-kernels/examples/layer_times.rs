//! Per-layer time of the three convolution passes (forward with bias+ReLU, input gradient,
//! weight gradient) for the VGG-19 layers of `cargo xtask bench-train`'s reference case.
//!
//! `cargo run --release -p viper-kernels --example layer_times -- [batch] [height] [width]
//! [threads] [block widths]`, e.g. `-- 28 64 80 2 8,16,32,64,64` for the `cpu` model profile
//! (default: VGG-19's 64,128,256,512,512).

use std::time::Instant;
use viper_kernels::raw::{conv_forward, conv_grad_input, conv_grad_weight, ConvGeom};

/// Convolutions per VGG-19 block; a 2×2 max-pool follows each block but the last.
const VGG19_BLOCKS: [usize; 5] = [2, 2, 4, 4, 4];

fn best_of<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let raw: Vec<String> = std::env::args().skip(1).collect();
    let widths: Vec<usize> = raw
        .get(4)
        .map(|w| {
            w.split(',')
                .map(|c| c.parse().expect("block widths: 64,128,..."))
                .collect()
        })
        .unwrap_or_else(|| vec![64, 128, 256, 512, 512]);
    assert_eq!(widths.len(), 5, "five block widths");
    let args: Vec<usize> = raw
        .iter()
        .take(4)
        .map(|a| {
            a.parse()
                .expect("numeric arguments: batch height width threads")
        })
        .collect();
    // 0 marks a max-pool
    let layers: Vec<usize> = VGG19_BLOCKS
        .iter()
        .zip(&widths)
        .enumerate()
        .flat_map(|(i, (&n, &c))| {
            let pool = (i + 1 < VGG19_BLOCKS.len()).then_some(0);
            std::iter::repeat_n(c, n).chain(pool)
        })
        .collect();
    let arg = |i: usize, d: usize| args.get(i).copied().unwrap_or(d);
    let (batch, mut h, mut w, threads) = (arg(0, 8), arg(1, 120), arg(2, 160), arg(3, 2));
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("rayon pool");
    println!("batch {batch}, {threads} threads; best of 3; GFLOP/s at 2 FLOP per multiply-add");
    println!(
        "{:<16} {:>9} {:>9} {:>9} {:>7} {:>7} {:>7}",
        "layer", "fwd ms", "dx ms", "dw ms", "fwd GF", "dx GF", "dw GF"
    );
    let mut c_in = 3;
    let mut totals = [0.0f64; 3];
    for &c_out in &layers {
        if c_out == 0 {
            (h, w) = (h / 2, w / 2);
            continue;
        }
        let g = ConvGeom::new(&[batch, c_in, h, w], &[c_out, c_in, 3, 3], 1, 1).unwrap();
        let x: Vec<f32> = (0..batch * c_in * h * w)
            .map(|i| ((i * 7919) % 1000) as f32 * 1e-3)
            .collect();
        let wt: Vec<f32> = (0..c_out * c_in * 9)
            .map(|i| ((i * 104729) % 1000) as f32 * 1e-3 - 0.5)
            .collect();
        let b = vec![0.01f32; c_out];
        let dy: Vec<f32> = (0..batch * c_out * h * w)
            .map(|i| ((i * 31) % 97) as f32 * 1e-2 - 0.5)
            .collect();
        let flops = 2.0 * (batch * c_out * h * w * c_in * 9) as f64;
        let tf = best_of(3, || {
            std::hint::black_box(conv_forward(&g, &x, &wt, Some(&b)));
        });
        let tx = best_of(3, || {
            std::hint::black_box(conv_grad_input(&g, &dy, &wt));
        });
        let tw = best_of(3, || {
            std::hint::black_box(conv_grad_weight(&g, &x, &dy));
        });
        for (t, v) in totals.iter_mut().zip([tf, tx, tw]) {
            *t += v;
        }
        println!(
            "{:<16} {:>9.1} {:>9.1} {:>9.1} {:>7.0} {:>7.0} {:>7.0}",
            format!("{c_in}->{c_out} {h}x{w}"),
            tf * 1e3,
            tx * 1e3,
            tw * 1e3,
            flops / tf / 1e9,
            flops / tx / 1e9,
            flops / tw / 1e9
        );
        c_in = c_out;
    }
    println!(
        "{:<16} {:>9.1} {:>9.1} {:>9.1}   (sum {:.1} ms)",
        "total",
        totals[0] * 1e3,
        totals[1] * 1e3,
        totals[2] * 1e3,
        totals.iter().sum::<f64>() * 1e3
    );
}
