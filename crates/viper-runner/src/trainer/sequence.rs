//! The environment sequence of a run: one dataset (S.D.M.S, the usual run) or several trained
//! one after the other (M.D.M.S, Table II), their environment lists concatenated. Every global
//! environment index maps to (dataset, local environment), so each environment keeps its own
//! dataset's relevance rule, split, thresholds and epochs.

use anyhow::Context;
use viper_datasets::{Dataset, DatasetSpec};

use crate::run::{DatasetBlock, RunSpec};

/// One environment of the sequence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EnvRef {
    /// Index of its dataset in [`EnvSequence::datasets`].
    pub dataset: usize,
    /// Its name inside that dataset.
    pub local: String,
    /// Its name in the run: the local name for one dataset, `<spec name>/<local>` for several.
    pub name: String,
}

/// The opened datasets and the global environment order.
pub struct EnvSequence {
    datasets: Vec<Dataset>,
    envs: Vec<EnvRef>,
}

impl EnvSequence {
    /// Opens every dataset of `spec` in training order.
    pub fn open(spec: &RunSpec) -> anyhow::Result<Self> {
        let mut datasets = Vec::new();
        for source in spec.sources() {
            let dataset_spec = DatasetSpec::resolve(&source.dataset)?;
            let dataset = Dataset::open(&source.root, dataset_spec).with_context(|| {
                format!(
                    "opening dataset {} under {}",
                    source.dataset,
                    source.root.display()
                )
            })?;
            datasets.push(dataset);
        }
        Self::new(datasets)
    }

    /// The sequence of `datasets`' environments, in order. Names must stay unique.
    pub fn new(datasets: Vec<Dataset>) -> anyhow::Result<Self> {
        let multi = datasets.len() > 1;
        let mut envs: Vec<EnvRef> = Vec::new();
        for (d, dataset) in datasets.iter().enumerate() {
            for local in &dataset.spec().environments {
                let name = if multi {
                    format!("{}/{local}", dataset.spec().name)
                } else {
                    local.clone()
                };
                anyhow::ensure!(
                    envs.iter().all(|e| e.name != name),
                    "environment {name} appears twice in the run (is a dataset listed twice?)"
                );
                envs.push(EnvRef {
                    dataset: d,
                    local: local.clone(),
                    name,
                });
            }
        }
        Ok(Self { datasets, envs })
    }

    /// The datasets in training order.
    pub fn datasets(&self) -> &[Dataset] {
        &self.datasets
    }

    /// The environments in training order.
    pub fn envs(&self) -> &[EnvRef] {
        &self.envs
    }

    /// Environment `env` (global index) and its dataset.
    pub fn env(&self, env: usize) -> (&Dataset, &EnvRef) {
        let e = &self.envs[env];
        (&self.datasets[e.dataset], e)
    }

    /// Number of environments T.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether the sequence has no environment.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Global environment names in training order.
    pub fn names(&self) -> Vec<String> {
        self.envs.iter().map(|e| e.name.clone()).collect()
    }

    /// Epochs of every environment, each from its own dataset's spec.
    pub fn epochs(&self) -> Vec<u32> {
        self.datasets
            .iter()
            .flat_map(|d| {
                let mut e = d.spec().epochs();
                // A spec with fewer epochs than environments trains the rest once (as before).
                e.resize(d.spec().environments.len(), 1);
                e
            })
            .collect()
    }

    /// Multi-dataset runs: the block of environments of each dataset; empty for one dataset.
    pub fn blocks(&self) -> Vec<DatasetBlock> {
        if self.datasets.len() < 2 {
            return Vec::new();
        }
        let mut start = 0;
        self.datasets
            .iter()
            .map(|d| {
                let len = d.spec().environments.len();
                let block = DatasetBlock {
                    dataset: d.spec().name.clone(),
                    start,
                    len,
                };
                start += len;
                block
            })
            .collect()
    }
}
