//! conv2d: forward against candle and a naive loop, gradients against candle's (correct) conv
//! backward and against f64 central finite differences.

mod common;

use candle_core::{DType, Result, Tensor, Var};
use common::*;
use viper_kernels::{conv2d, reference, ConvParams};

/// (batch, c_in, c_out, h, w, k, stride, padding): odd sizes, batch 1, channels not a multiple
/// of 8, strides 1 and 2, 1×1 and 5×5 kernels.
type Case = (usize, usize, usize, usize, usize, usize, usize, usize);

const CASES: &[Case] = &[
    // 3×3 stride 1 pad 1 with ≥ 16 channels runs on Winograd F(2×2, 3×3): odd sizes, one
    // column, batch 1
    (2, 17, 19, 7, 9, 3, 1, 1),
    (1, 16, 21, 5, 1, 3, 1, 1),
    (1, 3, 5, 7, 9, 3, 1, 1),
    (2, 5, 7, 6, 5, 3, 1, 1),
    (2, 4, 3, 9, 8, 3, 2, 1),
    (3, 6, 10, 5, 7, 1, 1, 0),
    (3, 3, 4, 8, 11, 3, 1, 0),
    (1, 2, 3, 6, 6, 5, 1, 2),
    // 64 input channels at 33×33: several row tiles, with a shorter last one
    (1, 64, 3, 33, 33, 3, 1, 1),
    (3, 64, 2, 33, 31, 3, 1, 1),
    // stride 2 where candle's own backward works too
    (2, 3, 4, 9, 7, 3, 2, 1),
];

fn inputs(seed: u64, &(b, ci, co, h, w, k, _, _): &Case, dtype: DType) -> Result<(Var, Var, Var)> {
    let mut r = rng(seed);
    Ok((
        var(&mut r, &[b, ci, h, w], dtype)?,
        var(&mut r, &[co, ci, k, k], dtype)?,
        var(&mut r, &[co], dtype)?,
    ))
}

fn params(case: &Case) -> ConvParams {
    ConvParams {
        stride: case.6,
        padding: case.7,
    }
}

/// Direct six-loop convolution in f64.
fn naive_conv(x: &Tensor, w: &Tensor, b: &Tensor, p: ConvParams) -> Result<Tensor> {
    let (n, ci, h, wd) = x.dims4()?;
    let (co, _, kh, kw) = w.dims4()?;
    let (ho, wo) = (
        (h + 2 * p.padding - kh) / p.stride + 1,
        (wd + 2 * p.padding - kw) / p.stride + 1,
    );
    let (xv, wv, bv) = (to_vec(x)?, to_vec(w)?, to_vec(b)?);
    let mut y = vec![0.0; n * co * ho * wo];
    for i in 0..n {
        for o in 0..co {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut s = bv[o];
                    for c in 0..ci {
                        for ki in 0..kh {
                            for kj in 0..kw {
                                let iy = (oy * p.stride + ki) as isize - p.padding as isize;
                                let ix = (ox * p.stride + kj) as isize - p.padding as isize;
                                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < wd {
                                    s += xv[((i * ci + c) * h + iy as usize) * wd + ix as usize]
                                        * wv[((o * ci + c) * kh + ki) * kw + kj];
                                }
                            }
                        }
                    }
                    y[((i * co + o) * ho + oy) * wo + ox] = s;
                }
            }
        }
    }
    Tensor::from_vec(y, (n, co, ho, wo), &candle_core::Device::Cpu)
}

#[test]
fn forward_matches_candle_and_naive_loop() -> Result<()> {
    for (seed, case) in CASES.iter().enumerate() {
        let (x, w, b) = inputs(seed as u64, case, DType::F32)?;
        let ours = conv2d(&x, &w, Some(&b), params(case))?;
        let candle = reference::conv2d(&x, &w, Some(&b), params(case))?;
        let naive = naive_conv(&x, &w, &b, params(case))?;
        let e1 = rel_err(&ours, &candle)?;
        let e2 = rel_err(&ours, &naive)?;
        assert!(
            e1 < 1e-4 && e2 < 1e-4,
            "case {case:?}: vs candle {e1:e}, vs naive {e2:e}"
        );
    }
    Ok(())
}

/// Gradients of `Σ y·r` (r random) for x, w and b: ours vs candle's conv2d backward.
fn compare_grads(dtype: DType, tol: f64) -> Result<()> {
    for (seed, case) in CASES.iter().enumerate() {
        // candle's own conv backward fails with a shape error when the stride does not divide
        // (H + 2p − k); those cases are covered by the finite-difference test only
        let (h, w, k, s, p) = (case.3, case.4, case.5, case.6, case.7);
        if (h + 2 * p - k) % s != 0 || (w + 2 * p - k) % s != 0 {
            continue;
        }
        let (x, w, b) = inputs(100 + seed as u64, case, dtype)?;
        let y_ref = reference::conv2d(&x, &w, Some(&b), params(case))?;
        let r = uniform(&mut rng(200 + seed as u64), y_ref.dims(), dtype)?;
        let g_ref = (y_ref * &r)?.sum_all()?.backward()?;
        let g_ours = (conv2d(&x, &w, Some(&b), params(case))? * &r)?
            .sum_all()?
            .backward()?;
        for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
            let (a, e) = (g_ours.get(v).expect("grad"), g_ref.get(v).expect("grad"));
            let err = rel_err(a, e)?;
            assert!(
                err < tol,
                "case {case:?} {dtype:?}: d{name} rel err {err:e}"
            );
        }
    }
    Ok(())
}

#[test]
fn gradients_match_candle_f32() -> Result<()> {
    compare_grads(DType::F32, 1e-4)
}

#[test]
fn gradients_match_candle_f64() -> Result<()> {
    compare_grads(DType::F64, 1e-10)
}

#[test]
fn gradients_match_finite_differences_f64() -> Result<()> {
    for (seed, case) in CASES.iter().enumerate().take(8) {
        let (x, w, b) = inputs(300 + seed as u64, case, DType::F64)?;
        let p = params(case);
        let y0 = conv2d(&x, &w, Some(&b), p)?;
        let r = uniform(&mut rng(400 + seed as u64), y0.dims(), DType::F64)?;
        let loss = || -> Result<f64> {
            (conv2d(&x, &w, Some(&b), p)? * &r)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let grads = (y0 * &r)?.sum_all()?.backward()?;
        for v in [&x, &w, &b] {
            let g = to_vec(grads.get(v).expect("grad"))?;
            let n = g.len();
            // a spread of coordinates: first, last and a few in between
            for i in [0, n / 3, n / 2, (2 * n) / 3, n - 1] {
                let fd = finite_diff(v, i, 1e-5, &loss)?;
                // the loss is linear in each argument, so only round-off remains
                let err = (g[i] - fd).abs() / fd.abs().max(1.0);
                assert!(
                    err < 1e-4,
                    "case {case:?} coord {i}: analytic {} vs fd {fd}",
                    g[i]
                );
            }
        }
    }
    Ok(())
}

#[test]
fn shape_errors_are_reported_not_panics() -> Result<()> {
    let mut r = rng(9);
    let x = uniform(&mut r, &[1, 3, 5, 5], DType::F32)?;
    let w = uniform(&mut r, &[4, 2, 3, 3], DType::F32)?;
    let err = conv2d(&x, &w, None, ConvParams::SAME_3X3)
        .unwrap_err()
        .to_string();
    assert!(err.contains("channels"), "{err}");
    let x3 = uniform(&mut r, &[3, 5, 5], DType::F32)?;
    assert!(conv2d(&x3, &w, None, ConvParams::SAME_3X3).is_err());
    Ok(())
}

#[test]
fn thread_count_does_not_change_results() -> Result<()> {
    // 1 thread, and 3 threads for a batch of 4 (uneven split, grouped small images), on
    // im2col and on Winograd
    for case in [(4, 5, 6, 9, 7, 3, 1, 1), (4, 16, 17, 9, 7, 3, 1, 1)] {
        thread_count_check(case)?;
    }
    Ok(())
}

fn thread_count_check(case: Case) -> Result<()> {
    let (x, w, b) = inputs(500, &case, DType::F64)?;
    let run = |threads: usize| -> Result<Vec<Tensor>> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        pool.install(|| {
            let y = conv2d(&x, &w, Some(&b), params(&case))?;
            let g = y.sqr()?.sum_all()?.backward()?;
            Ok(vec![
                y,
                g.get(&x).expect("gx").clone(),
                g.get(&w).expect("gw").clone(),
            ])
        })
    };
    let reference = run(2)?;
    for threads in [1, 3] {
        for (a, e) in run(threads)?.iter().zip(&reference) {
            assert!(rel_err(a, e)? < 1e-12, "{case:?}: {threads} threads");
        }
    }
    Ok(())
}

#[test]
fn fused_conv_bias_relu_matches_candle_with_gradients() -> Result<()> {
    for dtype in [DType::F32, DType::F64] {
        for (seed, case) in CASES.iter().enumerate() {
            let (h, w, k, s, p) = (case.3, case.4, case.5, case.6, case.7);
            if (h + 2 * p - k) % s != 0 || (w + 2 * p - k) % s != 0 {
                continue; // candle's backward shape bug, see compare_grads
            }
            let (x, w, b) = inputs(600 + seed as u64, case, dtype)?;
            let ours = viper_kernels::conv2d_bias_relu(&x, &w, &b, params(case))?;
            let refr = reference::bias_relu(&reference::conv2d(&x, &w, None, params(case))?, &b)?;
            let tol = if dtype == DType::F32 { 1e-4 } else { 1e-10 };
            assert!(rel_err(&ours, &refr)? < tol, "{case:?} forward");
            let r = uniform(&mut rng(700 + seed as u64), ours.dims(), dtype)?;
            let g1 = (ours * &r)?.sum_all()?.backward()?;
            let g2 = (refr * &r)?.sum_all()?.backward()?;
            for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                let err = rel_err(g1.get(v).expect("grad"), g2.get(v).expect("grad"))?;
                assert!(err < tol, "{case:?} {dtype:?}: d{name} rel err {err:e}");
            }
        }
    }
    Ok(())
}

#[test]
fn repeated_runs_give_bit_identical_gradients() -> Result<()> {
    // Training is reproducible only if a fixed thread count gives the same bits every time:
    // the weight gradient is a sum over images spread across the pool, so its grouping must
    // not follow rayon's work stealing. Checked on im2col and on Winograd.
    for case in [(64, 3, 4, 24, 24, 3, 1, 1), (16, 16, 16, 12, 12, 3, 1, 1)] {
        bit_identical_check(case)?;
    }
    Ok(())
}

fn bit_identical_check(case: Case) -> Result<()> {
    let (x, w, b) = inputs(501, &case, DType::F32)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(4)
        .build()
        .expect("pool");
    // the plain conv and the fused conv + bias + ReLU (whose backward sums the bias gradient
    // inside the weight-gradient pass)
    let grad_w = || -> Result<Vec<f32>> {
        pool.install(|| {
            let y = conv2d(&x, &w, Some(&b), params(&case))?;
            let fused = viper_kernels::conv2d_bias_relu(&x, &w, &b, params(&case))?;
            let g = (y.sqr()?.sum_all()? + fused.sqr()?.sum_all()?)?.backward()?;
            let mut bits = g.get(&w).expect("gw").flatten_all()?.to_vec1::<f32>()?;
            bits.extend(g.get(&b).expect("gb").to_vec1::<f32>()?);
            Ok(bits)
        })
    };
    let first = grad_w()?;
    for run in 1..20 {
        let again = grad_w()?;
        let same = first
            .iter()
            .zip(&again)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "{case:?}: run {run} differs from run 0");
    }
    Ok(())
}

#[test]
fn a_constant_input_gets_no_gradient_and_the_weights_the_same_one() -> Result<()> {
    // The first layer of a network sees an image, not a variable: its input gradient is
    // skipped, which must not change the kernel and bias gradients.
    for case in [(2, 17, 19, 7, 9, 3, 1, 1), (2, 3, 5, 7, 9, 3, 1, 1)] {
        let (x, w, b) = inputs(800, &case, DType::F64)?;
        let constant = x.as_tensor().detach();
        let run = |input: &Tensor| -> Result<candle_core::backprop::GradStore> {
            let y = viper_kernels::conv2d_bias_relu(input, &w, &b, params(&case))?;
            y.sqr()?.sum_all()?.backward()
        };
        let (with_x, without_x) = (run(x.as_tensor())?, run(&constant)?);
        assert!(with_x.get(&x).is_some());
        assert!(without_x.get(&constant).is_none(), "{case:?}");
        for v in [&w, &b] {
            let err = rel_err(
                with_x.get(v).expect("grad"),
                without_x.get(v).expect("grad"),
            )?;
            assert!(err == 0.0, "{case:?}: rel err {err:e}");
        }
    }
    Ok(())
}
