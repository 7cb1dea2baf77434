//! NetVLAD's residual sum as one op: `r[b, c, k] = Σₙ a[b,n,k]·x[b,n,c] − c_k[c]·Σₙ a[b,n,k]`,
//! given the soft-assignment product `v = aᵀx` (B×K×C), computed by a batched matmul.
//!
//! Why: candle spells the second term as a keep-dim sum, a broadcast product with the centroids
//! and a transposed subtraction; their backward sums the broadcast operands' gradients with
//! its generic strided reduction, single-threaded (see `normalize`). Here the forward is one
//! pass that also transposes `v` to NetVLADLoupe's C-major layout, and the backward one pass
//! per operand.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::custom_op_applies;
use crate::storage::{contiguous_slice, with_cpu_slices};

/// `r[b, c, k] = v[b, k, c] − w[c, k]·Σₙ a[b, n, k]` for soft assignments `a` (B×N×K), their
/// product with the features `v = aᵀx` (B×K×C) and centroids `w` (C×K, NetVLADLoupe's
/// `cluster_weights2` without its leading 1): B×C×K, differentiable in all three.
pub fn vlad_residuals(a: &Tensor, v: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (b, _n, k) = a.dims3()?;
    let (bv, kv, c) = v.dims3()?;
    if bv != b || kv != k || w.dims() != [c, k] {
        candle_core::bail!(
            "vlad_residuals: assignments {:?}, product {:?} and centroids {:?} do not fit \
             (want B×N×K, B×K×C, C×K)",
            a.dims(),
            v.dims(),
            w.dims()
        );
    }
    if !custom_op_applies(a, &[v, w]) {
        let mass = a.sum_keepdim(1)?.broadcast_mul(&w.unsqueeze(0)?)?; // B×C×K
        return v.transpose(1, 2)? - mass;
    }
    a.contiguous()?
        .apply_op3(&v.contiguous()?, &w.contiguous()?, VladResiduals)
}

struct VladResiduals;

/// `Σₙ a[b, n, k]` (B×K), rows added in order.
fn masses<T: WithDType>(a: &[T], b: usize, k: usize) -> Vec<T> {
    let n = a.len() / (b * k);
    let mut s = vec![T::from_f64(0.0); b * k];
    for (bi, out) in s.chunks_exact_mut(k).enumerate() {
        for row in a[bi * n * k..(bi + 1) * n * k].chunks_exact(k) {
            for (o, &x) in out.iter_mut().zip(row) {
                *o += x;
            }
        }
    }
    s
}

impl CustomOp3 for VladResiduals {
    fn name(&self) -> &'static str {
        "viper-vlad-residuals"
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
        fn run<T: WithDType>(a: &[T], v: &[T], w: &[T], b: usize, k: usize, c: usize) -> Vec<T> {
            let s = masses(a, b, k);
            let mut r = vec![T::from_f64(0.0); b * c * k];
            r.par_chunks_mut(c * k).enumerate().for_each(|(bi, out)| {
                let (vb, sb) = (&v[bi * k * c..(bi + 1) * k * c], &s[bi * k..(bi + 1) * k]);
                for (ci, orow) in out.chunks_exact_mut(k).enumerate() {
                    let wrow = &w[ci * k..(ci + 1) * k];
                    for ki in 0..k {
                        orow[ki] = vb[ki * c + ci] - wrow[ki] * sb[ki];
                    }
                }
            });
            r
        }
        let (b, _, k) = l1.shape().dims3()?;
        let (_, _, c) = l2.shape().dims3()?;
        let out = by_dtype!(s1, |T| {
            T::to_cpu_storage_owned(run(
                contiguous_slice::<T>(s1, l1, "assignments")?,
                contiguous_slice::<T>(s2, l2, "product")?,
                contiguous_slice::<T>(s3, l3, "centroids")?,
                b,
                k,
                c,
            ))
        });
        Ok((out, Shape::from((b, c, k))))
    }

    /// `dv[b,k,c] = dr[b,c,k]`; `da[b,n,k] = −Σ_c dr[b,c,k]·w[c,k]` (the same for every n);
    /// `dw[c,k] = −Σ_b dr[b,c,k]·Σₙ a[b,n,k]`.
    fn bwd(
        &self,
        a: &Tensor,
        v: &Tensor,
        w: &Tensor,
        _r: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        struct Grads<T> {
            da: Vec<T>,
            dv: Vec<T>,
            dw: Vec<T>,
        }
        fn run<T: WithDType>(a: &[T], w: &[T], dr: &[T], b: usize, n: usize, k: usize) -> Grads<T> {
            let c = w.len() / k;
            let zero = T::from_f64(0.0);
            let s = masses(a, b, k);
            let mut dv = vec![zero; b * k * c];
            let mut ds = vec![zero; b * k];
            dv.par_chunks_mut(k * c)
                .zip(ds.par_chunks_mut(k))
                .enumerate()
                .for_each(|(bi, (dvb, dsb))| {
                    let drb = &dr[bi * c * k..(bi + 1) * c * k];
                    for (ci, drow) in drb.chunks_exact(k).enumerate() {
                        let wrow = &w[ci * k..(ci + 1) * k];
                        for ki in 0..k {
                            dvb[ki * c + ci] = drow[ki];
                            dsb[ki] -= drow[ki] * wrow[ki];
                        }
                    }
                });
            let mut dw = vec![zero; c * k];
            for bi in 0..b {
                let (drb, sb) = (&dr[bi * c * k..(bi + 1) * c * k], &s[bi * k..(bi + 1) * k]);
                for (dwrow, drow) in dw.chunks_exact_mut(k).zip(drb.chunks_exact(k)) {
                    for ki in 0..k {
                        dwrow[ki] -= drow[ki] * sb[ki];
                    }
                }
            }
            let mut da = vec![zero; b * n * k];
            for (bi, dab) in da.chunks_exact_mut(n * k).enumerate() {
                for row in dab.chunks_exact_mut(k) {
                    row.copy_from_slice(&ds[bi * k..(bi + 1) * k]);
                }
            }
            Grads { da, dv, dw }
        }
        fn tensors<T: WithDType>(
            a: &Tensor,
            v: &Tensor,
            w: &Tensor,
            grad: &Tensor,
        ) -> Result<(Tensor, Tensor, Tensor)> {
            let (b, n, k) = a.dims3()?;
            let g = with_cpu_slices::<T, _, 3>(
                [a, w, grad],
                ["assignments", "centroids", "dr"],
                |[a, w, dr]| run(a, w, dr, b, n, k),
            )?;
            let dev = a.device();
            Ok((
                Tensor::from_vec(g.da, a.shape(), dev)?,
                Tensor::from_vec(g.dv, v.shape(), dev)?,
                Tensor::from_vec(g.dw, w.shape(), dev)?,
            ))
        }
        let grad = grad.contiguous()?;
        let (da, dv, dw) = by_dtype!(a, |T| tensors::<T>(a, v, w, &grad)?);
        Ok((Some(da), Some(dv), Some(dw)))
    }
}
