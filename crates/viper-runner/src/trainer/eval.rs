//! Evaluation of one model on every environment: within-environment self-retrieval over the
//! test split, cosine similarity, R@100P per query (PROTOCOL.md, Evaluation). In a
//! multi-dataset run "every environment" is every environment of every dataset, each with its
//! own dataset's test rule; queries never cross environments, so never datasets either.

use anyhow::Context;
use candle_core::{Device, Tensor};
use indicatif::ProgressBar;
use viper_datasets::{Dataset, RelevanceCache, Split};

use super::sequence::EnvSequence;
use viper_metrics::{r100p_per_query, SquareMatrix};
use viper_models::{Mode, Model};

use super::loss::l2_normalize;

/// The test frames of one environment with their ground-truth relevance mask.
pub struct TestSet {
    /// Environment name in the run.
    pub env: String,
    /// Index of its dataset in the sequence.
    pub dataset: usize,
    /// Its name inside that dataset.
    pub local: String,
    /// Number of test frames N.
    pub n: usize,
    /// N×N relevance (diagonal false).
    pub relevant: Vec<bool>,
}

/// Builds (or reads from `cache`) the test relevance of every environment of the sequence.
pub fn load_test_sets(
    sequence: &EnvSequence,
    cache: &RelevanceCache,
) -> anyhow::Result<Vec<TestSet>> {
    let mut sets = Vec::new();
    for (index, env) in sequence.envs().iter().enumerate() {
        let (dataset, _) = sequence.env(index);
        let rule = dataset.relevance_rule();
        let size = dataset.spec().image_size;
        let local = &env.local;
        let frames = dataset.frames(Split::Test, local)?;
        anyhow::ensure!(
            !frames.is_empty(),
            "environment {} has no test frames",
            env.name
        );
        let matrix = cache.get_or_compute(&rule, size, &frames, || {
            let geometry = dataset.geometries(local, &frames)?;
            Ok(rule.matrix(&geometry, &|_| {}))
        })?;
        let n = frames.len();
        sets.push(TestSet {
            env: env.name.clone(),
            dataset: env.dataset,
            local: local.clone(),
            n,
            relevant: rule.test_mask(&matrix, n),
        });
    }
    Ok(sets)
}

/// Descriptors (N×d, L2-normalised) of the test frames of `env`, in served order.
pub fn describe(
    model: &Model,
    dataset: &Dataset,
    env: &str,
    size: [usize; 2],
    bar: &ProgressBar,
) -> anyhow::Result<Tensor> {
    let device: &Device = model.device();
    let mut parts = Vec::new();
    for batch in dataset.stream(Split::Test, env, size)? {
        let batch = batch?;
        let images = Tensor::from_vec(
            batch.images,
            (batch.frames.len(), 3, size[0], size[1]),
            device,
        )?;
        parts.push(model.forward(&images, Mode::Eval)?.detach());
        bar.inc(batch.frames.len() as u64);
    }
    anyhow::ensure!(!parts.is_empty(), "environment {env} has no test frames");
    Ok(l2_normalize(&Tensor::cat(&parts, 0)?)?)
}

/// R@100P of `model` on one test set.
pub fn evaluate_one(
    model: &Model,
    sequence: &EnvSequence,
    set: &TestSet,
    size: [usize; 2],
    bar: &ProgressBar,
) -> anyhow::Result<f64> {
    let dataset = &sequence.datasets()[set.dataset];
    let g = describe(model, dataset, &set.local, size, bar)?;
    let sim: Vec<f32> = g
        .matmul(&g.t()?)?
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    anyhow::ensure!(
        sim.iter().all(|s| s.is_finite()),
        "non-finite descriptor similarity on environment {}",
        set.env
    );
    let n = set.n;
    let sim = SquareMatrix::new(&sim, n).map_err(|e| anyhow::anyhow!("{e}"))?;
    let rel = SquareMatrix::new(&set.relevant, n).map_err(|e| anyhow::anyhow!("{e}"))?;
    r100p_per_query(sim, rel)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("R@100P on {}", set.env))
}

/// One row of the evaluation matrix: R@100P on every environment.
pub fn evaluate_all(
    model: &Model,
    sequence: &EnvSequence,
    sets: &[TestSet],
    size: [usize; 2],
    bar: &ProgressBar,
) -> anyhow::Result<Vec<f64>> {
    sets.iter()
        .map(|s| evaluate_one(model, sequence, s, size, bar))
        .collect()
}
