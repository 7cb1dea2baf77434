//! The whole evaluation path through public APIs only: a synthetic Nordland-like tree is
//! written, loaded back with the real loader and the synthetic spec, its test ground truth is
//! built with the dataset's own rule, and R@100P is computed on it — once with an oracle
//! similarity (the relevance values themselves) and once with descriptors of an untrained model.

use candle_core::{DType, Device, Tensor};
use viper_datasets::{Dataset, DatasetSpec, Split};
use viper_metrics::{r100p_per_query, SquareMatrix};
use viper_models::{AggregatorKind, Mode, Model, ModelProfile};
use viper_synth::{Profile, Selection, SynthConfig};

const SPEC: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../datasets-spec/synth-nordland.toml"
);

#[test]
fn synthetic_world_loads_and_evaluates_end_to_end() -> anyhow::Result<()> {
    let root = tempfile::tempdir()?;
    let only_nordland = Selection {
        robotcar: false,
        nordland: true,
        tartanair: false,
    };
    viper_synth::generate(
        root.path(),
        &SynthConfig::profile(Profile::Quick, 7),
        only_nordland,
        false,
    )?;

    let dataset = Dataset::open(root.path(), DatasetSpec::from_file(SPEC)?)?;
    let env = dataset.spec().environments[0].clone();
    let frames = dataset.frames(Split::Test, &env)?;
    let n = frames.len();
    assert!(n >= 8, "the quick world should have test frames, got {n}");

    let rule = dataset.relevance_rule();
    let relevance = rule.matrix(&dataset.geometries(&env, &frames)?, &|_| {});
    let relevant = rule.test_mask(&relevance, n);
    let with_positive = (0..n)
        .filter(|q| relevant[q * n..(q + 1) * n].iter().any(|&r| r))
        .count();
    assert!(with_positive > 0);

    // Oracle: with similarity = relevance, every relevant frame (|Δ| ≤ 2, value ≥ 1/3) outranks
    // every irrelevant one (value ≤ 1/4), so R@100P = the share of queries that have a positive.
    let oracle = r100p_per_query(
        SquareMatrix::new(&relevance, n)?,
        SquareMatrix::new(&relevant, n)?,
    )?;
    let expected = with_positive as f64 / n as f64;
    assert!((oracle - expected).abs() < 1e-12, "{oracle} vs {expected}");

    // An untrained quick model: descriptors are finite and R@100P is a valid recall.
    let profile = ModelProfile::load("quick")?;
    let size = [profile.input_height, profile.input_width];
    let model = Model::new(&profile, AggregatorKind::Gem, 0, DType::F32, &Device::Cpu)?;
    let mut pixels = Vec::new();
    for frame in &frames {
        pixels.extend(dataset.load_image(frame, size)?.data);
    }
    let images = Tensor::from_vec(pixels, (n, 3, size[0], size[1]), &Device::Cpu)?;
    let descriptors = model.forward(&images, Mode::Eval)?;
    let norms = descriptors
        .sqr()?
        .sum_keepdim(1)?
        .sqrt()?
        .clamp(1e-8, f64::MAX)?;
    let unit = descriptors.broadcast_div(&norms)?;
    let cosine: Vec<f32> = unit.matmul(&unit.t()?)?.flatten_all()?.to_vec1()?;
    assert!(cosine.iter().all(|c| c.is_finite()));
    let recall = r100p_per_query(
        SquareMatrix::new(&cosine, n)?,
        SquareMatrix::new(&relevant, n)?,
    )?;
    assert!(
        (0.0..=expected).contains(&recall),
        "{recall} outside [0, {expected}]"
    );
    Ok(())
}
