//! DINOv2 vision transformer backbone with the facebookresearch/dinov2 (torch hub) and timm
//! `vit_*_patch14_dinov2` tensor names, built up to a chosen block, returning one facet of
//! that block (output tokens, or the block's attention keys / queries / values, as AnyLoc).
//!
//! Numerics follow the reference, not candle-transformers: LayerNorm eps 1e-6 built from
//! primitive ops (differentiable), exact GELU (`gelu_erf`), and DINOv2's bicubic
//! position-embedding interpolation (`scale_factor = (n + 0.1)/M`, A = −0.75,
//! align_corners = False) applied to rows and columns separately so that non-square inputs
//! get a correctly oriented grid. Inputs are RGB in \[0, 1\]; the ImageNet mean/std
//! normalisation DINOv2 was trained with is applied inside (`imagenet_normalize`).

use crate::layers::{LayerNorm, Linear};
use crate::profile::{Facet, FfnKind, VitProfile};
use crate::store::{pytorch_bias, pytorch_default};
use candle_core::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];
const LN_EPS: f64 = 1e-6;
const INTERPOLATE_OFFSET: f64 = 0.1;

enum Ffn {
    Mlp { fc1: Linear, fc2: Linear },
    Swiglu { w12: Linear, w3: Linear },
}

impl Ffn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Ffn::Mlp { fc1, fc2 } => fc2.forward(&fc1.forward(x)?.gelu_erf()?),
            Ffn::Swiglu { w12, w3 } => {
                let h = w12.forward(x)?;
                let half = h.dim(D::Minus1)? / 2;
                let (x1, x2) = (
                    h.narrow(D::Minus1, 0, half)?,
                    h.narrow(D::Minus1, half, half)?,
                );
                w3.forward(&(candle_nn::ops::silu(&x1)? * x2)?)
            }
        }
    }
}

/// The part of a block after the qkv projection; absent in the last block when a
/// key/query/value facet is taken (its output would be unused).
struct BlockTail {
    proj: Linear,
    ls1: Tensor,
    norm2: LayerNorm,
    ffn: Ffn,
    ls2: Tensor,
}

struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    tail: Option<BlockTail>,
    heads: usize,
}

impl Block {
    fn new(vb: VarBuilder, v: &VitProfile, with_tail: bool) -> Result<Self> {
        let d = v.embed_dim;
        let norm1 = LayerNorm::new(vb.pp("norm1"), d, LN_EPS)?;
        let qkv = Linear::new(vb.pp("attn.qkv"), d, 3 * d, true)?;
        if !with_tail {
            return Ok(Self {
                norm1,
                qkv,
                tail: None,
                heads: v.num_heads,
            });
        }
        let ffn = match v.ffn {
            FfnKind::Mlp => Ffn::Mlp {
                fc1: Linear::new(vb.pp("mlp.fc1"), d, v.ffn_hidden, true)?,
                fc2: Linear::new(vb.pp("mlp.fc2"), v.ffn_hidden, d, true)?,
            },
            FfnKind::Swiglu => Ffn::Swiglu {
                w12: Linear::new(vb.pp("mlp.w12"), d, 2 * v.ffn_hidden, true)?,
                w3: Linear::new(vb.pp("mlp.w3"), v.ffn_hidden, d, true)?,
            },
        };
        let tail = BlockTail {
            proj: Linear::new(vb.pp("attn.proj"), d, d, true)?,
            // layer scale 1 for random models (so tests see the whole block); checkpoints overwrite it
            ls1: vb.get_with_hints(d, "ls1.gamma", Init::Const(1.0))?,
            norm2: LayerNorm::new(vb.pp("norm2"), d, LN_EPS)?,
            ffn,
            ls2: vb.get_with_hints(d, "ls2.gamma", Init::Const(1.0))?,
        };
        Ok(Self {
            norm1,
            qkv,
            tail: Some(tail),
            heads: v.num_heads,
        })
    }

    /// Returns (block output, qkv projection B×T×3D); the output is `None` without a tail.
    fn forward(&self, x: &Tensor) -> Result<(Option<Tensor>, Tensor)> {
        let (b, t, d) = x.dims3()?;
        let hd = d / self.heads;
        let qkv = self.qkv.forward(&self.norm1.forward(x)?)?;
        let Some(tail) = &self.tail else {
            return Ok((None, qkv));
        };
        let split = |i: usize| -> Result<Tensor> {
            qkv.narrow(2, i * d, d)?
                .reshape((b, t, self.heads, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = (split(0)? * (1.0 / (hd as f64).sqrt()))?;
        let (k, v) = (split(1)?, split(2)?);
        let attn = candle_nn::ops::softmax(&q.matmul(&k.t()?.contiguous()?)?, D::Minus1)?;
        let o = attn
            .matmul(&v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, t, d))?;
        let x = (x + tail.proj.forward(&o)?.broadcast_mul(&tail.ls1)?)?;
        let y = (&x
            + tail
                .ffn
                .forward(&tail.norm2.forward(&x)?)?
                .broadcast_mul(&tail.ls2)?)?;
        Ok((Some(y), qkv))
    }
}

/// The DINOv2 ViT up to block `layer`.
pub struct DinoVit {
    patch_weight: Tensor,
    patch_bias: Tensor,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    cfg: VitProfile,
    imagenet_normalize: bool,
}

impl DinoVit {
    /// Build blocks `0..=cfg.layer` under `vb`.
    pub fn new(vb: VarBuilder, cfg: &VitProfile, imagenet_normalize: bool) -> Result<Self> {
        let (d, p) = (cfg.embed_dim, cfg.patch_size);
        let shape = [d, 3, p, p];
        let patch_weight = vb.get_with_hints(
            shape.to_vec(),
            "patch_embed.proj.weight",
            pytorch_default(&shape),
        )?;
        let patch_bias = vb.get_with_hints(d, "patch_embed.proj.bias", pytorch_bias(3 * p * p))?;
        let small = Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let cls_token = vb.get_with_hints((1, 1, d), "cls_token", small)?;
        let pos_embed =
            vb.get_with_hints((1, 1 + cfg.pos_grid * cfg.pos_grid, d), "pos_embed", small)?;
        let blocks = (0..=cfg.layer)
            .map(|i| {
                Block::new(
                    vb.pp(format!("blocks.{i}")),
                    cfg,
                    i < cfg.layer || cfg.facet == Facet::Token,
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            patch_weight,
            patch_bias,
            cls_token,
            pos_embed,
            blocks,
            cfg: cfg.clone(),
            imagenet_normalize,
        })
    }

    /// Names of checkpoint tensors this truncated model does not use (ignored on import).
    pub fn is_unused_checkpoint_tensor(&self, name: &str) -> bool {
        if name == "mask_token"
            || name.starts_with("norm.")
            || name.starts_with("head.")
            || name.starts_with("register_tokens")
        {
            return true;
        }
        let Some((block, rest)) = name.strip_prefix("blocks.").and_then(|r| r.split_once('.'))
        else {
            return false;
        };
        match block.parse::<usize>() {
            Ok(i) if i > self.cfg.layer => true,
            // the last block keeps only norm1 and qkv for a key/query/value facet
            Ok(i) if i == self.cfg.layer && self.cfg.facet != Facet::Token => {
                !(rest.starts_with("norm1.") || rest.starts_with("attn.qkv."))
            }
            _ => false,
        }
    }

    /// Images B×3×H×W in \[0, 1\] → local features B×(h·w)×D of the chosen facet (patch tokens
    /// only, row-major over the h×w patch grid). H and W are centre-cropped to multiples of
    /// the patch size.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let p = self.cfg.patch_size;
        let (b, _, h, w) = images.dims4()?;
        let (gh, gw) = (h / p, w / p);
        let x = images
            .narrow(2, (h - gh * p) / 2, gh * p)?
            .narrow(3, (w - gw * p) / 2, gw * p)?;
        let x = if self.imagenet_normalize {
            let dev = x.device();
            let mean = Tensor::new(&IMAGENET_MEAN, dev)?
                .to_dtype(x.dtype())?
                .reshape((1, 3, 1, 1))?;
            let std = Tensor::new(&IMAGENET_STD, dev)?
                .to_dtype(x.dtype())?
                .reshape((1, 3, 1, 1))?;
            x.broadcast_sub(&mean)?.broadcast_div(&std)?
        } else {
            x
        };
        let d = self.cfg.embed_dim;
        let x = x
            .conv2d(&self.patch_weight, 0, p, 1, 1)?
            .broadcast_add(&self.patch_bias.reshape((1, d, 1, 1))?)?;
        let x = x.flatten_from(2)?.transpose(1, 2)?; // B×(gh·gw)×D
        let cls = self.cls_token.broadcast_as((b, 1, d))?;
        let mut x =
            Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.position_embedding(gh, gw)?)?;
        let last = self.blocks.len() - 1;
        for (i, block) in self.blocks.iter().enumerate() {
            let (y, qkv) = block.forward(&x)?;
            if i == last {
                let tokens = match self.cfg.facet {
                    Facet::Token => y.ok_or_else(|| {
                        candle_core::Error::Msg("ViT block built without its tail".into())
                    })?,
                    Facet::Query => qkv.narrow(2, 0, d)?,
                    Facet::Key => qkv.narrow(2, d, d)?,
                    Facet::Value => qkv.narrow(2, 2 * d, d)?,
                };
                return tokens.narrow(1, 1, gh * gw)?.contiguous();
            }
            x = y.ok_or_else(|| {
                candle_core::Error::Msg("ViT block built without its tail".into())
            })?;
        }
        candle_core::bail!("a DinoVit needs at least one block")
    }

    /// pos_embed for a gh×gw patch grid: (1, 1 + gh·gw, D).
    fn position_embedding(&self, gh: usize, gw: usize) -> Result<Tensor> {
        let m = self.cfg.pos_grid;
        if gh == m && gw == m {
            return Ok(self.pos_embed.clone());
        }
        let d = self.cfg.embed_dim;
        let cls = self.pos_embed.narrow(1, 0, 1)?;
        let grid = self.pos_embed.narrow(1, 1, m * m)?.reshape((m, m, d))?; // rows, cols, D
        let dev = grid.device();
        let dt = grid.dtype();
        let rows = Tensor::from_vec(bicubic_matrix(gh, m), (gh, m), dev)?.to_dtype(dt)?;
        let cols = Tensor::from_vec(bicubic_matrix(gw, m), (gw, m), dev)?.to_dtype(dt)?;
        // rows: (gh×m)·(m × m·D) → gh×m×D; then columns per output row.
        let r = rows
            .matmul(&grid.reshape((m, m * d))?)?
            .reshape((gh, m, d))?;
        let c = cols
            .unsqueeze(0)?
            .broadcast_as((gh, gw, m))?
            .contiguous()?
            .matmul(&r)?; // gh×gw×D
        Tensor::cat(&[cls, c.reshape((1, gh * gw, d))?], 1)
    }
}

/// PyTorch `interpolate(mode="bicubic", align_corners=False, scale_factor=(n+0.1)/m)` from
/// m samples to n as an n×m matrix (row i holds the weights of output i).
pub fn bicubic_matrix(n: usize, m: usize) -> Vec<f64> {
    const A: f64 = -0.75;
    let cc1 = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let cc2 = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let scale = m as f64 / (n as f64 + INTERPOLATE_OFFSET);
    let mut out = vec![0f64; n * m];
    for i in 0..n {
        let src = scale * (i as f64 + 0.5) - 0.5;
        let x0 = src.floor();
        let t = src - x0;
        let w = [cc2(t + 1.0), cc1(t), cc1(1.0 - t), cc2(2.0 - t)];
        for (j, wj) in w.iter().enumerate() {
            let idx = (x0 as i64 - 1 + j as i64).clamp(0, m as i64 - 1) as usize;
            out[i * m + idx] += *wj;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::bicubic_matrix;

    #[test]
    fn bicubic_rows_sum_to_one_and_hit_exact_samples() {
        // every row is a partition of unity (the cubic kernel's four weights sum to 1)
        let m = bicubic_matrix(5, 7);
        for r in m.chunks(7) {
            assert!((r.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
        // golden values: torch 2.15 F.interpolate of a 12×12 grid whose value is the column j
        // (resp. j²), scale_factor = ((5+0.1)/12, (6+0.1)/12), bicubic, align_corners=False
        let torch_ramp = [0.390981, 2.462996, 4.437974, 6.412423, 8.386133, 10.411032];
        let torch_square = [
            0.209823, 5.943607, 19.576843, 41.006255, 70.221906, 108.409741,
        ];
        let w = bicubic_matrix(6, 12);
        for i in 0..6 {
            let ramp: f64 = (0..12).map(|j| w[i * 12 + j] * j as f64).sum();
            let square: f64 = (0..12).map(|j| w[i * 12 + j] * (j * j) as f64).sum();
            assert!((ramp - torch_ramp[i]).abs() < 1e-4, "row {i}: {ramp}");
            assert!((square - torch_square[i]).abs() < 1e-3, "row {i}: {square}");
        }
    }
}
