//! Small differentiable layers shared by the heads: Linear, BatchNorm (train/eval with
//! running statistics, PyTorch momentum 0.1) and a LayerNorm that passes gradients
//! (candle 0.11.1's fused one does not).

use crate::store::{pytorch_bias, pytorch_default};
use candle_core::{Result, Tensor, Var, D};
use candle_nn::{Init, VarBuilder};

/// Forward mode: training (BatchNorm uses and updates batch statistics) or evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Batch statistics, running statistics updated.
    Train,
    /// Running statistics.
    Eval,
}

/// `y = x Wᵀ + b` over the last dimension, PyTorch names `weight [out,in]`, `bias [out]`.
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// PyTorch-default initialised Linear(`c_in` → `c_out`).
    pub fn new(vb: VarBuilder, c_in: usize, c_out: usize, with_bias: bool) -> Result<Self> {
        let weight = vb.get_with_hints((c_out, c_in), "weight", pytorch_default(&[c_out, c_in]))?;
        let bias = if with_bias {
            Some(vb.get_with_hints(c_out, "bias", pytorch_bias(c_in))?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// Apply to `x` of shape (..., in).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let c_in = *dims.last().unwrap_or(&0);
        let rows = x.elem_count() / c_in.max(1);
        let y = x.reshape((rows, c_in))?.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = self.weight.dim(0)?;
        y.reshape(out)
    }
}

/// BatchNorm over the last dimension of an (N, C) input (BatchNorm1d), with PyTorch
/// semantics: biased batch variance to normalise, unbiased for the running estimate,
/// momentum 0.1, eps 1e-5.
pub struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    eps: f64,
    momentum: f64,
}

impl BatchNorm {
    /// BatchNorm1d(`c`) with weight 1, bias 0, running mean 0, running var 1.
    pub fn new(vb: VarBuilder, c: usize) -> Result<Self> {
        let weight = vb.get_with_hints(c, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(c, "bias", Init::Const(0.0))?;
        let rm = vb.get_with_hints(c, "running_mean", Init::Const(0.0))?;
        let rv = vb.get_with_hints(c, "running_var", Init::Const(1.0))?;
        // The store hands out its Vars' tensors; `from_tensor` of a variable is that same
        // Var, so BatchNorm can update the statistics in place.
        let running_mean = Var::from_tensor(&rm)?;
        let running_var = Var::from_tensor(&rv)?;
        Ok(Self {
            weight,
            bias,
            running_mean,
            running_var,
            eps: 1e-5,
            momentum: 0.1,
        })
    }

    /// Normalise `x` (N, C). In train mode the batch statistics come from one fused op
    /// ([`viper_kernels::normalize::batch_norm_train`]) whose backward includes their
    /// dependence on `x`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match mode {
            Mode::Train => {
                let n = x.dim(0)?;
                let (y, mean, var) = viper_kernels::normalize::batch_norm_train(
                    x,
                    &self.weight,
                    &self.bias,
                    self.eps,
                )?;
                // running = (1-m)·running + m·batch (unbiased variance), no gradient.
                let unbiased = if n > 1 {
                    (var * (n as f64 / (n - 1) as f64))?
                } else {
                    var
                };
                let rm = ((self.running_mean.as_tensor() * (1.0 - self.momentum))?
                    + (mean * self.momentum)?)?;
                let rv = ((self.running_var.as_tensor() * (1.0 - self.momentum))?
                    + (unbiased * self.momentum)?)?;
                self.running_mean.set(&rm)?;
                self.running_var.set(&rv)?;
                Ok(y)
            }
            Mode::Eval => {
                let mean = self.running_mean.as_tensor().unsqueeze(0)?;
                let var = self.running_var.as_tensor().unsqueeze(0)?;
                x.broadcast_sub(&mean)?
                    .broadcast_div(&(var + self.eps)?.sqrt()?)?
                    .broadcast_mul(&self.weight)?
                    .broadcast_add(&self.bias)
            }
        }
    }
}

/// LayerNorm over the last dimension built from primitive ops (so it has a gradient).
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// LayerNorm(`c`), weight 1, bias 0.
    pub fn new(vb: VarBuilder, c: usize, eps: f64) -> Result<Self> {
        let weight = vb.get_with_hints(c, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(c, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }

    /// Normalise the last dimension of `x`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mu = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mu)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// L2-normalise along `dim` with PyTorch's `F.normalize` eps 1e-12 (one fused op on the CPU,
/// [`viper_kernels::normalize::l2_normalize`]).
pub fn l2_normalize(x: &Tensor, dim: usize) -> Result<Tensor> {
    viper_kernels::normalize::l2_normalize(x, dim, 1e-12)
}
