//! The fused parameter passes: hand-worked values, and the same bits as the candle op chains
//! they replace (values, gradients, signed zeros), in f32 and f64, over sizes that cross the
//! parallel chunk boundary; strided inputs take the candle path and agree too.

mod common;

use candle_core::{DType, Device, Result, Tensor, Var};
use common::*;
use viper_kernels::elementwise::{
    anchored_square_sum, heavy_ball_buffer, running_mean, sub_scaled_in_place, SampleMap,
};

const SIZES: &[&[usize]] = &[&[1], &[7, 5], &[200, 330]];
const DTYPES: [DType; 2] = [DType::F32, DType::F64];

/// The exact bit patterns of a tensor's elements (f32 widened losslessly to compare as u64).
fn bits(t: &Tensor) -> Result<Vec<u64>> {
    let t = t.flatten_all()?;
    Ok(match t.dtype() {
        DType::F32 => t
            .to_vec1::<f32>()?
            .iter()
            .map(|v| v.to_bits() as u64)
            .collect(),
        _ => t.to_vec1::<f64>()?.iter().map(|v| v.to_bits()).collect(),
    })
}

/// Uniform(−1, 1) with every 11th element +0 and every 13th −0, so signed zeros are covered.
fn with_zeros(seed: u64, dims: &[usize], dtype: DType) -> Result<Tensor> {
    let v = to_vec(&uniform(&mut rng(seed), dims, DType::F64)?)?;
    let v: Vec<f64> = v
        .iter()
        .enumerate()
        .map(|(i, &x)| match (i % 11, i % 13) {
            (0, _) => 0.0,
            (_, 0) => -0.0,
            _ => x,
        })
        .collect();
    Tensor::from_vec(v, dims, &Device::Cpu)?.to_dtype(dtype)
}

fn from(v: &[f64], dtype: DType) -> Result<Tensor> {
    Tensor::from_vec(v.to_vec(), v.len(), &Device::Cpu)?.to_dtype(dtype)
}

#[test]
fn anchored_square_sum_by_hand() -> Result<()> {
    for dtype in DTYPES {
        let theta = Var::from_tensor(&from(&[1.0, 2.0], dtype)?)?;
        let star = from(&[0.0, 4.0], dtype)?;
        let omega = from(&[3.0, 0.5], dtype)?;
        let p = anchored_square_sum(theta.as_tensor(), &star, &omega)?;
        assert!(p.dims().is_empty(), "a scalar, as sum_all gives");
        // 3·1² + 0.5·(−2)² = 5; ∂/∂θ = 2Ω(θ − θ*) = [6, −2]
        assert_eq!(p.to_dtype(DType::F64)?.to_scalar::<f64>()?, 5.0);
        let g = (p * 1.5)?.backward()?;
        assert_eq!(to_vec(g.get(theta.as_tensor()).unwrap())?, [9.0, -3.0]);
    }
    Ok(())
}

#[test]
fn anchored_square_sum_gradient_matches_finite_differences() -> Result<()> {
    let mut r = rng(5);
    let theta = var(&mut r, &[4, 3], DType::F64)?;
    let star = uniform(&mut r, &[4, 3], DType::F64)?;
    let omega = uniform(&mut r, &[4, 3], DType::F64)?.abs()?;
    let loss = || -> Result<f64> {
        anchored_square_sum(theta.as_tensor(), &star, &omega)?.to_scalar::<f64>()
    };
    let g = anchored_square_sum(theta.as_tensor(), &star, &omega)?.backward()?;
    let g = to_vec(g.get(theta.as_tensor()).unwrap())?;
    for (i, &gi) in g.iter().enumerate() {
        let fd = finite_diff(&theta, i, 1e-6, &loss)?;
        assert!((gi - fd).abs() < 1e-7, "element {i}: {gi} vs {fd}");
    }
    Ok(())
}

/// `loss = Σ θ·r + λ·penalty`, so θ's gradient sums a network-like term and the penalty's, as
/// in training; value and gradient must equal the candle chain's bit for bit.
#[test]
fn anchored_square_sum_is_candles_chain_bit_for_bit() -> Result<()> {
    for dtype in DTYPES {
        for (k, dims) in SIZES.iter().enumerate() {
            let seed = 10 * k as u64;
            let theta = Var::from_tensor(&with_zeros(seed, dims, dtype)?)?;
            let star = with_zeros(seed + 1, dims, dtype)?;
            let omega = with_zeros(seed + 2, dims, dtype)?.abs()?;
            let r = with_zeros(seed + 3, dims, dtype)?;
            let run = |fused: bool| -> Result<(Vec<u64>, Vec<u64>)> {
                let t = theta.as_tensor();
                let penalty = if fused {
                    anchored_square_sum(t, &star, &omega)?
                } else {
                    (t - &star)?.sqr()?.mul(&omega)?.sum_all()?
                };
                let loss = ((t * &r)?.sum_all()? + (penalty * 3.7)?)?;
                let g = loss.backward()?;
                Ok((bits(&loss)?, bits(g.get(t).unwrap())?))
            };
            assert_eq!(run(true)?, run(false)?, "{dtype:?} {dims:?}");
        }
    }
    Ok(())
}

#[test]
fn running_mean_by_hand_and_bit_for_bit() -> Result<()> {
    let mean = from(&[1.0, 2.0], DType::F32)?;
    let sample = from(&[-3.0, 4.0], DType::F32)?;
    // (1·2 + 3)/4, (2·2 + 4)/4; squared: (2 + 9)/4, (4 + 16)/4
    let abs = running_mean(&mean, &sample, SampleMap::Abs, 2.0, 2.0)?;
    assert_eq!(to_vec(&abs)?, [1.25, 2.0]);
    let sq = running_mean(&mean, &sample, SampleMap::Square, 2.0, 2.0)?;
    assert_eq!(to_vec(&sq)?, [2.75, 5.0]);
    for dtype in DTYPES {
        for (k, dims) in SIZES.iter().enumerate() {
            let mean = with_zeros(k as u64, dims, dtype)?.abs()?;
            let sample = with_zeros(k as u64 + 1, dims, dtype)?;
            for (map, seen, count) in [(SampleMap::Abs, 0.0, 28.0), (SampleMap::Square, 56.0, 3.0)]
            {
                let fused = running_mean(&mean, &sample, map, seen, count)?;
                let mapped = match map {
                    SampleMap::Abs => sample.abs()?,
                    SampleMap::Square => sample.sqr()?,
                };
                let chain = (((&mean * seen)? + mapped)? / (seen + count))?;
                assert_eq!(bits(&fused)?, bits(&chain)?, "{dtype:?} {dims:?} {map:?}");
            }
        }
    }
    Ok(())
}

#[test]
fn heavy_ball_step_by_hand_and_bit_for_bit() -> Result<()> {
    let p = Var::from_tensor(&from(&[1.0, -1.0], DType::F64)?)?;
    let buf = heavy_ball_buffer(
        &from(&[2.0, 0.0], DType::F64)?,
        &from(&[1.0, -4.0], DType::F64)?,
        0.5,
        1.0,
    )?;
    assert_eq!(to_vec(&buf)?, [2.0, -4.0]);
    sub_scaled_in_place(&p, &buf, 0.25)?;
    assert_eq!(to_vec(p.as_tensor())?, [0.5, 0.0]);
    for dtype in DTYPES {
        for (k, dims) in SIZES.iter().enumerate() {
            let buffer = with_zeros(k as u64, dims, dtype)?;
            let grad = with_zeros(k as u64 + 1, dims, dtype)?;
            let fused = heavy_ball_buffer(&buffer, &grad, 0.9, 1.0)?;
            let chain = ((&buffer * 0.9)? + (&grad * 1.0)?)?;
            assert_eq!(bits(&fused)?, bits(&chain)?, "{dtype:?} {dims:?}");
            let (a, b) = (
                Var::from_tensor(&with_zeros(k as u64 + 2, dims, dtype)?)?,
                Var::from_tensor(&with_zeros(k as u64 + 2, dims, dtype)?)?,
            );
            sub_scaled_in_place(&a, &fused, 0.002)?;
            b.set(&b.sub(&(&chain * 0.002)?)?)?;
            assert_eq!(
                bits(a.as_tensor())?,
                bits(b.as_tensor())?,
                "{dtype:?} {dims:?}"
            );
        }
    }
    Ok(())
}

/// A transposed (strided) input takes candle's own chain; the values are the same.
#[test]
fn strided_inputs_take_the_candle_path_with_the_same_values() -> Result<()> {
    let t = with_zeros(1, &[6, 4], DType::F32)?;
    let (strided, dense) = (t.t()?, t.t()?.contiguous()?);
    assert!(!strided.is_contiguous());
    let star = with_zeros(2, &[4, 6], DType::F32)?;
    let omega = with_zeros(3, &[4, 6], DType::F32)?.abs()?;
    assert_eq!(
        bits(&anchored_square_sum(&strided, &star, &omega)?)?,
        bits(&anchored_square_sum(&dense, &star, &omega)?)?
    );
    assert_eq!(
        bits(&running_mean(&omega, &strided, SampleMap::Abs, 1.0, 2.0)?)?,
        bits(&running_mean(&omega, &dense, SampleMap::Abs, 1.0, 2.0)?)?
    );
    assert_eq!(
        bits(&heavy_ball_buffer(&omega, &strided, 0.9, 1.0)?)?,
        bits(&heavy_ball_buffer(&omega, &dense, 0.9, 1.0)?)?
    );
    Ok(())
}

#[test]
fn mismatched_shapes_are_errors_not_panics() -> Result<()> {
    let a = from(&[1.0, 2.0], DType::F32)?;
    let b = from(&[1.0, 2.0, 3.0], DType::F32)?;
    assert!(anchored_square_sum(&a, &b, &a).is_err());
    assert!(running_mean(&a, &b, SampleMap::Abs, 0.0, 1.0).is_err());
    assert!(heavy_ball_buffer(&a, &b, 0.9, 1.0).is_err());
    assert!(sub_scaled_in_place(&Var::from_tensor(&a)?, &b, 0.1).is_err());
    Ok(())
}
