//! The triplet loss on cosine similarity with per-anchor pairing, the miner choosing which
//! candidate positive and negative of each anchor enter it.

use candle_core::{DType, Device, Tensor, D};
use viper_mining::{Miner, Similarities};

use crate::method::TripletShape;

/// Row-wise L2 normalisation with the cosine eps of PyTorch (`max(‖x‖, eps)`, eps 1e-8).
pub fn l2_normalize(x: &Tensor) -> candle_core::Result<Tensor> {
    let norm = x
        .sqr()?
        .sum_keepdim(D::Minus1)?
        .sqrt()?
        .clamp(1e-8, f64::MAX)?;
    x.broadcast_div(&norm)
}

/// The step's triplet loss and what the miner needs to learn from it.
pub struct TripletLoss {
    /// Scalar loss: mean over anchors of `max(0, s_an − s_ap + margin)`.
    pub loss: Tensor,
    /// The same per anchor (for the miner).
    pub per_anchor: Vec<f32>,
}

/// `descriptors` are B×d in the memory sampler's order: A anchors, then A·m positives
/// (anchor-major), then A·n negatives. The miner picks one positive and one negative per
/// anchor; the loss pairs each anchor with its own choice (not the official code's broadcast).
pub fn triplet_loss(
    descriptors: &Tensor,
    shape: &TripletShape,
    miner: &mut dyn Miner,
) -> anyhow::Result<TripletLoss> {
    let (a, m, n) = (shape.anchors, shape.positives, shape.negatives);
    let (b, d) = descriptors.dims2()?;
    anyhow::ensure!(
        b == a * (1 + m + n),
        "expected {} descriptors for {a}×(1+{m}+{n}), got {b}",
        a * (1 + m + n)
    );
    let g = l2_normalize(descriptors)?;
    let anchors = g.narrow(0, 0, a)?.reshape((a, 1, d))?;
    let positives = g.narrow(0, a, a * m)?.reshape((a, m, d))?;
    let negatives = g.narrow(0, a + a * m, a * n)?.reshape((a, n, d))?;
    let s_ap = anchors.broadcast_mul(&positives)?.sum(D::Minus1)?; // a×m
    let s_an = anchors.broadcast_mul(&negatives)?.sum(D::Minus1)?; // a×n
    let ap_values: Vec<f32> = s_ap.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let an_values: Vec<f32> = s_an.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let sims =
        Similarities::new(a, m, n, &ap_values, &an_values).map_err(|e| anyhow::anyhow!("{e}"))?;
    let selection = miner.select(&sims);
    let idx = |v: &[usize]| -> candle_core::Result<Tensor> {
        let v: Vec<u32> = v.iter().map(|&i| i as u32).collect();
        Tensor::from_vec(v, (a, 1), &Device::Cpu)?.to_device(descriptors.device())
    };
    let chosen_ap = s_ap.gather(&idx(&selection.positive)?, 1)?.squeeze(1)?;
    let chosen_an = s_an.gather(&idx(&selection.negative)?, 1)?.squeeze(1)?;
    let per_anchor_t = ((chosen_an - chosen_ap)? + shape.margin)?.relu()?;
    let per_anchor: Vec<f32> = per_anchor_t.to_dtype(DType::F32)?.to_vec1()?;
    let loss = per_anchor_t.mean_all()?;
    Ok(TripletLoss { loss, per_anchor })
}

#[cfg(test)]
mod tests {
    use super::*;
    use viper_mining::{HardMiner, RandomMiner};

    fn shape(m: usize, n: usize) -> TripletShape {
        TripletShape {
            anchors: 2,
            positives: m,
            negatives: n,
            margin: 1.0,
            require_distinct_candidates: true,
        }
    }

    #[test]
    fn loss_pairs_each_anchor_with_its_own_triplet() {
        // Anchors a0 = (1,0), a1 = (0,1); positives p0 = (1,0), p1 = (1,1)/√2;
        // negatives n0 = (0,1), n1 = (−1,0).
        // anchor 0: s_ap = 1, s_an = 0          → max(0, 0 − 1 + 1)      = 0
        // anchor 1: s_ap = 1/√2, s_an = 0        → max(0, 0 − 0.7071 + 1) = 0.2929
        // mean = 0.14645
        let dev = Device::Cpu;
        let rows = [
            1.0f32, 0.0, 0.0, 1.0, 1.0, 0.0, 3.0, 3.0, 0.0, 2.0, -1.0, 0.0,
        ];
        let desc = Tensor::from_slice(&rows, (6, 2), &dev).unwrap();
        let mut miner = RandomMiner::new(0);
        let out = triplet_loss(&desc, &shape(1, 1), &mut miner).unwrap();
        let loss: f32 = out.loss.to_scalar().unwrap();
        assert!((loss - 0.146_446_6).abs() < 1e-5, "{loss}");
        assert!(out.per_anchor[0].abs() < 1e-6);
        assert!((out.per_anchor[1] - 0.292_893_2).abs() < 1e-5);
    }

    #[test]
    fn hard_miner_picks_the_most_similar_negative() {
        // One anchor (1,0), positive (1,0), negatives (0,1) [s=0] and (1,1) [s=0.7071].
        // Hardest negative is the second: loss = 0.7071 − 1 + 1 = 0.7071.
        let dev = Device::Cpu;
        let rows = [1.0f32, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        let desc = Tensor::from_slice(&rows, (4, 2), &dev).unwrap();
        let shape = TripletShape {
            anchors: 1,
            positives: 1,
            negatives: 2,
            margin: 1.0,
            require_distinct_candidates: true,
        };
        let out = triplet_loss(&desc, &shape, &mut HardMiner).unwrap();
        assert!((out.per_anchor[0] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-5);
    }

    #[test]
    fn gradient_reaches_the_descriptors() {
        let dev = Device::Cpu;
        let v =
            candle_core::Var::from_slice(&[1.0f32, 0.2, 0.9, 0.1, 0.1, 1.0], (3, 2), &dev).unwrap();
        let shape = TripletShape {
            anchors: 1,
            positives: 1,
            negatives: 1,
            margin: 1.0,
            require_distinct_candidates: true,
        };
        let out = triplet_loss(v.as_tensor(), &shape, &mut HardMiner).unwrap();
        let grads = out.loss.backward().unwrap();
        let g: Vec<f32> = grads
            .get(&v)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(g.iter().any(|x| x.abs() > 1e-4), "{g:?}");
    }

    #[test]
    fn wrong_batch_size_is_an_error() {
        let desc = Tensor::zeros((5, 2), DType::F32, &Device::Cpu).unwrap();
        let err = triplet_loss(&desc, &shape(1, 1), &mut HardMiner)
            .err()
            .unwrap();
        assert!(err.to_string().contains("expected 6"), "{err}");
    }
}
