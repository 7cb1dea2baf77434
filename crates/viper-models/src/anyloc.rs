//! AnyLoc's VLAD (Keetha et al. 2023): hard assignment of L2-normalised local features to
//! the nearest word of a k-means vocabulary (cosine), residual sums per word,
//! intra-normalisation, flatten (K-major), L2. No trainable parameter; the descriptor has
//! K·C dimensions. The vocabulary (`vocabulary [K,C]`) is fitted with [`AnyLocVlad::fit`].

use crate::kmeans::kmeans;
use crate::layers::l2_normalize;
use candle_core::{DType, Result, Tensor, Var, D};
use candle_nn::{Init, VarBuilder};

/// Hard-assignment VLAD over a fixed vocabulary.
pub struct AnyLocVlad {
    vocabulary: Tensor,
}

impl AnyLocVlad {
    /// K words of dimension C (zeros until fitted).
    pub fn new(vb: VarBuilder, c: usize, k: usize) -> Result<Self> {
        Ok(Self {
            vocabulary: vb.get_with_hints((k, c), "vocabulary", Init::Const(0.0))?,
        })
    }

    /// Fit the vocabulary: k-means (100 iterations) on L2-normalised samples (n×C), the
    /// centroids L2-normalised (cosine k-means, as AnyLoc).
    pub fn fit(&self, samples: &Tensor, seed: u64) -> Result<()> {
        let (k, c) = self.vocabulary.dims2()?;
        let x = l2_normalize(&samples.to_dtype(DType::F32)?, 1)?;
        let km = kmeans(&x.flatten_all()?.to_vec1()?, c, k, 100, seed)?;
        let cen = l2_normalize(&Tensor::from_vec(km.centroids, (k, c), x.device())?, 1)?;
        Var::from_tensor(&self.vocabulary)?.set(&cen.to_dtype(self.vocabulary.dtype())?)
    }

    /// B×N×C → B×(K·C).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let k = self.vocabulary.dim(0)?;
        let x = l2_normalize(x, 2)?.detach();
        let sims = x.reshape((b * n, c))?.matmul(&self.vocabulary.t()?)?;
        let word = sims.argmax(D::Minus1)?; // (b·n)
        let ids = Tensor::arange(0u32, k as u32, x.device())?;
        let onehot = word
            .to_dtype(DType::U32)?
            .unsqueeze(1)?
            .broadcast_eq(&ids.unsqueeze(0)?)?
            .to_dtype(x.dtype())?;
        let a = onehot.reshape((b, n, k))?;
        let ax = a.transpose(1, 2)?.contiguous()?.matmul(&x.contiguous()?)?; // B×K×C
        let mass = a.sum(1)?.unsqueeze(2)?;
        let vlad = (ax - mass.broadcast_mul(&self.vocabulary.unsqueeze(0)?)?)?;
        // an empty word has a zero residual; l2_normalize's eps keeps it zero
        let vlad = l2_normalize(&vlad, 2)?.reshape((b, k * c))?;
        l2_normalize(&vlad, 1)
    }
}
