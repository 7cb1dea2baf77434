//! `viper metrics ...`: the evaluation metrics on files, for scripts and for checking numbers
//! produced elsewhere (e.g. by the PyTorch AirLoop code).
//!
//! - `r100p --similarity S.npy --relevance G.npy --threshold T [--mode per-query|global]`
//!   prints `{"r100p": <value>, "mode": "...", "n": N}`.
//! - `recall --similarity S.npy --relevance G.npy --threshold T [--k 1,5,10]` prints
//!   `{"recall": {"1": .., "5": .., "10": ..}, "evaluated_queries": M, "n": N}`.
//! - `continual --matrix P.json` prints `{"ap", "bwt", "fwt", "gem_acc", "gem_bwt"}` and
//!   `gem_fwt` when P.json has a baseline row.
//!
//! Every result is one JSON object on one line of stdout; any bad input is one error line
//! naming the file (exit code 2, from `main`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::{Args, Subcommand, ValueEnum};
use serde::Serialize;
use viper_metrics::{r100p_global, r100p_per_query, recall_at_k, EvalMatrix, SquareMatrix};
use viper_runner::npy::{read_matrix, FloatMatrix, Matrix};

/// `viper metrics`: place-recognition and continual-learning metrics on files.
#[derive(Args)]
pub struct MetricsArgs {
    #[command(subcommand)]
    command: MetricsCommand,
}

#[derive(Subcommand)]
enum MetricsCommand {
    /// Recall at 100% precision of an N×N similarity matrix against an N×N relevance matrix.
    R100p(R100pArgs),
    /// Recall@k of an N×N similarity matrix against an N×N relevance matrix.
    Recall(RecallArgs),
    /// AP / BWT / FWT (Díaz-Rodríguez) and GEM ACC / BWT / FWT of an evaluation matrix.
    Continual(ContinualArgs),
}

/// The similarity and relevance inputs shared by the retrieval metrics.
#[derive(Args)]
struct PairInputs {
    /// N×N similarity matrix (.npy, float32 or float64), e.g. cosine similarities.
    #[arg(long, value_name = "S.npy")]
    similarity: PathBuf,
    /// N×N ground-truth relevance matrix (.npy, float32 or float64).
    #[arg(long, value_name = "G.npy")]
    relevance: PathBuf,
    /// A pair is relevant when G > THRESHOLD (strictly).
    #[arg(long, value_name = "THRESHOLD", allow_negative_numbers = true)]
    threshold: f64,
}

#[derive(Args)]
struct R100pArgs {
    #[command(flatten)]
    inputs: PairInputs,
    /// per-query: AirLoop/VIPeR definition (the paper's numbers); global: one threshold for
    /// all pairs.
    #[arg(long, value_enum, default_value_t = Mode::PerQuery)]
    mode: Mode,
}

#[derive(Args)]
struct RecallArgs {
    #[command(flatten)]
    inputs: PairInputs,
    /// Cut-offs, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = viper_metrics::DEFAULT_KS)]
    k: Vec<usize>,
}

#[derive(Args)]
struct ContinualArgs {
    /// JSON file `{"matrix": [[..], ..], "baseline": [..]}`: matrix T×T (row i = after
    /// training environment i), baseline (optional) = the scores before any training.
    #[arg(long, value_name = "P.json")]
    matrix: PathBuf,
}

#[derive(Clone, Copy, ValueEnum)]
enum Mode {
    /// Per query: self-pairs stay in the ranking as irrelevant entries with similarity 0.
    PerQuery,
    /// One threshold over all pairs: self-pairs left out.
    Global,
}

impl Mode {
    fn name(self) -> &'static str {
        match self {
            Mode::PerQuery => "per-query",
            Mode::Global => "global",
        }
    }
}

/// Runs `viper metrics ...`.
pub fn run(args: MetricsArgs) -> anyhow::Result<()> {
    let output = match args.command {
        MetricsCommand::R100p(a) => r100p(&a)?,
        MetricsCommand::Recall(a) => recall(&a)?,
        MetricsCommand::Continual(a) => continual(&a.matrix)?,
    };
    println!("{output}");
    Ok(())
}

/// Similarity in its stored precision plus the boolean relevance mask `G > threshold`.
struct Pairs {
    n: usize,
    similarity: FloatMatrix,
    relevant: Matrix<bool>,
}

impl PairInputs {
    fn load(&self) -> anyhow::Result<Pairs> {
        if !self.threshold.is_finite() {
            bail!(
                "--threshold must be a finite number, got {}",
                self.threshold
            );
        }
        let similarity = read_matrix(&self.similarity)?;
        let n = similarity.ensure_square(&self.similarity)?;
        let relevance = read_matrix(&self.relevance)?;
        let (rows, cols) = relevance.shape();
        if (rows, cols) != (n, n) {
            bail!(
                "{}: shape {rows}×{cols} does not match the similarity matrix {} ({n}×{n})",
                self.relevance.display(),
                self.similarity.display()
            );
        }
        let threshold = self.threshold;
        let relevant = relevance.map(|g| g > threshold);
        Ok(Pairs {
            n,
            similarity,
            relevant,
        })
    }
}

/// Runs `metric` on the stored precision of the similarity matrix.
macro_rules! with_similarity {
    ($pairs:expr, |$sim:ident, $rel:ident| $body:expr) => {{
        let pairs = &$pairs;
        let $rel = SquareMatrix::new(&pairs.relevant.data, pairs.n)?;
        match &pairs.similarity {
            FloatMatrix::F32(m) => {
                let $sim = SquareMatrix::new(&m.data, pairs.n)?;
                $body
            }
            FloatMatrix::F64(m) => {
                let $sim = SquareMatrix::new(&m.data, pairs.n)?;
                $body
            }
        }
    }};
}

/// `viper metrics r100p` output; a struct so the keys keep this order.
#[derive(Serialize)]
struct R100pOutput {
    r100p: f64,
    mode: &'static str,
    n: usize,
}

fn r100p(args: &R100pArgs) -> anyhow::Result<String> {
    let pairs = args.inputs.load()?;
    let value = with_similarity!(pairs, |sim, rel| match args.mode {
        Mode::PerQuery => r100p_per_query(sim, rel)?,
        Mode::Global => r100p_global(sim, rel)?,
    });
    let out = R100pOutput {
        r100p: value,
        mode: args.mode.name(),
        n: pairs.n,
    };
    Ok(serde_json::to_string(&out)?)
}

fn recall(args: &RecallArgs) -> anyhow::Result<String> {
    if args.k.contains(&0) {
        bail!("--k: cut-offs must be at least 1");
    }
    // One entry per cut-off (duplicates would repeat a JSON key), in the order given.
    let mut ks = args.k.clone();
    let mut seen = std::collections::HashSet::new();
    ks.retain(|k| seen.insert(*k));
    let pairs = args.inputs.load()?;
    let result = with_similarity!(pairs, |sim, rel| recall_at_k(sim, rel, &ks)?);
    let out = RecallOutput {
        recall: CutOffs {
            ks: &result.ks,
            recall: &result.recall,
        },
        evaluated_queries: result.evaluated_queries,
        n: pairs.n,
    };
    Ok(serde_json::to_string(&out)?)
}

/// `viper metrics recall` output, keys in this order.
#[derive(Serialize)]
struct RecallOutput<'a> {
    recall: CutOffs<'a>,
    evaluated_queries: usize,
    n: usize,
}

/// `{"1": r1, "5": r5, ..}` in the order the cut-offs were given.
struct CutOffs<'a> {
    ks: &'a [usize],
    recall: &'a [f64],
}

impl Serialize for CutOffs<'_> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut map = serializer.serialize_map(Some(self.ks.len()))?;
        for (k, r) in self.ks.iter().zip(self.recall) {
            map.serialize_entry(&k.to_string(), r)?;
        }
        map.end()
    }
}

fn continual(path: &Path) -> anyhow::Result<String> {
    let shown = path.display();
    let text = std::fs::read_to_string(path).with_context(|| format!("{shown}: cannot read"))?;
    let matrix: EvalMatrix = serde_json::from_str(&text)
        .with_context(|| format!("{shown}: not a valid evaluation matrix"))?;
    let summary = matrix.summary();
    let out = ContinualOutput {
        ap: summary.ap,
        bwt: summary.bwt,
        fwt: summary.fwt,
        gem_acc: summary.gem_acc,
        gem_bwt: summary.gem_bwt,
        // Present whenever a baseline is given; null when T = 1 (nothing to transfer to).
        gem_fwt: matrix.baseline().map(|_| summary.gem_fwt),
    };
    Ok(serde_json::to_string(&out)?)
}

/// `viper metrics continual` output, keys in this order.
#[derive(Serialize)]
struct ContinualOutput {
    ap: f64,
    bwt: Option<f64>,
    fwt: Option<f64>,
    gem_acc: f64,
    gem_bwt: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gem_fwt: Option<Option<f64>>,
}
