//! Dispatch: non-contiguous inputs are handled, and dtypes without a custom kernel (here f16)
//! fall back to candle's ops, still with the exact max-pool gradient.

mod common;

use candle_core::{DType, Device, Result, Tensor, Var};
use common::*;
use viper_kernels::{conv2d, max_pool2x2, reference, uses_custom_kernels, ConvParams};

#[test]
fn non_contiguous_inputs_give_the_same_result() -> Result<()> {
    let mut r = rng(5);
    // [1, 3, 9, 7] stored as [1, 3, 7, 9] and transposed: a strided view
    let x = uniform(&mut r, &[1, 3, 7, 9], DType::F32)?.transpose(2, 3)?;
    assert!(!x.is_contiguous());
    let w = uniform(&mut r, &[4, 3, 3, 3], DType::F32)?;
    let got = conv2d(&x, &w, None, ConvParams::SAME_3X3)?;
    let want = reference::conv2d(&x.contiguous()?, &w, None, ConvParams::SAME_3X3)?;
    assert!(rel_err(&got, &want)? < 1e-5);
    let pooled = max_pool2x2(&x)?;
    assert_eq!(
        rel_err(&pooled, &reference::max_pool2x2(&x.contiguous()?)?)?,
        0.0
    );
    Ok(())
}

#[test]
fn f16_falls_back_to_candle_with_the_exact_pool_gradient() -> Result<()> {
    let v = Tensor::new(&[[[[1f32, 2.], [3., 4.]]]], &Device::Cpu)?.to_dtype(DType::F16)?;
    let x = Var::from_tensor(&v)?;
    assert!(!uses_custom_kernels(&x));
    let g = max_pool2x2(&x)?.sum_all()?.backward()?;
    // the whole gradient reaches the maximum: [0, 0, 0, 1], not candle's [0, 0, 0, 0.25]
    assert_eq!(to_vec(g.get(&x).expect("grad"))?, vec![0.0, 0.0, 0.0, 1.0]);
    Ok(())
}

#[test]
fn f32_and_f64_on_the_cpu_use_the_custom_kernels() -> Result<()> {
    for dtype in [DType::F32, DType::F64] {
        assert!(uses_custom_kernels(&Tensor::zeros(2, dtype, &Device::Cpu)?));
    }
    Ok(())
}
