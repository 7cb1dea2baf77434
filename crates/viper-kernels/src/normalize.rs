//! Fused normalisations of the NetVLAD head, each one custom op with a hand-written backward:
//! L2 normalisation along a dimension, softmax over the last dimension, and BatchNorm1d with
//! batch statistics.
//!
//! Why: candle builds each from 4–8 elementwise and reduction ops, and its backward adds more.
//! Every reduction over a non-last dimension (the intra-normalisation's norms over C,
//! BatchNorm's statistics over the batch) and every broadcast operand's gradient goes through
//! candle's generic strided reduction, one index division per element: on the `cpu` profile's
//! head (28 images, 64 clusters × 64 channels) that loop was a quarter of the forward and
//! backward time, and none of it ran on more than one thread. Here each op reads its input
//! once or twice, sums with unit-stride inner loops, and spreads rows over the rayon pool.
//!
//! The formulas are PyTorch's (`F.normalize`, `softmax`, `batch_norm` in train mode), so the
//! values agree with the candle chains to rounding, not bit for bit (`tests/normalize.rs`).
//! A fixed thread count still gives the same bits: each row is reduced in one fixed order,
//! whatever thread runs it. On another device or dtype the functions run the candle chain.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::storage::{contiguous_slice, with_cpu_slices};
use crate::{custom_op_applies, uses_custom_kernels, Float};

/// Elements per rayon task (as in the elementwise passes).
const CHUNK: usize = 1 << 14;

/// Splits a tensor of `dims` around `dim` into (outer, n, inner): element (o, i, j) sits at
/// `(o·n + i)·inner + j`.
fn split_at_dim(dims: &[usize], dim: usize) -> (usize, usize, usize) {
    let outer = dims[..dim].iter().product();
    let inner = dims[dim + 1..].iter().product();
    (outer, dims[dim], inner)
}

/// `Σ a[i]·b[i]` in eight interleaved partial sums (so the loop vectorises), then added in a
/// fixed order: the same bits on every run.
fn dot<T: Float>(a: &[T], b: &[T]) -> T {
    let zero = T::from_f64(0.0);
    let mut acc = [zero; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = zero;
    for (&x, &y) in ar.iter().zip(br) {
        tail += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Runs `f(block_index, block)` over the `block`-element blocks of `out`, in parallel tasks of
/// about [`CHUNK`] elements (one task when the whole tensor is smaller).
fn for_blocks<T: Send>(out: &mut [T], block: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    if block == 0 {
        return;
    }
    let per_task = (CHUNK / block).max(1);
    out.par_chunks_mut(per_task * block)
        .enumerate()
        .for_each(|(t, chunk)| {
            for (b, blk) in chunk.chunks_mut(block).enumerate() {
                f(t * per_task + b, blk);
            }
        });
}

// ---------------------------------------------------------------------------------------------
// L2 normalisation
// ---------------------------------------------------------------------------------------------

/// `x / max(‖x‖₂, eps)` along `dim` (PyTorch's `F.normalize(x, dim=dim, eps=eps)`),
/// differentiable in `x`.
pub fn l2_normalize(x: &Tensor, dim: usize, eps: f64) -> Result<Tensor> {
    if dim >= x.rank() {
        candle_core::bail!(
            "l2_normalize: dim {dim} out of range for shape {:?}",
            x.shape()
        );
    }
    if !uses_custom_kernels(x) {
        let n = x.sqr()?.sum_keepdim(dim)?.sqrt()?.maximum(eps)?;
        return x.broadcast_div(&n);
    }
    x.contiguous()?.apply_op1(L2Normalize { dim, eps })
}

struct L2Normalize {
    dim: usize,
    eps: f64,
}

/// The clamped norms of each (outer, ·, inner) fibre of `x`, outer-major.
fn fibre_norms<T: Float>(x: &[T], (outer, n, inner): (usize, usize, usize), eps: T) -> Vec<T> {
    let mut norms = vec![T::from_f64(0.0); outer * inner];
    for_blocks(&mut norms, inner, |o, acc| {
        let block = &x[o * n * inner..(o + 1) * n * inner];
        if inner == 1 {
            acc[0] = dot(block, block);
        } else {
            for row in block.chunks_exact(inner) {
                for (a, &v) in acc.iter_mut().zip(row) {
                    *a += v * v;
                }
            }
        }
        for a in acc.iter_mut() {
            let norm = a.sqrt();
            *a = if norm > eps { norm } else { eps };
        }
    });
    norms
}

impl CustomOp1 for L2Normalize {
    fn name(&self) -> &'static str {
        "viper-l2-normalize"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Float>(x: &[T], split: (usize, usize, usize), eps: T) -> Vec<T> {
            let (_, n, inner) = split;
            let norms = fibre_norms(x, split, eps);
            let mut y = vec![T::from_f64(0.0); x.len()];
            for_blocks(&mut y, n * inner, |o, out| {
                let xs = &x[o * n * inner..(o + 1) * n * inner];
                let norm = &norms[o * inner..(o + 1) * inner];
                if inner == 1 {
                    let m = norm[0];
                    for (y, &x) in out.iter_mut().zip(xs) {
                        *y = x / m;
                    }
                    return;
                }
                for (orow, xrow) in out.chunks_exact_mut(inner).zip(xs.chunks_exact(inner)) {
                    for ((y, &x), &m) in orow.iter_mut().zip(xrow).zip(norm) {
                        *y = x / m;
                    }
                }
            });
            y
        }
        let split = split_at_dim(l.dims(), self.dim);
        let out = by_dtype!(s, |T| {
            let x = contiguous_slice::<T>(s, l, "x")?;
            T::to_cpu_storage_owned(run(x, split, T::from_f64(self.eps)))
        });
        Ok((out, l.shape().clone()))
    }

    /// `dx = (dy − y·⟨dy, y⟩) / ‖x‖` along the fibre; `dy / eps` where the norm was clamped
    /// (the clamp's gradient is zero there, as in PyTorch).
    fn bwd(&self, x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        fn run<T: Float>(
            x: &[T],
            y: &[T],
            dy: &[T],
            split: (usize, usize, usize),
            eps: T,
        ) -> Vec<T> {
            let (_, n, inner) = split;
            let norms = fibre_norms(x, split, eps);
            let mut dx = vec![T::from_f64(0.0); x.len()];
            for_blocks(&mut dx, n * inner, |o, out| {
                let range = o * n * inner..(o + 1) * n * inner;
                let (ys, dys) = (&y[range.clone()], &dy[range]);
                let norm = &norms[o * inner..(o + 1) * inner];
                let mut dot = vec![T::from_f64(0.0); inner];
                if inner == 1 {
                    dot[0] = self::dot(ys, dys);
                } else {
                    for (yrow, drow) in ys.chunks_exact(inner).zip(dys.chunks_exact(inner)) {
                        for ((a, &y), &d) in dot.iter_mut().zip(yrow).zip(drow) {
                            *a += y * d;
                        }
                    }
                }
                for (j, a) in dot.iter_mut().enumerate() {
                    if norm[j] <= eps {
                        *a = T::from_f64(0.0);
                    }
                }
                if inner == 1 {
                    let (d, m) = (dot[0], norm[0]);
                    for ((o, &y), &g) in out.iter_mut().zip(ys).zip(dys) {
                        *o = (g - y * d) / m;
                    }
                    return;
                }
                for ((orow, yrow), drow) in out
                    .chunks_exact_mut(inner)
                    .zip(ys.chunks_exact(inner))
                    .zip(dys.chunks_exact(inner))
                {
                    for (j, o) in orow.iter_mut().enumerate() {
                        *o = (drow[j] - yrow[j] * dot[j]) / norm[j];
                    }
                }
            });
            dx
        }
        let split = split_at_dim(x.dims(), self.dim);
        let grad = grad.contiguous()?;
        let dx = by_dtype!(x, |T| {
            let v = with_cpu_slices::<T, _, 3>([x, y, &grad], ["x", "y", "dy"], |[x, y, dy]| {
                run(x, y, dy, split, T::from_f64(self.eps))
            })?;
            Tensor::from_vec(v, x.shape(), x.device())?
        });
        Ok(Some(dx))
    }
}

// ---------------------------------------------------------------------------------------------
// Softmax
// ---------------------------------------------------------------------------------------------

/// `exp(x − max) / Σ exp(x − max)` over the last dimension, differentiable in `x`.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.rank() == 0 {
        candle_core::bail!("softmax_last_dim: a scalar has no last dimension");
    }
    if !uses_custom_kernels(x) {
        let dim = x.rank() - 1;
        let max = x.max_keepdim(dim)?;
        let num = x.broadcast_sub(&max)?.exp()?;
        let den = num.sum_keepdim(dim)?;
        return num.broadcast_div(&den);
    }
    x.contiguous()?.apply_op1(SoftmaxLastDim)
}

struct SoftmaxLastDim;

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "viper-softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn run<T: Float>(x: &[T], k: usize) -> Vec<T> {
            let mut y = vec![T::from_f64(0.0); x.len()];
            for_blocks(&mut y, k, |r, out| {
                let row = &x[r * k..(r + 1) * k];
                let mut max = row[0];
                for &v in row {
                    if v > max {
                        max = v;
                    }
                }
                let mut sum = T::from_f64(0.0);
                for (o, &v) in out.iter_mut().zip(row) {
                    *o = (v - max).exp();
                    sum += *o;
                }
                for o in out.iter_mut() {
                    *o /= sum;
                }
            });
            y
        }
        let k = *l.dims().last().expect("rank checked");
        let out = by_dtype!(s, |T| {
            T::to_cpu_storage_owned(run(contiguous_slice::<T>(s, l, "x")?, k))
        });
        Ok((out, l.shape().clone()))
    }

    /// `dx = y ⊙ (dy − ⟨dy, y⟩)` per row.
    fn bwd(&self, x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        fn run<T: Float>(y: &[T], dy: &[T], k: usize) -> Vec<T> {
            let mut dx = vec![T::from_f64(0.0); y.len()];
            for_blocks(&mut dx, k, |r, out| {
                let (yr, dr) = (&y[r * k..(r + 1) * k], &dy[r * k..(r + 1) * k]);
                let mut dot = T::from_f64(0.0);
                for (&y, &d) in yr.iter().zip(dr) {
                    dot += y * d;
                }
                for ((o, &y), &d) in out.iter_mut().zip(yr).zip(dr) {
                    *o = y * (d - dot);
                }
            });
            dx
        }
        let k = *x.dims().last().expect("rank checked");
        let grad = grad.contiguous()?;
        let dx = by_dtype!(x, |T| {
            let v = with_cpu_slices::<T, _, 2>([y, &grad], ["y", "dy"], |[y, dy]| run(y, dy, k))?;
            Tensor::from_vec(v, x.shape(), x.device())?
        });
        Ok(Some(dx))
    }
}

// ---------------------------------------------------------------------------------------------
// BatchNorm with batch statistics
// ---------------------------------------------------------------------------------------------

/// Column means and biased variances of a contiguous N×C slice (two passes, rows in order).
fn column_stats<T: Float>(x: &[T], c: usize) -> (Vec<T>, Vec<T>) {
    let rows = x.len() / c;
    let inv = T::from_f64(1.0 / rows as f64);
    let mut mean = vec![T::from_f64(0.0); c];
    for row in x.chunks_exact(c) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += v;
        }
    }
    for m in mean.iter_mut() {
        *m *= inv;
    }
    let mut var = vec![T::from_f64(0.0); c];
    for row in x.chunks_exact(c) {
        for ((s, &v), &m) in var.iter_mut().zip(row).zip(&mean) {
            let d = v - m;
            *s += d * d;
        }
    }
    for s in var.iter_mut() {
        *s *= inv;
    }
    (mean, var)
}

/// BatchNorm1d in train mode over an (N, C) input: `γ (x − μ)/√(σ² + eps) + β` with the
/// batch's mean μ and biased variance σ², differentiable in `x`, `weight` (γ) and `bias` (β),
/// the statistics' dependence on `x` included. Returns the output and the detached μ and σ²
/// (C each), for the running estimates.
pub fn batch_norm_train(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (n, c) = x.dims2()?;
    if weight.dims() != [c] || bias.dims() != [c] {
        candle_core::bail!(
            "batch_norm_train: weight {:?} and bias {:?} must be [{c}] for input [{n}, {c}]",
            weight.dims(),
            bias.dims()
        );
    }
    if n == 0 {
        candle_core::bail!("batch_norm_train: empty batch");
    }
    if !custom_op_applies(x, &[weight, bias]) {
        let mean = x.mean_keepdim(0)?;
        let var = x.broadcast_sub(&mean)?.sqr()?.mean_keepdim(0)?;
        let y = x
            .broadcast_sub(&mean)?
            .broadcast_div(&(&var + eps)?.sqrt()?)?
            .broadcast_mul(weight)?
            .broadcast_add(bias)?;
        return Ok((y, mean.squeeze(0)?.detach(), var.squeeze(0)?.detach()));
    }
    let x = x.contiguous()?;
    let (mean, var) = by_dtype!(x, |T| {
        let (m, v) = with_cpu_slices::<T, _, 1>([&x], ["x"], |[x]| column_stats(x, c))?;
        (
            Tensor::from_vec(m, c, x.device())?,
            Tensor::from_vec(v, c, x.device())?,
        )
    });
    let y = x.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        BatchNormTrain {
            mean: mean.clone(),
            var: var.clone(),
            eps,
        },
    )?;
    Ok((y, mean, var))
}

struct BatchNormTrain {
    mean: Tensor,
    var: Tensor,
    eps: f64,
}

/// `1/√(σ² + eps)` per column.
fn inverse_std<T: Float>(var: &[T], eps: T) -> Vec<T> {
    var.iter()
        .map(|&v| T::from_f64(1.0) / (v + eps).sqrt())
        .collect()
}

impl CustomOp3 for BatchNormTrain {
    fn name(&self) -> &'static str {
        "viper-batch-norm-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn run<T: Float>(x: &[T], w: &[T], b: &[T], mean: &[T], var: &[T], eps: T) -> Vec<T> {
            let c = w.len();
            let rstd = inverse_std(var, eps);
            let mut y = vec![T::from_f64(0.0); x.len()];
            for_blocks(&mut y, c, |r, out| {
                let row = &x[r * c..(r + 1) * c];
                for j in 0..c {
                    out[j] = (row[j] - mean[j]) * rstd[j] * w[j] + b[j];
                }
            });
            y
        }
        let out = by_dtype!(self.mean, |T| {
            let (x, w, b) = (
                contiguous_slice::<T>(s1, l1, "x")?,
                contiguous_slice::<T>(s2, l2, "weight")?,
                contiguous_slice::<T>(s3, l3, "bias")?,
            );
            let eps = T::from_f64(self.eps);
            let y =
                with_cpu_slices::<T, _, 2>([&self.mean, &self.var], ["mean", "var"], |[m, v]| {
                    run(x, w, b, m, v, eps)
                })?;
            <T as WithDType>::to_cpu_storage_owned(y)
        });
        Ok((out, l1.shape().clone()))
    }

    /// With `x̂ = (x − μ)/σ` and `g = dy·γ`: `dx = (g − mean(g) − x̂·mean(g·x̂))/σ`,
    /// `dγ = Σ dy·x̂`, `dβ = Σ dy` (sums and means over the batch).
    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _bias: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        struct Grads<T> {
            dx: Vec<T>,
            dw: Vec<T>,
            db: Vec<T>,
        }
        fn run<T: Float>(x: &[T], w: &[T], dy: &[T], mean: &[T], var: &[T], eps: T) -> Grads<T> {
            let c = w.len();
            let rows = x.len() / c;
            let inv_n = T::from_f64(1.0 / rows as f64);
            let rstd = inverse_std(var, eps);
            let (mut dw, mut db) = (vec![T::from_f64(0.0); c], vec![T::from_f64(0.0); c]);
            for (xr, dr) in x.chunks_exact(c).zip(dy.chunks_exact(c)) {
                for j in 0..c {
                    let xhat = (xr[j] - mean[j]) * rstd[j];
                    dw[j] += dr[j] * xhat;
                    db[j] += dr[j];
                }
            }
            // mean(g) = γ·Σdy/N and mean(g·x̂) = γ·Σ(dy·x̂)/N
            let (mg, mgx): (Vec<T>, Vec<T>) = (0..c)
                .map(|j| (w[j] * db[j] * inv_n, w[j] * dw[j] * inv_n))
                .unzip();
            let mut dx = vec![T::from_f64(0.0); x.len()];
            for_blocks(&mut dx, c, |r, out| {
                let (xr, dr) = (&x[r * c..(r + 1) * c], &dy[r * c..(r + 1) * c]);
                for j in 0..c {
                    let xhat = (xr[j] - mean[j]) * rstd[j];
                    out[j] = (dr[j] * w[j] - mg[j] - xhat * mgx[j]) * rstd[j];
                }
            });
            Grads { dx, dw, db }
        }
        let (n, c) = x.dims2()?;
        let grad = grad.contiguous()?;
        let dev = x.device();
        let (dx, dw, db) = by_dtype!(x, |T| {
            let g = with_cpu_slices::<T, _, 5>(
                [x, weight, &grad, &self.mean, &self.var],
                ["x", "weight", "dy", "mean", "var"],
                |[x, w, dy, m, v]| run(x, w, dy, m, v, T::from_f64(self.eps)),
            )?;
            (
                Tensor::from_vec(g.dx, (n, c), dev)?,
                Tensor::from_vec(g.dw, c, dev)?,
                Tensor::from_vec(g.db, c, dev)?,
            )
        });
        Ok((Some(dx), Some(dw), Some(db)))
    }
}
