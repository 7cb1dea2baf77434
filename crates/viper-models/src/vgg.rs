//! VGG-19 (no BatchNorm) feature extractor up to conv5_4 + ReLU, pool5 removed
//! (AirLoop: `del vgg.features[-1]`), stride 16.
//!
//! Tensor names are torchvision's, `features.{i}.weight|bias`, with torchvision's layer
//! indices (convs at 0, 2, 5, 7, 10, …, 34), so an ImageNet checkpoint loads unchanged.

use crate::ops;
use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Convs per block of VGG-19.
const CONVS_PER_BLOCK: [usize; 5] = [2, 2, 4, 4, 4];

/// One element of torchvision's `features` sequence that we build.
enum Layer {
    /// 3×3 conv, padding 1, followed by ReLU (torchvision index of the conv).
    ConvRelu { weight: Tensor, bias: Tensor },
    /// 2×2/2 max-pool.
    Pool,
}

/// The torchvision `features.{i}` indices of the 16 convolutions of VGG-19.
pub fn conv_indices() -> Vec<usize> {
    let mut out = Vec::new();
    let mut i = 0;
    for (block, &n) in CONVS_PER_BLOCK.iter().enumerate() {
        for _ in 0..n {
            out.push(i);
            i += 2; // conv, relu
        }
        if block < 4 {
            i += 1; // pool
        }
    }
    out
}

/// The VGG-19 feature extractor.
pub struct Vgg19Features {
    layers: Vec<Layer>,
}

impl Vgg19Features {
    /// Build with block widths `channels` (conv1..conv5) from `vb` (names `features.{i}.*`
    /// under `vb`'s prefix).
    pub fn new(vb: VarBuilder, channels: [usize; 5]) -> Result<Self> {
        let mut layers = Vec::new();
        let mut idx = 0;
        let mut c_in = 3;
        for (block, &n) in CONVS_PER_BLOCK.iter().enumerate() {
            let c_out = channels[block];
            for _ in 0..n {
                let shape = [c_out, c_in, 3, 3];
                // torchvision's VGG init (`_initialize_weights`): kaiming_normal(fan_out, relu)
                // weights, zero bias. PyTorch's generic conv default (U(±1/√fan_in)) shrinks
                // the signal ~√6× per layer, so after 16 layers every image looks alike.
                let std = (2.0 / (c_out * 9) as f64).sqrt();
                let init = Init::Randn {
                    mean: 0.0,
                    stdev: std,
                };
                let weight =
                    vb.get_with_hints(shape.to_vec(), &format!("features.{idx}.weight"), init)?;
                let bias =
                    vb.get_with_hints(c_out, &format!("features.{idx}.bias"), Init::Const(0.0))?;
                layers.push(Layer::ConvRelu { weight, bias });
                c_in = c_out;
                idx += 2;
            }
            if block < 4 {
                layers.push(Layer::Pool);
                idx += 1;
            }
        }
        Ok(Self { layers })
    }

    /// NCHW images (B×3×H×W) → NCHW features (B×C5×⌊H/16⌋×⌊W/16⌋).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for layer in &self.layers {
            x = match layer {
                Layer::ConvRelu { weight, bias } => ops::conv_bias_relu(&x, weight, bias, 1)?,
                Layer::Pool => ops::max_pool2x2(&x)?,
            };
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn conv_indices_are_torchvision_vgg19() {
        assert_eq!(
            super::conv_indices(),
            vec![0, 2, 5, 7, 10, 12, 14, 16, 19, 21, 23, 25, 28, 30, 32, 34]
        );
    }
}
