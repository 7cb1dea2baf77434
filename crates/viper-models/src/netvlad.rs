//! NetVLAD aggregators over local features B×N×C.
//!
//! * [`NetVladLoupe`] (default): PointNetVLAD's `NetVLADLoupe` as used by the official VIPeR
//!   code: soft assignment `softmax_K(BN(x W₁))`, residuals against learned centroids W₂,
//!   intra-normalisation over C, flatten (C-major, as Loupe), L2, projection W₃ (K·C → d),
//!   BatchNorm1d(d). Random init N(0, 1/C) for W₁, W₂, W₃; no k-means, no gating.
//! * [`NetVladClassic`]: Arandjelović et al. (Nanne/pytorch-NetVlad, vladv1): L2-normalised
//!   inputs, 1×1-conv assignment `α ĉ_k` without bias, residuals against centroids c_k,
//!   intra-norm, flatten (K-major), L2, then a learned Linear(K·C → d). Centroids and α are
//!   initialised from sampled local features with [`NetVladClassic::init_from_features`].

use crate::kmeans::kmeans;
use crate::layers::{l2_normalize, BatchNorm, Linear, Mode};
use candle_core::{Result, Tensor, Var};
use candle_nn::{Init, VarBuilder};

/// Revision of the NetVLAD heads' numerics, bumped whenever their ops change a run's bits.
/// 2: the fused normalisations, softmax, BatchNorm and residual sum of `viper_kernels`
/// (PyTorch's formulas; 1 was candle's op chains). Run and pretraining hashes include it, so
/// results and models cached by older code are not reused silently.
pub const NUMERICS_REVISION: u32 = 2;

/// [`NUMERICS_REVISION`] for the NetVLAD aggregators (`netvlad`, `netvlad-classic`), `None`
/// for the others, whose hashes stay as they were.
pub fn numerics_revision(aggregator: &str) -> Option<u32> {
    aggregator
        .starts_with("netvlad")
        .then_some(NUMERICS_REVISION)
}

/// NetVLADLoupe (PointNetVLAD), names `cluster_weights`, `cluster_weights2`,
/// `hidden1_weights`, `bn1.*`, `bn2.*`.
pub struct NetVladLoupe {
    cluster_weights: Tensor,
    cluster_weights2: Tensor,
    hidden1_weights: Tensor,
    bn1: BatchNorm,
    bn2: BatchNorm,
    normalize_input: bool,
}

impl NetVladLoupe {
    /// K clusters over C-dim features, output d.
    pub fn new(
        vb: VarBuilder,
        c: usize,
        k: usize,
        d: usize,
        normalize_input: bool,
    ) -> Result<Self> {
        let std = Init::Randn {
            mean: 0.0,
            stdev: 1.0 / (c as f64).sqrt(),
        };
        Ok(Self {
            cluster_weights: vb.get_with_hints((c, k), "cluster_weights", std)?,
            cluster_weights2: vb.get_with_hints((1, c, k), "cluster_weights2", std)?,
            hidden1_weights: vb.get_with_hints((c * k, d), "hidden1_weights", std)?,
            bn1: BatchNorm::new(vb.pp("bn1"), k)?,
            bn2: BatchNorm::new(vb.pp("bn2"), d)?,
            normalize_input,
        })
    }

    /// B×N×C → B×d.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let k = self.cluster_weights.dim(1)?;
        let x = if self.normalize_input {
            l2_normalize(x, 2)?
        } else {
            x.clone()
        };
        let act = x.reshape((b * n, c))?.matmul(&self.cluster_weights)?;
        let act = self.bn1.forward(&act, mode)?.reshape((b, n, k))?;
        let act = viper_kernels::normalize::softmax_last_dim(&act)?;
        // v = actᵀ x (B×K×C); then the residuals vᵀ − W₂ ⊙ Σₙ act (B×C×K)
        let v = act
            .transpose(1, 2)?
            .contiguous()?
            .matmul(&x.contiguous()?)?;
        let vlad =
            viper_kernels::vlad::vlad_residuals(&act, &v, &self.cluster_weights2.squeeze(0)?)?;
        let vlad = l2_normalize(&vlad, 1)?.reshape((b, c * k))?;
        let vlad = l2_normalize(&vlad, 1)?;
        self.bn2.forward(&vlad.matmul(&self.hidden1_weights)?, mode)
    }
}

/// Classic NetVLAD (vladv1) + projection, names `centroids [K,C]`, `conv.weight [K,C,1,1]`,
/// `proj.weight`, `proj.bias`.
pub struct NetVladClassic {
    centroids: Tensor,
    conv_weight: Tensor,
    proj: Linear,
}

impl NetVladClassic {
    /// K clusters over C-dim features, output d. Before [`Self::init_from_features`] the
    /// centroids are U\[0, 1) (as Nanne) and the assignment weights PyTorch-default.
    pub fn new(vb: VarBuilder, c: usize, k: usize, d: usize) -> Result<Self> {
        let centroids =
            vb.get_with_hints((k, c), "centroids", Init::Uniform { lo: 0.0, up: 1.0 })?;
        let conv_weight = vb.get_with_hints(
            (k, c, 1, 1),
            "conv.weight",
            crate::store::pytorch_default(&[k, c, 1, 1]),
        )?;
        let proj = Linear::new(vb.pp("proj"), k * c, d, true)?;
        Ok(Self {
            centroids,
            conv_weight,
            proj,
        })
    }

    /// VLAD vector before the projection: B×N×C → B×(K·C), L2-normalised.
    pub fn vlad(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let k = self.centroids.dim(0)?;
        let x = l2_normalize(x, 2)?;
        let w = self.conv_weight.reshape((k, c))?;
        let logits = x.reshape((b * n, c))?.matmul(&w.t()?)?.reshape((b, n, k))?;
        let a = viper_kernels::normalize::softmax_last_dim(&logits)?; // B×N×K
        let ax = a.transpose(1, 2)?.contiguous()?.matmul(&x.contiguous()?)?; // B×K×C
        let mass = a.sum(1)?.unsqueeze(2)?; // B×K×1
        let vlad = (ax - mass.broadcast_mul(&self.centroids.unsqueeze(0)?)?)?;
        let vlad = l2_normalize(&vlad, 2)?.reshape((b, k * c))?;
        l2_normalize(&vlad, 1)
    }

    /// B×N×C → B×d.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.proj.forward(&self.vlad(x)?)
    }

    /// Nanne's `--mode cluster` + `init_params`: k-means (100 iterations) on the
    /// L2-normalised samples (rows of `samples`, n×C) gives c_k; with ĉ_k = c_k/‖c_k‖ and,
    /// per sample, the two largest dots ĉ·x, `α = −ln(0.01) / mean(dot₁ − dot₂)` and the
    /// assignment weights become α ĉ_k. Returns α.
    pub fn init_from_features(&self, samples: &Tensor, seed: u64) -> Result<f64> {
        let (k, c) = self.centroids.dims2()?;
        let x = l2_normalize(&samples.to_dtype(candle_core::DType::F32)?, 1)?;
        let data: Vec<f32> = x.flatten_all()?.to_vec1()?;
        let km = kmeans(&data, c, k, 100, seed)?;
        let cen = Tensor::from_vec(km.centroids, (k, c), x.device())?;
        let cen_hat = l2_normalize(&cen, 1)?;
        let dots = x.matmul(&cen_hat.t()?)?; // n×K
        let alpha = alpha_from_dots(&dots)?;
        let dtype = self.centroids.dtype();
        Var::from_tensor(&self.centroids)?.set(&cen.to_dtype(dtype)?)?;
        Var::from_tensor(&self.conv_weight)?
            .set(&(cen_hat * alpha)?.reshape((k, c, 1, 1))?.to_dtype(dtype)?)?;
        Ok(alpha)
    }
}

/// `−ln(0.01) / mean_i(top1_i − top2_i)` over rows of the n×K dot matrix.
pub fn alpha_from_dots(dots: &Tensor) -> Result<f64> {
    let rows: Vec<Vec<f32>> = dots.to_vec2()?;
    let mut gap = 0.0f64;
    for r in &rows {
        let mut s = r.clone();
        s.sort_by(|a, b| b.total_cmp(a));
        gap += (s[0] - s.get(1).copied().unwrap_or(s[0])) as f64;
    }
    let gap = gap / rows.len().max(1) as f64;
    if gap <= 0.0 {
        candle_core::bail!("NetVLAD α init: the sampled features do not separate the centroids (mean top-2 gap {gap})");
    }
    Ok(-(0.01f64.ln()) / gap)
}
