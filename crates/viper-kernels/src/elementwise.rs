//! Fused elementwise passes over parameter-sized tensors: the anchoring penalty `Σ Ω(θ − θ*)²`
//! with its gradient, the running mean of an importance, and the heavy-ball SGD update.
//!
//! Why: candle runs each of these as a chain of separate ops, and its backward pass adds more
//! (a zero-filled tensor and an add for every operand, even for the constants θ* and Ω). For
//! the `cpu` profile's NetVLAD projection (1 M weights) the penalty's backward alone was about
//! 20 full passes. Each function here is one pass (the penalty's value two).
//!
//! **Same rounding:** every function computes, element by element, exactly the f32/f64
//! operations of the candle chain it replaces, in the same order, including candle's
//! `x · mul + add` for a scalar multiply and its `0 + x` when a gradient is first stored. The
//! sum of the penalty is taken by candle's own `sum_all` over the materialised terms. So a run
//! gives the same bits with or without these passes (`tests/elementwise.rs` compares them).
//!
//! On another device or dtype, or for strided tensors, each function runs the candle chain.

use candle_core::{
    CpuStorage, CustomOp1, InplaceOp2, Layout, Result, Shape, Tensor, Var, WithDType,
};
use rayon::prelude::*;

use crate::storage::{contiguous_slice, with_cpu_slices};
use crate::{uses_custom_kernels, Float};

/// Elements per rayon task: large enough that a task's cost dwarfs its scheduling.
const CHUNK: usize = 1 << 15;

/// Whether the fused CPU pass applies: every tensor on the CPU, contiguous, of one float dtype
/// and of one shape.
fn fused_applies(tensors: &[&Tensor]) -> bool {
    let first = tensors[0];
    tensors.iter().all(|t| {
        uses_custom_kernels(t)
            && t.is_contiguous()
            && t.dtype() == first.dtype()
            && t.shape() == first.shape()
    })
}

/// `f(a[i], b[i])` for every element, in parallel chunks.
fn par_map2<T: WithDType>(a: &[T], b: &[T], f: impl Fn(T, T) -> T + Sync + Copy) -> Vec<T> {
    let mut out = vec![T::from_f64(0.0); a.len()];
    out.par_chunks_mut(CHUNK)
        .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
        .for_each(|(o, (a, b))| map_chunk2(o, a, b, f));
    out
}

/// `f(a[i], b[i], c[i])` for every element, in parallel chunks.
fn par_map3<T: WithDType>(
    a: &[T],
    b: &[T],
    c: &[T],
    f: impl Fn(T, T, T) -> T + Sync + Copy,
) -> Vec<T> {
    let mut out = vec![T::from_f64(0.0); a.len()];
    out.par_chunks_mut(CHUNK)
        .zip(
            a.par_chunks(CHUNK)
                .zip(b.par_chunks(CHUNK))
                .zip(c.par_chunks(CHUNK)),
        )
        .for_each(|(o, ((a, b), c))| map_chunk3(o, a, b, c, f));
    out
}

// One chunk in a function of its own, `f` by value: distinct slice arguments and a local copy
// of the closure's constants are what let the loop vectorise (inside rayon's plumbing it stayed
// scalar, reloading every constant each element).
#[inline(never)]
fn map_chunk2<T: Copy>(o: &mut [T], a: &[T], b: &[T], f: impl Fn(T, T) -> T) {
    let n = o.len();
    let (a, b) = (&a[..n], &b[..n]);
    for i in 0..n {
        o[i] = f(a[i], b[i]);
    }
}

#[inline(never)]
fn map_chunk3<T: Copy>(o: &mut [T], a: &[T], b: &[T], c: &[T], f: impl Fn(T, T, T) -> T) {
    let n = o.len();
    let (a, b, c) = (&a[..n], &b[..n], &c[..n]);
    for i in 0..n {
        o[i] = f(a[i], b[i], c[i]);
    }
}

#[inline(never)]
fn sub_scaled_chunk<T: WithDType>(p: &mut [T], d: &[T], lr: T, zero: T) {
    let n = p.len();
    let d = &d[..n];
    for i in 0..n {
        p[i] -= d[i] * lr + zero;
    }
}

/// `Σ Ω ⊙ (θ − θ*)²` over all elements, a scalar differentiable in `theta` only (`star` and
/// `omega` are constants): the value and gradient of candle's
/// `(theta − star).sqr().mul(omega).sum_all()`, bit for bit.
pub fn anchored_square_sum(theta: &Tensor, star: &Tensor, omega: &Tensor) -> Result<Tensor> {
    if !fused_applies(&[theta, star, omega]) {
        return (theta - star)?.sqr()?.mul(omega)?.sum_all();
    }
    theta.apply_op1(AnchoredSquareSum {
        star: star.detach(),
        omega: omega.detach(),
    })
}

struct AnchoredSquareSum {
    star: Tensor,
    omega: Tensor,
}

impl CustomOp1 for AnchoredSquareSum {
    fn name(&self) -> &'static str {
        "viper-anchored-square-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn terms<T: WithDType>(theta: &[T], star: &Tensor, omega: &Tensor) -> Result<Vec<T>> {
            with_cpu_slices::<T, _, 2>([star, omega], ["θ*", "Ω"], |[star, omega]| {
                par_map3(theta, star, omega, move |theta, star, omega| {
                    let d = theta - star;
                    (d * d) * omega
                })
            })
        }
        // candle's own reduction over the terms, so the sum is added in its order
        let terms = by_dtype!(self.star, |T| {
            let theta = contiguous_slice::<T>(s, l, "θ")?;
            Tensor::from_vec(
                terms(theta, &self.star, &self.omega)?,
                l.shape(),
                &candle_core::Device::Cpu,
            )?
        });
        let sum = terms.sum_all()?;
        let (storage, _) = sum.storage_and_layout();
        let candle_core::Storage::Cpu(cpu) = &*storage else {
            candle_core::bail!("viper-kernels: the penalty sum left the CPU")
        };
        Ok((cpu.clone(), Shape::from(())))
    }

    fn bwd(&self, theta: &Tensor, _sum: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        fn gradient<T: WithDType>(
            theta: &Tensor,
            star: &Tensor,
            omega: &Tensor,
            upstream: T,
        ) -> Result<Tensor> {
            let zero = T::from_f64(0.0);
            let two = T::from_f64(2.0);
            // candle: the sum's backward stores 0 + (0 + u) (reshape, then broadcast), the
            // product's 0 + u·Ω, the square's 0 + ((d · that) · 2 + 0)
            let u = zero + (zero + upstream);
            let g = with_cpu_slices::<T, _, 3>(
                [theta, star, omega],
                ["θ", "θ*", "Ω"],
                |[theta, star, omega]| {
                    par_map3(theta, star, omega, move |theta, star, omega| {
                        let d = theta - star;
                        zero + ((d * (zero + u * omega)) * two + zero)
                    })
                },
            )?;
            Tensor::from_vec(g, theta.shape(), theta.device())
        }
        let g = by_dtype!(theta, |T| {
            let u = grad
                .to_dtype(theta.dtype())?
                .flatten_all()?
                .to_vec1::<T>()?;
            let [u] = u[..] else {
                candle_core::bail!("anchored square sum: upstream gradient is not a scalar")
            };
            gradient::<T>(theta, &self.star, &self.omega, u)?
        });
        Ok(Some(g))
    }
}

/// What a sample becomes before it enters [`running_mean`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleMap {
    /// `|x|`.
    Abs,
    /// `x²`.
    Square,
}

/// `(mean · seen + f(sample)) / (seen + count)` elementwise, a new detached tensor: candle's
/// `((mean * seen) + f(sample)) / (seen + count)` (each scalar product `x · k + 0`), bit for bit.
pub fn running_mean(
    mean: &Tensor,
    sample: &Tensor,
    map: SampleMap,
    seen: f64,
    count: f64,
) -> Result<Tensor> {
    let total = seen + count;
    if !fused_applies(&[mean, sample]) {
        let sample = sample.detach();
        let mapped = match map {
            SampleMap::Abs => sample.abs()?,
            SampleMap::Square => sample.sqr()?,
        };
        return Ok((((mean * seen)? + mapped)? / total)?.detach());
    }
    by_dtype!(mean, |T| {
        let (zero, seen, scale) = (
            T::from_f64(0.0),
            T::from_f64(seen),
            T::from_f64(1.0 / total),
        );
        let out = with_cpu_slices::<T, _, 2>([mean, sample], ["mean", "sample"], |[m, x]| {
            par_map2(m, x, move |m, x| {
                let mapped = match map {
                    SampleMap::Abs => Float::abs(x),
                    SampleMap::Square => x * x,
                };
                ((m * seen + zero) + mapped) * scale + zero
            })
        })?;
        Tensor::from_vec(out, mean.shape(), mean.device())
    })
}

/// The heavy-ball buffer `buffer · momentum + grad · grad_factor` (PyTorch SGD's
/// `μ·buf + (1 − dampening)·g`), a new detached tensor; candle's
/// `(buffer * momentum) + (grad * grad_factor)` bit for bit.
pub fn heavy_ball_buffer(
    buffer: &Tensor,
    grad: &Tensor,
    momentum: f64,
    grad_factor: f64,
) -> Result<Tensor> {
    if !fused_applies(&[buffer, grad]) {
        return Ok(((buffer * momentum)? + (grad * grad_factor)?)?.detach());
    }
    by_dtype!(buffer, |T| {
        let (zero, m, k) = (
            T::from_f64(0.0),
            T::from_f64(momentum),
            T::from_f64(grad_factor),
        );
        let out = with_cpu_slices::<T, _, 2>([buffer, grad], ["buffer", "gradient"], |[b, g]| {
            par_map2(b, g, move |b, g| (b * m + zero) + (g * k + zero))
        })?;
        Tensor::from_vec(out, buffer.shape(), buffer.device())
    })
}

/// `param ← param − direction · lr`, in place in the variable's storage (as `Var::set`
/// writes): candle's `param.set(&param.sub(&(direction * lr))?)` bit for bit.
pub fn sub_scaled_in_place(param: &Var, direction: &Tensor, lr: f64) -> Result<()> {
    if !fused_applies(&[param.as_tensor(), direction]) {
        return param.set(&param.sub(&(direction * lr)?)?);
    }
    param.as_tensor().inplace_op2(direction, &SubScaled { lr })
}

struct SubScaled {
    lr: f64,
}

impl InplaceOp2 for SubScaled {
    fn name(&self) -> &'static str {
        "viper-sub-scaled"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dst_l: &Layout,
        src: &CpuStorage,
        src_l: &Layout,
    ) -> Result<()> {
        fn run<T: WithDType>(p: &mut [T], d: &[T], lr: f64) {
            let (zero, lr) = (T::from_f64(0.0), T::from_f64(lr));
            p.par_chunks_mut(CHUNK)
                .zip(d.par_chunks(CHUNK))
                .for_each(|(p, d)| sub_scaled_chunk(p, d, lr, zero));
        }
        match dst {
            CpuStorage::F32(p) => run(
                contiguous_mut(p, dst_l)?,
                contiguous_slice::<f32>(src, src_l, "direction")?,
                self.lr,
            ),
            CpuStorage::F64(p) => run(
                contiguous_mut(p, dst_l)?,
                contiguous_slice::<f64>(src, src_l, "direction")?,
                self.lr,
            ),
            other => candle_core::bail!(
                "viper-sub-scaled: unsupported {:?}",
                candle_core::backend::BackendStorage::dtype(other)
            ),
        }
        Ok(())
    }
}

/// The contiguous part of a mutable storage slice that `layout` describes.
fn contiguous_mut<'a, T>(data: &'a mut [T], layout: &Layout) -> Result<&'a mut [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&mut data[start..end]),
        None => candle_core::bail!("viper-kernels: the updated tensor must be contiguous"),
    }
}
