//! A small VGG-style stack (conv+bias+ReLU, pool, conv+bias+ReLU, pool, mean of squares):
//! every parameter gradient matches the same stack on candle's ops (with the exact pool).

mod common;

use candle_core::{DType, Result, Tensor, Var};
use common::*;
use viper_kernels::{conv2d_bias_relu, max_pool2x2, reference, ConvParams};

fn stack(x: &Tensor, params: &[(Var, Var)], ours: bool) -> Result<Tensor> {
    let p = ConvParams::SAME_3X3;
    let mut h = x.clone();
    for (w, b) in params {
        h = if ours {
            max_pool2x2(&conv2d_bias_relu(&h, w, b, p)?)?
        } else {
            reference::max_pool2x2(&reference::bias_relu(
                &reference::conv2d(&h, w, None, p)?,
                b,
            )?)?
        };
    }
    h.sqr()?.mean_all()
}

#[test]
fn vgg_block_gradients_match_candle_f64() -> Result<()> {
    let mut r = rng(42);
    // batch 2, 3×13×11 input, widths 5 → 6 (odd sizes; pools drop a row/column)
    let x = var(&mut r, &[2, 3, 13, 11], DType::F64)?;
    let params = vec![
        (
            var(&mut r, &[5, 3, 3, 3], DType::F64)?,
            var(&mut r, &[5], DType::F64)?,
        ),
        (
            var(&mut r, &[6, 5, 3, 3], DType::F64)?,
            var(&mut r, &[6], DType::F64)?,
        ),
    ];
    let (l1, l2) = (stack(&x, &params, true)?, stack(&x, &params, false)?);
    assert!((l1.to_scalar::<f64>()? - l2.to_scalar::<f64>()?).abs() < 1e-12);
    let (g1, g2) = (l1.backward()?, l2.backward()?);
    let mut all: Vec<&Var> = vec![&x];
    all.extend(params.iter().flat_map(|(w, b)| [w, b]));
    for (i, v) in all.into_iter().enumerate() {
        let err = rel_err(g1.get(v).expect("grad"), g2.get(v).expect("grad"))?;
        assert!(err < 1e-10, "tensor {i}: rel err {err:e}");
    }
    Ok(())
}
