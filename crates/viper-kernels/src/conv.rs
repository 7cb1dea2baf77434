//! Conv2d as candle custom ops: forward, input gradient and weight gradient, each on
//! Winograd or im2col + GEMM ([`crate::conv_kernels`] chooses). The backward of the forward op
//! calls the two gradient ops, so a training step never touches candle's `conv_transpose2d`.

use crate::conv_kernels::{
    conv_bias_relu_backward, conv_forward, conv_grad_input, conv_grad_weight, ConvGeom,
};
use crate::storage::{contiguous_slice, with_cpu_slices};
use candle_core::{
    CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, WithDType,
};

/// Stride and zero padding of a convolution (same on both axes; dilation 1, one group).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvParams {
    /// Step between output pixels, in input pixels.
    pub stride: usize,
    /// Zeros added on every side.
    pub padding: usize,
}

impl ConvParams {
    /// The VGG case: 3×3 kernels with stride 1 and padding 1 keep the spatial size.
    pub const SAME_3X3: ConvParams = ConvParams {
        stride: 1,
        padding: 1,
    };
}

/// Runs `f::<T>` for the dtype shared by two storages and wraps the result.
macro_rules! by_float_dtype {
    ($s1:expr, $s2:expr, $name:expr, |$t:ident| $body:expr) => {
        match $crate::storage::float_dtype($s1, $s2, $name)? {
            DType::F32 => {
                type $t = f32;
                let (v, shape): (Vec<$t>, Shape) = $body;
                Ok((<$t as WithDType>::to_cpu_storage_owned(v), shape))
            }
            DType::F64 => {
                type $t = f64;
                let (v, shape): (Vec<$t>, Shape) = $body;
                Ok((<$t as WithDType>::to_cpu_storage_owned(v), shape))
            }
            _ => unreachable!("float_dtype only admits f32 and f64"),
        }
    };
}
pub(crate) use by_float_dtype;

/// `y = conv2d(x, w)`; `x` NCHW, `w` `[C_out, C_in, k_h, k_w]`.
pub(crate) struct Conv2dOp(pub ConvParams);

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "viper-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = ConvGeom::new(l1.dims(), l2.dims(), self.0.stride, self.0.padding)?;
        by_float_dtype!(s1, s2, self.name(), |T| {
            let x = contiguous_slice::<T>(s1, l1, "conv2d input")?;
            let w = contiguous_slice::<T>(s2, l2, "conv2d kernel")?;
            (
                conv_forward(&g, x, w, None),
                Shape::from((g.batch, g.c_out, g.ho, g.wo)),
            )
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let dx = if x.track_op() {
            Some(dy.apply_op2_no_bwd(
                w,
                &ConvGradInputOp {
                    params: self.0,
                    x_dims: x.dims4()?,
                },
            )?)
        } else {
            None
        };
        let dw = x.apply_op2_no_bwd(
            &dy,
            &ConvGradWeightOp {
                params: self.0,
                w_dims: w.dims4()?,
            },
        )?;
        Ok((dx, Some(dw)))
    }
}

/// `dx = ∂L/∂x` from `(dy, w)`; the input shape is kept because a strided conv's output size
/// does not determine it.
pub(crate) struct ConvGradInputOp {
    pub params: ConvParams,
    pub x_dims: (usize, usize, usize, usize),
}

impl CustomOp2 for ConvGradInputOp {
    fn name(&self) -> &'static str {
        "viper-conv2d-grad-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = self.x_dims;
        let g = ConvGeom::new(
            &[b, c, h, w],
            l2.dims(),
            self.params.stride,
            self.params.padding,
        )?;
        if l1.dims() != [g.batch, g.c_out, g.ho, g.wo] {
            candle_core::bail!(
                "conv2d grad-input: gradient shape {:?} does not match",
                l1.dims()
            )
        }
        by_float_dtype!(s1, s2, self.name(), |T| {
            let dy = contiguous_slice::<T>(s1, l1, "conv2d output gradient")?;
            let wt = contiguous_slice::<T>(s2, l2, "conv2d kernel")?;
            (conv_grad_input(&g, dy, wt), Shape::from(self.x_dims))
        })
    }
}

/// `dw = ∂L/∂w` from `(x, dy)`.
pub(crate) struct ConvGradWeightOp {
    pub params: ConvParams,
    pub w_dims: (usize, usize, usize, usize),
}

impl CustomOp2 for ConvGradWeightOp {
    fn name(&self) -> &'static str {
        "viper-conv2d-grad-weight"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (co, ci, kh, kw) = self.w_dims;
        let g = ConvGeom::new(
            l1.dims(),
            &[co, ci, kh, kw],
            self.params.stride,
            self.params.padding,
        )?;
        if l2.dims() != [g.batch, g.c_out, g.ho, g.wo] {
            candle_core::bail!(
                "conv2d grad-weight: gradient shape {:?} does not match",
                l2.dims()
            )
        }
        by_float_dtype!(s1, s2, self.name(), |T| {
            let x = contiguous_slice::<T>(s1, l1, "conv2d input")?;
            let dy = contiguous_slice::<T>(s2, l2, "conv2d output gradient")?;
            (conv_grad_weight(&g, x, dy), Shape::from(self.w_dims))
        })
    }
}

/// `y = relu(conv2d(x, w) + b)` in one pass over the output (the bias and ReLU are applied to
/// each GEMM tile while it is in cache). The backward masks `dy` with `y > 0` once and feeds
/// the result to the bias sum and both convolution gradients.
pub(crate) struct Conv2dBiasReluOp(pub ConvParams);

impl CustomOp3 for Conv2dBiasReluOp {
    fn name(&self) -> &'static str {
        "viper-conv2d-bias-relu"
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
        let g = ConvGeom::new(l1.dims(), l2.dims(), self.0.stride, self.0.padding)?;
        if l3.shape().elem_count() != g.c_out {
            candle_core::bail!(
                "conv2d: bias has shape {:?}, expected {} values",
                l3.dims(),
                g.c_out
            )
        }
        crate::storage::float_dtype(s2, s3, self.name())?;
        by_float_dtype!(s1, s2, self.name(), |T| {
            let x = contiguous_slice::<T>(s1, l1, "conv2d input")?;
            let w = contiguous_slice::<T>(s2, l2, "conv2d kernel")?;
            let b = contiguous_slice::<T>(s3, l3, "conv2d bias")?;
            (
                conv_forward(&g, x, w, Some(b)),
                Shape::from((g.batch, g.c_out, g.ho, g.wo)),
            )
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = ConvGeom::new(x.dims(), w.dims(), self.0.stride, self.0.padding)?;
        // the input gradient of a network's first layer (an image) is never used
        let want_dx = x.track_op();
        let dy = dy.contiguous()?;
        let shapes = (x.shape(), w.shape(), b.shape());
        let (dx, dw, db) = match x.dtype() {
            DType::F32 => fused_backward::<f32>(&g, (x, w, y, &dy), want_dx, shapes)?,
            DType::F64 => fused_backward::<f64>(&g, (x, w, y, &dy), want_dx, shapes)?,
            other => candle_core::bail!("viper-conv2d-bias-relu backward: unsupported {other:?}"),
        };
        Ok((dx, Some(dw), Some(db)))
    }
}

/// The backward of [`Conv2dBiasReluOp`] on the slices of its CPU tensors.
fn fused_backward<T: WithDType>(
    g: &ConvGeom,
    (x, w, y, dy): (&Tensor, &Tensor, &Tensor, &Tensor),
    want_dx: bool,
    (x_shape, w_shape, b_shape): (&Shape, &Shape, &Shape),
) -> Result<(Option<Tensor>, Tensor, Tensor)> {
    let names = [
        "conv2d input",
        "conv2d kernel",
        "conv2d output",
        "conv2d output gradient",
    ];
    let (dx, dw, db) = with_cpu_slices::<T, _, 4>([x, w, y, dy], names, |[xs, ws, ys, dys]| {
        conv_bias_relu_backward(g, (xs, ws), (ys, dys), want_dx)
    })?;
    let dev = x.device();
    Ok((
        dx.map(|v| Tensor::from_vec(v, x_shape, dev)).transpose()?,
        Tensor::from_vec(dw, w_shape, dev)?,
        Tensor::from_vec(db, b_shape, dev)?,
    ))
}
