//! max_pool2x2: forward against candle's reshape+max formulation, gradient against a naive
//! scatter, a hand-worked example and f64 finite differences.

mod common;

use candle_core::{DType, Device, Result, Tensor, Var};
use common::*;
use viper_kernels::{max_pool2x2, reference};

const SHAPES: &[[usize; 4]] = &[
    [1, 3, 7, 9],
    [2, 5, 6, 4],
    [1, 1, 2, 2],
    [3, 2, 5, 5],
    [1, 9, 12, 15],
];

#[test]
fn forward_matches_reshape_max() -> Result<()> {
    for (seed, dims) in SHAPES.iter().enumerate() {
        let x = uniform(&mut rng(seed as u64), dims, DType::F32)?;
        let (ours, refr) = (max_pool2x2(&x)?, reference::max_pool2x2(&x)?);
        assert_eq!(ours.dims(), [dims[0], dims[1], dims[2] / 2, dims[3] / 2]);
        assert_eq!(rel_err(&ours, &refr)?, 0.0, "shape {dims:?}");
    }
    Ok(())
}

/// Expected dx of `Σ y·r`: each r value lands on its window's maximum, everything else is 0.
fn naive_grad(x: &[f64], r: &[f64], [b, c, h, w]: [usize; 4]) -> Vec<f64> {
    let (ho, wo) = (h / 2, w / 2);
    let mut dx = vec![0.0; x.len()];
    for p in 0..b * c {
        for oy in 0..ho {
            for ox in 0..wo {
                let cells = [(0, 0), (0, 1), (1, 0), (1, 1)]
                    .map(|(dy, dxx)| p * h * w + (2 * oy + dy) * w + 2 * ox + dxx);
                let best = cells
                    .iter()
                    .copied()
                    .fold(cells[0], |m, i| if x[i] > x[m] { i } else { m });
                dx[best] += r[(p * ho + oy) * wo + ox];
            }
        }
    }
    dx
}

#[test]
fn gradient_goes_to_the_window_maximum() -> Result<()> {
    for dtype in [DType::F32, DType::F64] {
        for (seed, dims) in SHAPES.iter().enumerate() {
            let x = var(&mut rng(10 + seed as u64), dims, dtype)?;
            let y = max_pool2x2(&x)?;
            let r = uniform(&mut rng(20 + seed as u64), y.dims(), dtype)?;
            let g = (y * &r)?.sum_all()?.backward()?;
            let got = to_vec(g.get(&x).expect("grad"))?;
            let want = naive_grad(&to_vec(&x)?, &to_vec(&r)?, *dims);
            assert_eq!(got, want, "shape {dims:?} {dtype:?}");
        }
    }
    Ok(())
}

#[test]
fn hand_example_gets_the_full_gradient() -> Result<()> {
    // [[1,2],[3,4]] → max 4 at the bottom right; d(sum)/dx = [0,0,0,1]
    // (candle's max_pool2d backward gives [0,0,0,0.25])
    let x = Var::from_tensor(&Tensor::new(&[[[[1f32, 2.], [3., 4.]]]], &Device::Cpu)?)?;
    let g = max_pool2x2(&x)?.sum_all()?.backward()?;
    assert_eq!(to_vec(g.get(&x).expect("grad"))?, vec![0.0, 0.0, 0.0, 1.0]);
    // 3×3: only the top-left window exists; the last row and column get no gradient
    let v: Vec<f32> = vec![5., 1., 9., 2., 3., 9., 9., 9., 9.];
    let x = Var::from_tensor(&Tensor::from_vec(v, (1, 1, 3, 3), &Device::Cpu)?)?;
    let y = max_pool2x2(&x)?;
    assert_eq!(to_vec(&y)?, vec![5.0]);
    let g = y.sum_all()?.backward()?;
    assert_eq!(
        to_vec(g.get(&x).expect("grad"))?,
        vec![1., 0., 0., 0., 0., 0., 0., 0., 0.]
    );
    Ok(())
}

#[test]
fn ties_send_the_gradient_to_the_first_maximum_only() -> Result<()> {
    let x = Var::from_tensor(&Tensor::ones((1, 2, 2, 4), DType::F32, &Device::Cpu)?)?;
    let g = max_pool2x2(&x)?.sum_all()?.backward()?;
    // per window [0 1 / 2 3] only position 0 gets 1: a total of 1 per window, not 4
    let want: Vec<f64> = (0..2)
        .flat_map(|_| [1., 0., 1., 0., 0., 0., 0., 0.])
        .collect();
    assert_eq!(to_vec(g.get(&x).expect("grad"))?, want);
    Ok(())
}

#[test]
fn a_nan_wins_its_window_and_takes_the_gradient() -> Result<()> {
    // windows (one row of 2×2 windows over a 2×8 input, written column pairs):
    // [1 NaN / 3 4] → NaN at 1; [NaN 5 / NaN 7] → the first NaN, 0; [2 9 / 9 1] → first 9, 1;
    // [0 0 / 0 NaN] → NaN at 3
    let nan = f32::NAN;
    let rows = [
        [1., nan, nan, 5., 2., 9., 0., 0.],
        [3., 4., nan, 7., 9., 1., 0., nan],
    ];
    let v: Vec<f32> = rows.concat();
    let x = Var::from_tensor(&Tensor::from_vec(v, (1, 1, 2, 8), &Device::Cpu)?)?;
    let y = max_pool2x2(&x)?;
    let out = to_vec(&y)?;
    assert!(
        out[0].is_nan() && out[1].is_nan() && out[3].is_nan(),
        "{out:?}"
    );
    assert_eq!(out[2], 9.0);
    let g = y.sum_all()?.backward()?;
    let want = [
        [0., 1., 1., 0., 0., 1., 0., 0.],
        [0., 0., 0., 0., 0., 0., 0., 1.],
    ];
    assert_eq!(to_vec(g.get(&x).expect("grad"))?, want.concat());
    Ok(())
}

#[test]
fn gradient_matches_finite_differences_f64() -> Result<()> {
    let dims = [2, 3, 5, 7];
    let x = var(&mut rng(31), &dims, DType::F64)?;
    let r = uniform(&mut rng(32), &[2, 3, 2, 3], DType::F64)?;
    let loss = || -> Result<f64> { (max_pool2x2(&x)? * &r)?.sum_all()?.to_scalar::<f64>() };
    let g = to_vec(
        (max_pool2x2(&x)? * &r)?
            .sum_all()?
            .backward()?
            .get(&x)
            .expect("grad"),
    )?;
    for (i, &gi) in g.iter().enumerate() {
        // eps well below the gap between uniform random values, so no window changes its max
        let fd = finite_diff(&x, i, 1e-7, &loss)?;
        assert!(
            (gi - fd).abs() < 1e-6,
            "coord {i}: analytic {gi} vs fd {fd}"
        );
    }
    Ok(())
}

#[test]
fn non_4d_input_is_an_error() -> Result<()> {
    let x = uniform(&mut rng(1), &[3, 4, 4], DType::F32)?;
    assert!(max_pool2x2(&x).is_err());
    Ok(())
}
