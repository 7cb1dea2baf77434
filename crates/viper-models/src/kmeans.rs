//! A small seeded k-means (k-means++ seeding, Lloyd iterations), used to initialise the
//! classic NetVLAD centroids and to fit AnyLoc's VLAD vocabulary.
//!
//! No maintained pure-Rust k-means crate fits candle tensors without pulling in ndarray and
//! BLAS, so this is ~100 lines: distances by one matmul per iteration
//! (‖x‖² − 2x·c + ‖c‖²), an empty cluster is re-seeded with the point farthest from its
//! centroid. Every random choice comes from a `ChaCha8Rng` seeded by the caller.

use candle_core::{DType, Device, Result, Tensor, D};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Result of [`kmeans`].
#[derive(Debug, Clone)]
pub struct KMeans {
    /// K×C centroids, row-major.
    pub centroids: Vec<f32>,
    /// Cluster of every input row.
    pub assignment: Vec<usize>,
    /// Sum of squared distances of the rows to their centroids.
    pub inertia: f64,
}

/// Cluster the rows of `data` (n×c, row-major) into `k` clusters.
pub fn kmeans(data: &[f32], c: usize, k: usize, iterations: usize, seed: u64) -> Result<KMeans> {
    if c == 0 || !data.len().is_multiple_of(c) {
        candle_core::bail!(
            "k-means: data length {} is not a multiple of the dimension {c}",
            data.len()
        );
    }
    let n = data.len() / c;
    if k == 0 || n < k {
        candle_core::bail!("k-means: need at least k = {k} samples, got {n}");
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let row = |i: usize| &data[i * c..(i + 1) * c];
    let sq = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| ((x - y) as f64).powi(2))
            .sum::<f64>()
    };

    // k-means++ seeding: each next centre drawn with probability ∝ D(x)².
    let mut centroids: Vec<f32> = row(rng.random_range(0..n)).to_vec();
    let mut d2: Vec<f64> = (0..n).map(|i| sq(row(i), &centroids[0..c])).collect();
    for _ in 1..k {
        let total: f64 = d2.iter().sum();
        let pick = if total > 0.0 {
            let mut t = rng.random::<f64>() * total;
            let mut chosen = n - 1;
            for (i, &d) in d2.iter().enumerate() {
                if t < d {
                    chosen = i;
                    break;
                }
                t -= d;
            }
            chosen
        } else {
            rng.random_range(0..n)
        };
        let new = row(pick).to_vec();
        for (i, d) in d2.iter_mut().enumerate() {
            *d = d.min(sq(row(i), &new));
        }
        centroids.extend_from_slice(&new);
    }

    let x = Tensor::from_slice(data, (n, c), &Device::Cpu)?;
    let x_sq = x.sqr()?.sum_keepdim(1)?;
    let mut assignment = vec![0usize; n];
    let mut inertia = 0.0;
    for _ in 0..iterations.max(1) {
        let cen = Tensor::from_slice(&centroids, (k, c), &Device::Cpu)?;
        let dist = x_sq
            .broadcast_sub(&(x.matmul(&cen.t()?)? * 2.0)?)?
            .broadcast_add(&cen.sqr()?.sum(1)?.unsqueeze(0)?)?;
        let new_assign: Vec<u32> = dist.argmin(D::Minus1)?.to_dtype(DType::U32)?.to_vec1()?;
        let min_d: Vec<f32> = dist.min(D::Minus1)?.to_vec1()?;
        inertia = min_d.iter().map(|&v| v.max(0.0) as f64).sum();
        let changed = new_assign
            .iter()
            .zip(&assignment)
            .any(|(&a, &b)| a as usize != b);
        assignment = new_assign.iter().map(|&a| a as usize).collect();
        let mut sums = vec![0f64; k * c];
        let mut counts = vec![0usize; k];
        for (i, &a) in assignment.iter().enumerate() {
            counts[a] += 1;
            for (s, &v) in sums[a * c..(a + 1) * c].iter_mut().zip(row(i)) {
                *s += v as f64;
            }
        }
        let mut taken = vec![false; n];
        for j in 0..k {
            if counts[j] == 0 {
                // re-seed with the point currently farthest from its centroid
                let far = (0..n)
                    .filter(|&i| !taken[i])
                    .max_by(|&a, &b| min_d[a].total_cmp(&min_d[b]))
                    .unwrap_or(0);
                taken[far] = true;
                centroids[j * c..(j + 1) * c].copy_from_slice(row(far));
            } else {
                for (dst, s) in centroids[j * c..(j + 1) * c]
                    .iter_mut()
                    .zip(&sums[j * c..(j + 1) * c])
                {
                    *dst = (*s / counts[j] as f64) as f32;
                }
            }
        }
        if !changed && counts.iter().all(|&n| n > 0) {
            break;
        }
    }
    Ok(KMeans {
        centroids,
        assignment,
        inertia,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, Normal};

    /// Three well separated blobs in 2-D, 30 points each.
    fn blobs(seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0f32, 0.1).unwrap();
        let centres = [(0.0f32, 0.0f32), (10.0, 0.0), (0.0, 10.0)];
        let mut v = Vec::new();
        for &(cx, cy) in &centres {
            for _ in 0..30 {
                v.push(cx + noise.sample(&mut rng));
                v.push(cy + noise.sample(&mut rng));
            }
        }
        v
    }

    #[test]
    fn recovers_separated_blobs() {
        let data = blobs(1);
        let km = kmeans(&data, 2, 3, 50, 7).unwrap();
        // each blob of 30 consecutive points maps to exactly one cluster, all three distinct
        let labels: Vec<usize> = (0..3).map(|b| km.assignment[b * 30]).collect();
        for (b, &label) in labels.iter().enumerate() {
            assert!(km.assignment[b * 30..(b + 1) * 30]
                .iter()
                .all(|&a| a == label));
        }
        assert!(labels[0] != labels[1] && labels[1] != labels[2] && labels[0] != labels[2]);
        // each centroid is near its blob centre (noise sd 0.1, 30 points → mean error ~0.02)
        let c = &km.centroids;
        let near =
            |j: usize, x: f32, y: f32| (c[2 * j] - x).abs() < 0.1 && (c[2 * j + 1] - y).abs() < 0.1;
        assert!(
            near(labels[1], 10.0, 0.0) && near(labels[2], 0.0, 10.0) && near(labels[0], 0.0, 0.0)
        );
        // inertia ≈ 90 points × 2 dims × 0.01 variance ≈ 1.8
        assert!(km.inertia < 4.0, "{}", km.inertia);
    }

    #[test]
    fn same_seed_same_result_and_bad_input_is_an_error() {
        let data = blobs(2);
        let a = kmeans(&data, 2, 5, 20, 3).unwrap();
        let b = kmeans(&data, 2, 5, 20, 3).unwrap();
        assert_eq!(a.centroids, b.centroids);
        assert!(kmeans(&data[..3], 2, 1, 5, 0).is_err());
        assert!(kmeans(&data[..4], 2, 3, 5, 0).is_err());
    }
}
