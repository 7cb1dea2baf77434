//! Per-channel bias (+ ReLU) as candle custom ops. The backward never needs the input: the ReLU
//! mask comes from the output (`y > 0`), and the bias gradient is one channel-sum pass.
//!
//! Tensors are `[N, C, ...]` (channel axis 1, any trailing spatial axes).

use crate::conv::by_float_dtype;
use crate::storage::{contiguous_slice, with_cpu_slices};
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType,
};
use rayon::prelude::*;

/// `(N, C, spatial size)` of a channel-first tensor.
fn split_dims(dims: &[usize], what: &str) -> Result<(usize, usize, usize)> {
    match dims {
        [n, c, rest @ ..] => Ok((*n, *c, rest.iter().product())),
        _ => candle_core::bail!("{what}: expected at least [N, C], got shape {dims:?}"),
    }
}

/// `y = x + b[c]`, then `max(·, 0)` when `relu`.
pub(crate) struct BiasActOp {
    pub relu: bool,
}

fn bias_act<T: WithDType>(x: &[T], b: &[T], c: usize, plane: usize, relu: bool) -> Vec<T> {
    let zero = T::from_f64(0.0);
    let mut y = vec![zero; x.len()];
    if plane == 0 || c == 0 {
        return y;
    }
    y.par_chunks_mut(plane)
        .zip(x.par_chunks(plane))
        .enumerate()
        .for_each(|(p, (yp, xp))| {
            let bias = b[p % c];
            if relu {
                yp.iter_mut().zip(xp).for_each(|(y, &x)| {
                    let v = x + bias;
                    *y = if v > zero { v } else { zero };
                });
            } else {
                yp.iter_mut().zip(xp).for_each(|(y, &x)| *y = x + bias);
            }
        });
    y
}

impl CustomOp2 for BiasActOp {
    fn name(&self) -> &'static str {
        if self.relu {
            "viper-bias-relu"
        } else {
            "viper-bias-add"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c, plane) = split_dims(l1.dims(), self.name())?;
        if l2.shape().elem_count() != c {
            candle_core::bail!(
                "{}: bias has shape {:?}, expected {c} values",
                self.name(),
                l2.dims()
            )
        }
        by_float_dtype!(s1, s2, self.name(), |T| {
            let x = contiguous_slice::<T>(s1, l1, "input")?;
            let b = contiguous_slice::<T>(s2, l2, "bias")?;
            (bias_act(x, b, c, plane, self.relu), l1.shape().clone())
        })
    }

    fn bwd(
        &self,
        _x: &Tensor,
        b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        if self.relu {
            let (dx, db) = relu_mask_and_bias_grad(y, &dy)?;
            return Ok((Some(dx), Some(db.reshape(b.shape())?)));
        }
        let db = dy.apply_op1_no_bwd(&ChannelSumOp)?.reshape(b.shape())?;
        Ok((Some(dy), Some(db)))
    }
}

/// `db[c] = Σ_{n, spatial} dx[n, c, ...]`, accumulated in f64.
pub(crate) struct ChannelSumOp;

impl CustomOp1 for ChannelSumOp {
    fn name(&self) -> &'static str {
        "viper-channel-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, plane) = split_dims(l.dims(), self.name())?;
        by_float_dtype!(s, s, self.name(), |T| {
            let dx = contiguous_slice::<T>(s, l, "bias gradient input")?;
            let sums: Vec<T> = (0..c)
                .into_par_iter()
                .map(|ch| {
                    let total: f64 = (0..n)
                        .map(|i| {
                            let start = (i * c + ch) * plane;
                            dx[start..start + plane]
                                .iter()
                                .map(|v| v.to_f64())
                                .sum::<f64>()
                        })
                        .sum();
                    T::from_f64(total)
                })
                .collect();
            (sums, Shape::from(c))
        })
    }
}

/// The backward of `relu(z)` with `z = … + b[c]`, in one pass over `y` and `dy`:
/// `dz = dy · [y > 0]` and `db[c] = Σ_{n, spatial} dz[n, c, ...]` (per-plane sums in f64, added
/// in plane order). `y` and `dy` are `[N, C, ...]`; `db` has `C` values.
pub(crate) fn relu_mask_and_bias_grad(y: &Tensor, dy: &Tensor) -> Result<(Tensor, Tensor)> {
    let (y, dy) = (y.contiguous()?, dy.contiguous()?);
    if y.dims() != dy.dims() {
        candle_core::bail!(
            "relu backward: output {:?} vs gradient {:?}",
            y.dims(),
            dy.dims()
        )
    }
    let dims = split_dims(y.dims(), "relu backward")?;
    fn masked<T: WithDType>(
        y: &Tensor,
        dy: &Tensor,
        dims: (usize, usize, usize),
    ) -> Result<(Tensor, Tensor)> {
        let names = ["relu output", "relu output gradient"];
        let (dz, sums) = with_cpu_slices::<T, _, 2>([y, dy], names, |[ys, dys]| {
            relu_mask_and_channel_sums(ys, dys, dims)
        })?;
        let db: Vec<T> = sums.into_iter().map(T::from_f64).collect();
        Ok((
            Tensor::from_vec(dz, y.shape(), y.device())?,
            Tensor::from_vec(db, dims.1, y.device())?,
        ))
    }
    match y.dtype() {
        DType::F32 => masked::<f32>(&y, &dy, dims),
        DType::F64 => masked::<f64>(&y, &dy, dims),
        other => candle_core::bail!("relu backward: unsupported {other:?} (f32/f64 only)"),
    }
}

/// `dz = dy · [y > 0]` and `Σ_{n, spatial} dz[n, c, ...]` per channel (per-plane sums in f64,
/// added in plane order), in one pass; `dims` is `(N, C, spatial size)`.
pub(crate) fn relu_mask_and_channel_sums<T: WithDType>(
    y: &[T],
    dy: &[T],
    (n, c, plane): (usize, usize, usize),
) -> (Vec<T>, Vec<f64>) {
    let zero = T::from_f64(0.0);
    let mut dz = vec![zero; y.len()];
    let mut sums = vec![0.0f64; n * c];
    if plane > 0 {
        dz.par_chunks_mut(plane)
            .zip(y.par_chunks(plane).zip(dy.par_chunks(plane)))
            .zip(sums.par_iter_mut())
            .for_each(|((d, (y, g)), sum)| {
                let mut acc = 0.0f64;
                for (d, (&y, &g)) in d.iter_mut().zip(y.iter().zip(g)) {
                    let v = if y > zero { g } else { zero };
                    *d = v;
                    acc += v.to_f64();
                }
                *sum = acc;
            });
    }
    let per_channel = (0..c)
        .map(|ch| (0..n).map(|i| sums[i * c + ch]).sum())
        .collect();
    (dz, per_channel)
}
