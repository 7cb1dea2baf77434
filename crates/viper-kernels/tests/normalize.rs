//! The NetVLAD head's fused ops (`normalize`, `vlad`): hand-worked values, agreement with the
//! candle chains they replace (values and every gradient, f64 and f32, sizes that cross the
//! parallel task size), the clamped-norm case, the same bits on one thread and on three, and
//! shape errors.

mod common;

use candle_core::{DType, Result, Tensor, Var};
use common::*;
use viper_kernels::normalize::{batch_norm_train, l2_normalize, softmax_last_dim};
use viper_kernels::vlad::vlad_residuals;

/// Tolerance of agreement with the candle chain, by dtype.
fn tol(dtype: DType) -> f64 {
    if dtype == DType::F64 {
        1e-12
    } else {
        2e-5
    }
}

/// `Σ out ⊙ weights` with fixed random weights: a loss whose gradient reaches every output.
fn weighted_sum(out: &Tensor, seed: u64) -> Result<Tensor> {
    let w = uniform(&mut rng(seed), out.dims(), out.dtype())?;
    (out * w)?.sum_all()
}

/// Checks that `fused` and `chain`, applied to fresh copies of `inputs`, give the same values
/// and the same gradient for every input.
fn agree(
    inputs: &[Tensor],
    fused: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    chain: &dyn Fn(&[Tensor]) -> Result<Tensor>,
    what: &str,
) -> Result<()> {
    let dtype = inputs[0].dtype();
    let run = |f: &dyn Fn(&[Tensor]) -> Result<Tensor>| -> Result<(Tensor, Vec<Tensor>)> {
        let vars: Vec<Var> = inputs
            .iter()
            .map(|t| Var::from_tensor(&t.copy()?))
            .collect::<Result<_>>()?;
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let out = f(&ts)?;
        let grads = weighted_sum(&out, 99)?.backward()?;
        let g = ts
            .iter()
            .map(|t| grads.get(t).cloned().expect("every input has a gradient"))
            .collect();
        Ok((out, g))
    };
    let (out_f, g_f) = run(fused)?;
    let (out_c, g_c) = run(chain)?;
    let e = rel_err(&out_f, &out_c)?;
    assert!(e < tol(dtype), "{what} {dtype:?}: values differ by {e:e}");
    for (i, (a, b)) in g_f.iter().zip(&g_c).enumerate() {
        let e = rel_err(a, b)?;
        assert!(
            e < tol(dtype),
            "{what} {dtype:?}: gradient {i} differs by {e:e}"
        );
    }
    Ok(())
}

fn chain_l2(x: &Tensor, dim: usize) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(dim)?.sqrt()?.maximum(1e-12)?;
    x.broadcast_div(&n)
}

#[test]
fn l2_normalize_by_hand() -> Result<()> {
    let x = Tensor::new(&[[3.0f64, 4.0], [0.0, 0.0]], &candle_core::Device::Cpu)?;
    let y = l2_normalize(&x, 1, 1e-12)?;
    assert_eq!(y.to_vec2::<f64>()?, vec![vec![0.6, 0.8], vec![0.0, 0.0]]);
    // along dim 0: columns (3, 0) and (4, 0)
    let y0 = l2_normalize(&x, 0, 1e-12)?;
    assert_eq!(y0.to_vec2::<f64>()?, vec![vec![1.0, 1.0], vec![0.0, 0.0]]);
    // gradient of y·(1, 0) for the row (3, 4): (dy − y⟨dy, y⟩)/5 = ((1, 0) − 0.6·(0.6, 0.8))/5;
    // the zero row's norm is clamped, so its gradient is dy / eps there
    let v = Var::from_tensor(&x)?;
    let y = l2_normalize(v.as_tensor(), 1, 1e-12)?;
    let w = Tensor::new(&[[1.0f64, 0.0], [2.0, 0.0]], &candle_core::Device::Cpu)?;
    let g = (y * w)?.sum_all()?.backward()?;
    let g = g.get(v.as_tensor()).unwrap().to_vec2::<f64>()?;
    assert!((g[0][0] - 0.64 / 5.0).abs() < 1e-15 && (g[0][1] + 0.48 / 5.0).abs() < 1e-15);
    assert_eq!(g[1], vec![2e12, 0.0]);
    Ok(())
}

#[test]
fn l2_normalize_agrees_with_the_candle_chain() -> Result<()> {
    for dtype in [DType::F64, DType::F32] {
        // the NetVLAD head's shapes (input over C, intra-norm over C of B×C×K, flat rows),
        // and one larger than a parallel task
        for (dims, dim) in [
            (&[28usize, 20, 64][..], 2),
            (&[28, 64, 64][..], 1),
            (&[28, 4096][..], 1),
            (&[3, 5, 7][..], 0),
            (&[600, 70][..], 1),
        ] {
            let x = uniform(&mut rng(dims.len() as u64 + dim as u64), dims, dtype)?;
            agree(
                &[x],
                &|t| l2_normalize(&t[0], dim, 1e-12),
                &|t| chain_l2(&t[0], dim),
                &format!("l2_normalize {dims:?} dim {dim}"),
            )?;
        }
    }
    Ok(())
}

#[test]
fn softmax_by_hand_and_against_the_candle_chain() -> Result<()> {
    let x = Tensor::new(
        &[[0.0f64, 3f64.ln()], [5.0, 5.0]],
        &candle_core::Device::Cpu,
    )?;
    let y = softmax_last_dim(&x)?.to_vec2::<f64>()?;
    assert!((y[0][0] - 0.25).abs() < 1e-15 && (y[0][1] - 0.75).abs() < 1e-15);
    assert_eq!(y[1], vec![0.5, 0.5]);
    for dtype in [DType::F64, DType::F32] {
        for dims in [&[28usize, 20, 64][..], &[3, 1], &[400, 90]] {
            // large logits: the max subtraction must keep exp finite
            let x = (uniform(&mut rng(7), dims, dtype)? * 40.0)?;
            agree(
                &[x],
                &|t| softmax_last_dim(&t[0]),
                &|t| candle_nn_free_softmax(&t[0]),
                &format!("softmax {dims:?}"),
            )?;
        }
    }
    Ok(())
}

/// candle-nn's `ops::softmax` written out (this crate does not depend on candle-nn).
fn candle_nn_free_softmax(x: &Tensor) -> Result<Tensor> {
    let d = x.rank() - 1;
    let max = x.max_keepdim(d)?;
    let num = x.broadcast_sub(&max)?.exp()?;
    num.broadcast_div(&num.sum_keepdim(d)?)
}

fn chain_bn(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(0)?;
    let var = x.broadcast_sub(&mean)?.sqr()?.mean_keepdim(0)?;
    x.broadcast_sub(&mean)?
        .broadcast_div(&(var + eps)?.sqrt()?)?
        .broadcast_mul(w)?
        .broadcast_add(b)
}

#[test]
fn batch_norm_by_hand() -> Result<()> {
    // one column (1, 3): mean 2, biased variance 1; γ = 2, β = 0.5
    let dev = candle_core::Device::Cpu;
    let x = Var::from_tensor(&Tensor::new(&[[1.0f64], [3.0]], &dev)?)?;
    let (w, b) = (Tensor::new(&[2.0f64], &dev)?, Tensor::new(&[0.5f64], &dev)?);
    let (y, mean, var) = batch_norm_train(x.as_tensor(), &w, &b, 0.0)?;
    assert_eq!(y.to_vec2::<f64>()?, vec![vec![-1.5], vec![2.5]]);
    assert_eq!(
        (mean.to_vec1::<f64>()?, var.to_vec1::<f64>()?),
        (vec![2.0], vec![1.0])
    );
    // a loss on the first output only: dy = (1, 0); x̂ = (−1, 1), g = γ·dy = (2, 0),
    // dx = g − mean(g) − x̂·mean(g·x̂) = (2 − 1 − 1, 0 − 1 + 1) = (0, 0): shifting or
    // scaling the batch leaves a normalised 2-row column unchanged. dγ = −1, dβ = 1.
    let wv = Var::from_tensor(&w)?;
    let bv = Var::from_tensor(&b)?;
    let (y, _, _) = batch_norm_train(x.as_tensor(), wv.as_tensor(), bv.as_tensor(), 0.0)?;
    let g = y.narrow(0, 0, 1)?.sum_all()?.backward()?;
    assert_eq!(
        g.get(x.as_tensor()).unwrap().to_vec2::<f64>()?,
        vec![vec![0.0], vec![0.0]]
    );
    assert_eq!(g.get(wv.as_tensor()).unwrap().to_vec1::<f64>()?, vec![-1.0]);
    assert_eq!(g.get(bv.as_tensor()).unwrap().to_vec1::<f64>()?, vec![1.0]);
    Ok(())
}

#[test]
fn batch_norm_agrees_with_the_candle_chain() -> Result<()> {
    for dtype in [DType::F64, DType::F32] {
        for (n, c) in [(560usize, 64usize), (28, 256), (3, 5), (2000, 9)] {
            let mut r = rng(n as u64);
            // an offset and a scale per batch, as real activations have
            let x = ((uniform(&mut r, &[n, c], dtype)? * 3.0)? + 0.7)?;
            let w = uniform(&mut r, &[c], dtype)?;
            let b = uniform(&mut r, &[c], dtype)?;
            agree(
                &[x, w, b],
                &|t| Ok(batch_norm_train(&t[0], &t[1], &t[2], 1e-5)?.0),
                &|t| chain_bn(&t[0], &t[1], &t[2], 1e-5),
                &format!("batch norm {n}×{c}"),
            )?;
        }
    }
    Ok(())
}

fn chain_residuals(a: &Tensor, v: &Tensor, w: &Tensor) -> Result<Tensor> {
    let mass = a.sum_keepdim(1)?.broadcast_mul(&w.unsqueeze(0)?)?;
    v.transpose(1, 2)?.contiguous()? - mass
}

#[test]
fn vlad_residuals_by_hand_and_against_the_candle_chain() -> Result<()> {
    // B = 1, N = 2, K = 1, C = 2: masses Σₙ a = 0.25 + 0.5; r[c] = v[c] − w[c]·0.75
    let dev = candle_core::Device::Cpu;
    let a = Tensor::new(&[[[0.25f64], [0.5]]], &dev)?;
    let v = Tensor::new(&[[[1.0f64, 2.0]]], &dev)?;
    let w = Tensor::new(&[[4.0f64], [-8.0]], &dev)?;
    let r = vlad_residuals(&a, &v, &w)?;
    assert_eq!(r.dims(), [1, 2, 1]);
    assert_eq!(r.flatten_all()?.to_vec1::<f64>()?, vec![-2.0, 8.0]);
    for dtype in [DType::F64, DType::F32] {
        for (b, n, k, c) in [(28usize, 20usize, 64usize, 64usize), (2, 3, 5, 7)] {
            let mut g = rng(b as u64);
            let a = uniform(&mut g, &[b, n, k], dtype)?;
            let v = uniform(&mut g, &[b, k, c], dtype)?;
            let w = uniform(&mut g, &[c, k], dtype)?;
            agree(
                &[a, v, w],
                &|t| vlad_residuals(&t[0], &t[1], &t[2]),
                &|t| chain_residuals(&t[0], &t[1], &t[2]),
                &format!("vlad residuals {b}×{n}×{k}×{c}"),
            )?;
        }
    }
    Ok(())
}

/// Output and gradients of the four ops chained as in NetVLAD, as bit patterns.
fn head_bits(seed: u64) -> Result<Vec<u64>> {
    let mut g = rng(seed);
    let x = var(&mut g, &[28, 20, 64], DType::F32)?;
    let w1 = var(&mut g, &[64, 64], DType::F32)?;
    let w2 = var(&mut g, &[64, 64], DType::F32)?;
    let (gamma, beta) = (
        var(&mut g, &[64], DType::F32)?,
        var(&mut g, &[64], DType::F32)?,
    );
    let xn = l2_normalize(x.as_tensor(), 2, 1e-12)?;
    let act = xn.reshape((560, 64))?.matmul(w1.as_tensor())?;
    let act = batch_norm_train(&act, gamma.as_tensor(), beta.as_tensor(), 1e-5)?.0;
    let act = softmax_last_dim(&act.reshape((28, 20, 64))?)?;
    let v = act.transpose(1, 2)?.contiguous()?.matmul(&xn)?;
    let r = vlad_residuals(&act, &v, w2.as_tensor())?;
    let out = l2_normalize(&l2_normalize(&r, 1, 1e-12)?.reshape((28, 4096))?, 1, 1e-12)?;
    let grads = weighted_sum(&out, 5)?.backward()?;
    let mut bits: Vec<u64> = to_vec(&out)?.iter().map(|v| v.to_bits()).collect();
    for t in [&x, &w1, &w2, &gamma, &beta] {
        let gt = grads.get(t.as_tensor()).expect("gradient");
        bits.extend(to_vec(gt)?.iter().map(|v| v.to_bits()));
    }
    Ok(bits)
}

#[test]
fn the_same_bits_on_one_thread_and_on_three() -> Result<()> {
    let pool = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    let one = pool(1).install(|| head_bits(3))?;
    let three = pool(3).install(|| head_bits(3))?;
    assert_eq!(one.len(), three.len());
    assert!(one == three, "a thread count changed the head's bits");
    Ok(())
}

#[test]
fn shape_errors_name_the_operands() {
    let dev = candle_core::Device::Cpu;
    let x = Tensor::zeros((4, 3), DType::F32, &dev).unwrap();
    let bad = Tensor::zeros(2, DType::F32, &dev).unwrap();
    let ok = Tensor::zeros(3, DType::F32, &dev).unwrap();
    let e = batch_norm_train(&x, &bad, &ok, 1e-5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("weight [2]"), "{e}");
    let e = l2_normalize(&x, 2, 1e-12).unwrap_err().to_string();
    assert!(e.contains("dim 2 out of range"), "{e}");
    let a = Tensor::zeros((1, 2, 3), DType::F32, &dev).unwrap();
    let v = Tensor::zeros((1, 4, 5), DType::F32, &dev).unwrap();
    let e = vlad_residuals(&a, &v, &x).unwrap_err().to_string();
    assert!(e.contains("do not fit"), "{e}");
}
