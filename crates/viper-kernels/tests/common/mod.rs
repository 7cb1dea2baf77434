//! Shared helpers: seeded random tensors, relative errors, finite differences.
#![allow(dead_code)]

use candle_core::{DType, Device, Result, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Uniform(−1, 1) values of the given shape and dtype.
pub fn uniform(rng: &mut ChaCha8Rng, dims: &[usize], dtype: DType) -> Result<Tensor> {
    let n: usize = dims.iter().product();
    let v: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::from_vec(v, dims, &Device::Cpu)?.to_dtype(dtype)
}

pub fn var(rng: &mut ChaCha8Rng, dims: &[usize], dtype: DType) -> Result<Var> {
    Var::from_tensor(&uniform(rng, dims, dtype)?)
}

pub fn to_vec(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
}

/// max |a − b| / max(max |b|, tiny): a relative error over the whole tensor.
pub fn rel_err(a: &Tensor, b: &Tensor) -> Result<f64> {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let (a, b) = (to_vec(a)?, to_vec(b)?);
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-12);
    let diff = a
        .iter()
        .zip(&b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    Ok(diff / scale)
}

/// Central finite difference of `loss` with respect to element `i` of `v` (f64).
pub fn finite_diff(v: &Var, i: usize, eps: f64, loss: &dyn Fn() -> Result<f64>) -> Result<f64> {
    let orig = v.as_tensor().flatten_all()?.to_vec1::<f64>()?;
    let dims = v.dims().to_vec();
    let set = |delta: f64| -> Result<f64> {
        let mut p = orig.clone();
        p[i] += delta;
        v.set(&Tensor::from_vec(p, dims.as_slice(), &Device::Cpu)?)?;
        loss()
    };
    let (plus, minus) = (set(eps)?, set(-eps)?);
    v.set(&Tensor::from_vec(
        orig.clone(),
        dims.as_slice(),
        &Device::Cpu,
    )?)?;
    Ok((plus - minus) / (2.0 * eps))
}
