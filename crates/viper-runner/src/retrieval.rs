//! Top-1 retrieval with a finished run's final model: what Fig. 3 of the paper shows.
//!
//! [`FinalModel::load`] rebuilds the model of a run directory from `spec.json` and the last
//! checkpoint (`checkpoint/model.safetensors`, written after the last environment, before
//! `result.json`). [`FinalModel::test_descriptors`] describes the test frames of one environment
//! exactly as the evaluation does (served order, the profile's input size, eval mode, L2
//! normalisation), so the cosine similarities behind [`top1`] are those behind the run's
//! R@100P. [`TestJudge`] says whether a retrieved frame is relevant by the dataset's test rule
//! (the evaluation's mask) and how far it is from the query (frames, metres or sIoU).

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use viper_datasets::{ChwImage, Dataset, DatasetSpec, Frame, FrameGeometry, RelevanceRule, Split};
use viper_models::{AggregatorKind, Model, ModelProfile};

use crate::run::{RunDir, RunSpec};

/// A run's final model with the dataset it was trained on.
pub struct FinalModel {
    spec: RunSpec,
    dataset: Dataset,
    model: Model,
    size: [usize; 2],
}

impl FinalModel {
    /// Loads the final model of the finished run in `run_dir` (it must hold `result.json`, so
    /// the checkpoint is the one written after the last environment).
    pub fn load(run_dir: &Path) -> anyhow::Result<Self> {
        let dir = RunDir::new(run_dir);
        anyhow::ensure!(
            dir.result().is_file(),
            "{} is not a finished run (no result.json); finish it with `viper train --resume {}`",
            run_dir.display(),
            run_dir.display()
        );
        let spec = dir.read_spec()?;
        let weights = dir.checkpoint().join("model.safetensors");
        anyhow::ensure!(
            weights.is_file(),
            "{} has no final model: {} is missing",
            run_dir.display(),
            weights.display()
        );
        let dataset_spec = DatasetSpec::resolve(&spec.dataset)
            .with_context(|| format!("dataset of the run in {}", run_dir.display()))?;
        let dataset = Dataset::open(&spec.root, dataset_spec).with_context(|| {
            format!(
                "opening dataset {} under {} (from {})",
                spec.dataset,
                spec.root.display(),
                dir.spec().display()
            )
        })?;
        let profile = ModelProfile::load(&spec.profile).map_err(|e| anyhow::anyhow!("{e}"))?;
        let aggregator: AggregatorKind = spec
            .aggregator
            .parse()
            .map_err(|e: String| anyhow::anyhow!("{}: {e}", dir.spec().display()))?;
        let model = Model::new(&profile, aggregator, spec.seed, DType::F32, &Device::Cpu)?;
        model
            .load(&weights)
            .with_context(|| format!("loading {}", weights.display()))?;
        let size = [profile.input_height, profile.input_width];
        Ok(Self {
            spec,
            dataset,
            model,
            size,
        })
    }

    /// What the run was.
    pub fn spec(&self) -> &RunSpec {
        &self.spec
    }

    /// The run's dataset.
    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    /// L2-normalised descriptors (N×d) of the test frames of `env`, in served order
    /// ([`Dataset::frames`] with [`Split::Test`]), computed as the evaluation computes them.
    pub fn test_descriptors(&self, env: &str) -> anyhow::Result<Tensor> {
        let quiet = indicatif::ProgressBar::hidden();
        crate::trainer::eval::describe(&self.model, &self.dataset, env, self.size, &quiet)
    }

    /// The top-1 database frame of every test query of `env` (see [`top1`]).
    pub fn top1(&self, env: &str) -> anyhow::Result<Vec<Match>> {
        top1(&self.test_descriptors(env)?)
    }
}

/// One retrieved frame: its index in the served test frames and its cosine similarity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Index of the retrieved frame.
    pub index: usize,
    /// Cosine similarity to the query.
    pub similarity: f32,
}

/// Rows of the similarity matrix computed at once (bounds memory at `ROWS × N` floats).
const ROWS: usize = 512;

/// For each row q of the L2-normalised descriptors `g` (N×d): the other frame j ≠ q with the
/// largest cosine `g_q · g_j` (the lowest index among ties). The query itself is left out: as a
/// database entry it is the trivial match (the evaluation gives it similarity 0 and relevance 0).
pub fn top1(g: &Tensor) -> anyhow::Result<Vec<Match>> {
    let (n, _) = g.dims2()?;
    anyhow::ensure!(n >= 2, "top-1 retrieval needs at least 2 frames, got {n}");
    let gt = g.t()?.contiguous()?;
    let mut out = Vec::with_capacity(n);
    for start in (0..n).step_by(ROWS) {
        let rows = ROWS.min(n - start);
        let sim: Vec<Vec<f32>> = g
            .narrow(0, start, rows)?
            .matmul(&gt)?
            .to_dtype(DType::F32)?
            .to_vec2()?;
        for (k, row) in sim.iter().enumerate() {
            let q = start + k;
            let mut best: Option<Match> = None;
            for (j, &s) in row.iter().enumerate() {
                anyhow::ensure!(s.is_finite(), "non-finite similarity of frames {q} and {j}");
                if j != q && best.is_none_or(|b| s > b.similarity) {
                    best = Some(Match {
                        index: j,
                        similarity: s,
                    });
                }
            }
            out.push(best.expect("n >= 2 leaves a candidate"));
        }
    }
    Ok(out)
}

/// How far a retrieved frame is from its query, in the dataset's own terms (Fig. 3's numbers).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Separation {
    /// Nordland: |Δ frame number|.
    Frames(u64),
    /// RobotCar: distance in metres and heading difference in degrees (wrapped).
    Metres {
        /// Euclidean distance, m.
        distance: f64,
        /// |Δ heading|, degrees in [0, 180].
        heading_deg: f64,
    },
    /// TartanAir: sIoU(query → match).
    Siou(f32),
}

impl fmt::Display for Separation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Separation::Frames(d) => write!(f, "Δ {d} frame{}", if *d == 1 { "" } else { "s" }),
            Separation::Metres {
                distance,
                heading_deg,
            } => write!(f, "{distance:.1} m, {heading_deg:.0}°"),
            Separation::Siou(s) => write!(f, "sIoU {s:.2}"),
        }
    }
}

/// The test frames of one environment with their geometry: the evaluation's relevance rule on
/// single pairs.
pub struct TestJudge {
    rule: RelevanceRule,
    frames: Vec<Frame>,
    geometry: Vec<FrameGeometry>,
}

impl TestJudge {
    /// Loads the served test frames of `env` and their geometry (TartanAir: depth and pose).
    pub fn new(dataset: &Dataset, env: &str) -> anyhow::Result<Self> {
        let frames = dataset.frames(Split::Test, env)?;
        anyhow::ensure!(!frames.is_empty(), "environment {env} has no test frames");
        let geometry = dataset
            .geometries(env, &frames)
            .with_context(|| format!("geometry of the test frames of {env}"))?;
        Ok(Self {
            rule: dataset.relevance_rule(),
            frames: frames.into_iter().cloned().collect(),
            geometry,
        })
    }

    /// The served test frames.
    pub fn frames(&self) -> &[Frame] {
        &self.frames
    }

    /// Whether frame `m` is relevant to query `q` by the test rule, as in the evaluation's mask
    /// (`RelevanceRule::test_mask`): `q ≠ m` and the raw relevance passes the test cut.
    pub fn relevant(&self, q: usize, m: usize) -> bool {
        q != m
            && self
                .rule
                .test_cut()
                .admits(self.rule.relevance(&self.geometry[q], &self.geometry[m]))
    }

    /// How far frame `m` is from query `q`.
    pub fn separation(&self, q: usize, m: usize) -> Separation {
        match (&self.geometry[q], &self.geometry[m]) {
            (FrameGeometry::FrameNumber(a), FrameGeometry::FrameNumber(b)) => {
                Separation::Frames(a.abs_diff(*b))
            }
            (
                FrameGeometry::Place {
                    northing: na,
                    easting: ea,
                    heading_deg: ha,
                },
                FrameGeometry::Place {
                    northing: nb,
                    easting: eb,
                    heading_deg: hb,
                },
            ) => {
                let m = (ha - hb).abs().rem_euclid(360.0);
                Separation::Metres {
                    distance: ((na - nb).powi(2) + (ea - eb).powi(2)).sqrt(),
                    heading_deg: m.min(360.0 - m),
                }
            }
            (a, b) => Separation::Siou(self.rule.relevance(a, b)),
        }
    }
}

/// A frame's image for display: what the network sees (the dataset's crop and decoding) at
/// `size` (`[H, W]`), as 8-bit RGB rows.
pub fn display_image(
    dataset: &Dataset,
    frame: &Frame,
    size: [usize; 2],
) -> anyhow::Result<RgbImage> {
    let ChwImage {
        height,
        width,
        data,
    } = dataset
        .load_image(frame, size)
        .with_context(|| format!("decoding {}", frame.image.display()))?;
    let plane = height * width;
    let to_u8 = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    let pixels = (0..plane)
        .map(|p| {
            [
                to_u8(data[p]),
                to_u8(data[plane + p]),
                to_u8(data[2 * plane + p]),
            ]
        })
        .collect();
    Ok(RgbImage {
        height,
        width,
        pixels,
        source: frame.image.clone(),
    })
}

/// An 8-bit RGB image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height × width` pixels.
    pub pixels: Vec<[u8; 3]>,
    /// The file it was decoded from.
    pub source: PathBuf,
}
