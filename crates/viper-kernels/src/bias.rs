//! Per-channel bias (+ ReLU) as candle custom ops. The backward never needs the input: the ReLU
//! mask comes from the output (`y > 0`), and the bias gradient is one channel-sum pass.
//!
//! Tensors are `[N, C, ...]` (channel axis 1, any trailing spatial axes).

use crate::conv::by_float_dtype;
use crate::storage::contiguous_slice;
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
        let dx = if self.relu {
            y.apply_op2_no_bwd(&dy, &ReluMaskOp)?
        } else {
            dy
        };
        let db = dx.apply_op1_no_bwd(&ChannelSumOp)?.reshape(b.shape())?;
        Ok((Some(dx), Some(db)))
    }
}

/// `dx = dy · [y > 0]` from `(y, dy)`.
pub(crate) struct ReluMaskOp;

impl CustomOp2 for ReluMaskOp {
    fn name(&self) -> &'static str {
        "viper-relu-mask"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.dims() != l2.dims() {
            candle_core::bail!(
                "relu backward: output {:?} vs gradient {:?}",
                l1.dims(),
                l2.dims()
            )
        }
        by_float_dtype!(s1, s2, self.name(), |T| {
            let y = contiguous_slice::<T>(s1, l1, "relu output")?;
            let dy = contiguous_slice::<T>(s2, l2, "relu output gradient")?;
            let zero = T::from_f64(0.0);
            let mut dx = vec![zero; y.len()];
            const CHUNK: usize = 1 << 14;
            dx.par_chunks_mut(CHUNK)
                .zip(y.par_chunks(CHUNK).zip(dy.par_chunks(CHUNK)))
                .for_each(|(d, (y, g))| {
                    d.iter_mut().zip(y.iter().zip(g)).for_each(|(d, (&y, &g))| {
                        *d = if y > zero { g } else { zero };
                    })
                });
            (dx, l1.shape().clone())
        })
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
