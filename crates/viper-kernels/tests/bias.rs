//! bias_relu / bias_add: forward against candle's broadcast ops, gradients against candle's
//! autograd and f64 finite differences.

mod common;

use candle_core::{DType, Result};
use common::*;
use viper_kernels::{bias_add, bias_relu, reference};

const SHAPES: &[&[usize]] = &[&[1, 3, 5, 7], &[2, 5, 4, 3], &[4, 7], &[3, 6, 9]];

#[test]
fn forward_matches_candle() -> Result<()> {
    for (seed, dims) in SHAPES.iter().enumerate() {
        let mut r = rng(seed as u64);
        let x = uniform(&mut r, dims, DType::F32)?;
        let b = uniform(&mut r, &[dims[1]], DType::F32)?;
        assert_eq!(
            rel_err(&bias_relu(&x, &b)?, &reference::bias_relu(&x, &b)?)?,
            0.0
        );
        let want = x.broadcast_add(&b.reshape(bcast(dims))?)?;
        assert_eq!(rel_err(&bias_add(&x, &b)?, &want)?, 0.0);
    }
    Ok(())
}

fn bcast(dims: &[usize]) -> Vec<usize> {
    let mut s = vec![1; dims.len()];
    s[1] = dims[1];
    s
}

#[test]
fn gradients_match_candle() -> Result<()> {
    for dtype in [DType::F32, DType::F64] {
        for (seed, dims) in SHAPES.iter().enumerate() {
            let mut r = rng(50 + seed as u64);
            let x = var(&mut r, dims, dtype)?;
            let b = var(&mut r, &[dims[1]], dtype)?;
            let w = uniform(&mut r, dims, dtype)?;
            for relu in [true, false] {
                let ours = if relu {
                    bias_relu(&x, &b)?
                } else {
                    bias_add(&x, &b)?
                };
                let refr = if relu {
                    reference::bias_relu(&x, &b)?
                } else {
                    x.broadcast_add(&b.reshape(bcast(dims))?)?
                };
                let g1 = (ours * &w)?.sum_all()?.backward()?;
                let g2 = (refr * &w)?.sum_all()?.backward()?;
                for v in [&x, &b] {
                    let err = rel_err(g1.get(v).expect("grad"), g2.get(v).expect("grad"))?;
                    assert!(
                        err < 1e-5,
                        "{dims:?} {dtype:?} relu={relu}: rel err {err:e}"
                    );
                }
            }
        }
    }
    Ok(())
}

#[test]
fn gradients_match_finite_differences_f64() -> Result<()> {
    let mut r = rng(77);
    let x = var(&mut r, &[2, 3, 4, 5], DType::F64)?;
    let b = var(&mut r, &[3], DType::F64)?;
    let w = uniform(&mut r, &[2, 3, 4, 5], DType::F64)?;
    // a smooth loss on top of the ReLU so that the bias gradient mixes masked terms
    let f = || (bias_relu(&x, &b)?.sqr()? * &w)?.sum_all();
    let loss = || -> Result<f64> { f()?.to_scalar::<f64>() };
    let g = f()?.backward()?;
    for v in [&x, &b] {
        let an = to_vec(g.get(v).expect("grad"))?;
        for (i, a) in an.iter().enumerate() {
            let fd = finite_diff(v, i, 1e-6, &loss)?;
            assert!(
                (a - fd).abs() / fd.abs().max(1.0) < 1e-4,
                "coord {i}: {a} vs fd {fd}"
            );
        }
    }
    Ok(())
}

#[test]
fn relu_gradient_is_zero_where_the_output_is_zero() -> Result<()> {
    // x + b = [-1, 0, 2]: dy/dx = [0, 0, 1] (PyTorch's convention at exactly 0)
    let x = candle_core::Var::new(&[[-1.5f32], [-0.5], [1.5]], &candle_core::Device::Cpu)?;
    let x = candle_core::Var::from_tensor(&x.as_tensor().reshape((1, 3))?.t()?.contiguous()?)?;
    let b = candle_core::Var::new(&[0.5f32], &candle_core::Device::Cpu)?;
    let g = bias_relu(&x, &b)?.sum_all()?.backward()?;
    assert_eq!(to_vec(g.get(&x).expect("grad"))?, vec![0.0, 0.0, 1.0]);
    // d/db = number of positive outputs = 1
    assert_eq!(to_vec(g.get(&b).expect("grad"))?, vec![1.0]);
    Ok(())
}

#[test]
fn wrong_bias_length_is_an_error() -> Result<()> {
    let mut r = rng(3);
    let x = uniform(&mut r, &[2, 4, 3, 3], DType::F32)?;
    let b = uniform(&mut r, &[3], DType::F32)?;
    assert!(bias_relu(&x, &b).is_err());
    Ok(())
}
