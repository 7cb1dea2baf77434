//! The convolutional primitives of the CNN backbone, in one place.
//!
//! Every conv / pool / bias+ReLU of VGG goes through these functions, which delegate to
//! `viper-kernels`: on the CPU in f32/f64 its custom ops (im2col + GEMM convolution with a
//! fast backward, a fused conv+bias+ReLU, a max-pool that saves its argmax); elsewhere candle's
//! own ops. Each stays differentiable with a *correct* gradient: candle 0.11.1's own
//! `max_pool2d` backward scales by 1/k², so it is never used.

use candle_core::{Result, Tensor};
use viper_kernels::ConvParams;

/// 2-D convolution of an NCHW batch with an OIHW `weight`, stride 1, zero `padding` on
/// every side, no bias.
pub fn conv2d(x: &Tensor, weight: &Tensor, padding: usize) -> Result<Tensor> {
    viper_kernels::conv2d(x, weight, None, ConvParams { stride: 1, padding })
}

/// `relu(x + bias)` with a per-channel `bias` of length C over an NCHW `x`.
pub fn bias_relu(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    viper_kernels::bias_relu(x, bias)
}

/// `relu(conv2d(x, weight, padding) + bias)`: one VGG layer, fused into one kernel on the CPU.
pub fn conv_bias_relu(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    padding: usize,
) -> Result<Tensor> {
    viper_kernels::conv2d_bias_relu(x, weight, bias, ConvParams { stride: 1, padding })
}

/// 2×2 max-pool with stride 2 (floor mode: an odd last row/column is dropped, as PyTorch).
/// The gradient goes to the maximum of each window (on ties: the first one on the CPU kernel,
/// as PyTorch; every tied maximum on candle's fallback path).
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    viper_kernels::max_pool2x2(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn max_pool_gradient_goes_to_the_maximum_with_weight_one() {
        // [[1,2],[3,4]] → max = 4; d(sum)/dx = 1 at the 4, 0 elsewhere (candle's builtin gives 0.25).
        let x = Var::new(&[[[[1f32, 2.], [3., 4.]]]], &Device::Cpu).unwrap();
        let y = max_pool2x2(x.as_tensor()).unwrap();
        assert_eq!(
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![4.0]
        );
        let g = y.sum_all().unwrap().backward().unwrap();
        let gx = g
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(gx, vec![0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn max_pool_drops_odd_border_like_floor_mode() {
        // 3×5 input → 1×2 output: windows rows 0-1, cols 0-1 and 2-3.
        let v: Vec<f32> = (0..15).map(|i| i as f32).collect();
        let x = Tensor::from_vec(v, (1, 1, 3, 5), &Device::Cpu).unwrap();
        let y = max_pool2x2(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // window 1: {0,1,5,6} → 6; window 2: {2,3,7,8} → 8
        assert_eq!(y, vec![6.0, 8.0]);
    }

    #[test]
    fn bias_relu_adds_per_channel_then_clips() {
        let x = Tensor::from_vec(vec![-1f32, 0.5, -1., 0.5], (1, 2, 1, 2), &Device::Cpu).unwrap();
        let b = Tensor::new(&[0.25f32, 1.0], &Device::Cpu).unwrap();
        let y = bias_relu(&x, &b)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // channel 0: -0.75→0, 0.75; channel 1: 0, 1.5
        assert_eq!(y, vec![0.0, 0.75, 0.0, 1.5]);
    }
}
