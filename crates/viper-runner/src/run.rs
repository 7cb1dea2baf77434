//! A run: its identity ([`RunSpec`], hashed for reuse), its directory layout ([`RunDir`]) and its
//! result file ([`RunResult`], `result.json`).
//!
//! ```text
//! RUN_DIR/
//!   spec.json            the RunSpec (written first; `--resume` reads it)
//!   result.json          written once, at the end (atomically)
//!   progress.json        evaluation rows and timings so far (atomically, after each environment)
//!   train.log            one line per event (append-only)
//!   checkpoint/          the last good checkpoint (replaced atomically as a whole directory)
//! ```

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::method::MethodConfig;

/// Everything that determines a run's numbers. Two runs with the same hash are interchangeable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// Dataset spec name (`robotcar`, `nordland`, `tartanair`) or path.
    pub dataset: String,
    /// Dataset root directory.
    pub root: PathBuf,
    /// The full method config (not just its name: edits change the hash).
    pub method: MethodConfig,
    /// `gem` or `netvlad`.
    pub aggregator: String,
    /// Model profile (`quick`, `cpu`, `paper`).
    pub profile: String,
    /// Seed of every random choice.
    pub seed: u64,
    /// Checkpoint every this many optimizer steps (0: only after each environment).
    #[serde(default)]
    pub checkpoint_every: u64,
}

impl RunSpec {
    /// SHA-256 (hex) of the canonical JSON of the spec (keys sorted, no whitespace). The dataset
    /// spec and model profile enter by their resolved contents (a spec file edited → new hash;
    /// the same spec by name or by path → same hash); the root and checkpoint interval are left
    /// out, so the same data moved elsewhere keeps its runs.
    pub fn hash(&self) -> String {
        let mut value = serde_json::to_value(self).expect("RunSpec serialises");
        if let Some(map) = value.as_object_mut() {
            map.remove("root");
            map.remove("checkpoint_every");
            if let Ok(spec) = viper_datasets::DatasetSpec::resolve(&self.dataset) {
                map.insert(
                    "dataset".into(),
                    serde_json::to_value(spec).expect("spec serialises"),
                );
            }
            if let Ok(profile) = viper_models::ModelProfile::load(&self.profile) {
                map.insert(
                    "profile".into(),
                    serde_json::to_value(profile).expect("profile serialises"),
                );
            }
        }
        canonical_hash(&value)
    }
}

/// SHA-256 (hex) of a JSON value printed with sorted keys and no whitespace.
pub fn canonical_hash(value: &serde_json::Value) -> String {
    // serde_json's Map is a BTreeMap (no `preserve_order` feature), so printing sorts keys.
    let text = serde_json::to_string(value).expect("JSON value prints");
    let digest = Sha256::digest(text.as_bytes());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// The contents of `result.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// Schema version of this file.
    pub schema: u32,
    /// What was run.
    pub spec: RunSpec,
    /// [`RunSpec::hash`], for run reuse.
    pub spec_hash: String,
    /// Environment names in training order.
    pub environments: Vec<String>,
    /// R@100P: `matrix[i][j]` after training environment i on environment j, with the
    /// before-training row as `baseline`.
    pub evaluation: viper_metrics::EvalMatrix,
    /// AP/BWT/FWT in the Díaz-Rodríguez (default) and GEM conventions.
    pub metrics: viper_metrics::ContinualMetrics,
    /// Per-environment training statistics.
    pub timings: Vec<EnvTiming>,
    /// Total wall time of the run in seconds (resumed runs: summed over sessions).
    pub wall_s: f64,
    /// Peak resident memory (VmHWM) in bytes of the last session, when the OS reports it.
    pub peak_rss_bytes: Option<u64>,
    /// `git rev-parse HEAD` of the source tree when known.
    pub git_revision: Option<String>,
    /// `viper` version.
    pub version: String,
}

/// Statistics of training one environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvTiming {
    /// Environment name.
    pub environment: String,
    /// Wall seconds spent training it (evaluation excluded).
    pub train_s: f64,
    /// Wall seconds spent evaluating after it.
    pub eval_s: f64,
    /// Optimizer steps taken.
    pub steps: u64,
    /// Steps skipped (memory < 32 frames or no valid tuple).
    pub skipped: u64,
    /// Images through the model per second of training (forward + backward).
    pub images_per_s: f64,
}

/// Paths inside a run directory.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Wraps a directory path (not created).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }
    /// The directory.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// `spec.json`.
    pub fn spec(&self) -> PathBuf {
        self.root.join("spec.json")
    }
    /// `result.json`.
    pub fn result(&self) -> PathBuf {
        self.root.join("result.json")
    }
    /// `progress.json`.
    pub fn progress(&self) -> PathBuf {
        self.root.join("progress.json")
    }
    /// `train.log`.
    pub fn log(&self) -> PathBuf {
        self.root.join("train.log")
    }
    /// `checkpoint/`.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint")
    }

    /// Reads `spec.json`.
    pub fn read_spec(&self) -> anyhow::Result<RunSpec> {
        read_json(&self.spec())
    }

    /// Reads `result.json`.
    pub fn read_result(&self) -> anyhow::Result<RunResult> {
        read_json(&self.result())
    }
}

/// Reads and parses a JSON file with the path (and line) in errors.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Peak resident set size of this process (VmHWM from `/proc/self/status`), Linux only.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm(&status)
}

fn parse_vm_hwm(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let mut parts = line["VmHWM:".len()..].split_whitespace();
    let value: u64 = parts.next()?.parse().ok()?;
    match parts.next() {
        Some("kB") => Some(value * 1024),
        _ => None,
    }
}

/// `git rev-parse HEAD` in the current directory, if git and a repository are there.
pub fn git_revision() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> RunSpec {
        RunSpec {
            dataset: "nordland".into(),
            root: "/data/nordland".into(),
            method: crate::method::builtin("viper").unwrap(),
            aggregator: "gem".into(),
            profile: "quick".into(),
            seed: 0,
            checkpoint_every: 0,
        }
    }

    #[test]
    fn canonical_hash_ignores_key_order() {
        let a: serde_json::Value = serde_json::from_str(r#"{"a":1,"b":[1,2]}"#).unwrap();
        let b: serde_json::Value = serde_json::from_str(r#"{ "b": [1, 2], "a": 1 }"#).unwrap();
        assert_eq!(canonical_hash(&a), canonical_hash(&b));
        // SHA-256 of the 2 bytes `{}` (printed by `printf '{}' | sha256sum`).
        assert_eq!(
            canonical_hash(&serde_json::json!({})),
            "44136fa355b3678a1146ad16f7e8649e94fb4fc21fe77e8310c060f61caaff8a"
        );
    }

    #[test]
    fn hash_changes_with_what_matters_only() {
        let base = spec();
        let mut moved = base.clone();
        moved.root = "/elsewhere".into();
        moved.checkpoint_every = 50;
        assert_eq!(base.hash(), moved.hash());
        let mut seeded = base.clone();
        seeded.seed = 1;
        assert_ne!(base.hash(), seeded.hash());
        let mut edited = base.clone();
        edited.method.optimizer.lr = 0.01;
        assert_ne!(base.hash(), edited.hash());
    }

    #[test]
    fn hash_follows_the_dataset_spec_contents_not_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let text = include_str!("../../../datasets-spec/nordland.toml");
        let same = dir.path().join("same.toml");
        std::fs::write(&same, text).unwrap();
        let edited = dir.path().join("edited.toml");
        std::fs::write(
            &edited,
            text.replace("epochs = [3, 3, 3, 3]", "epochs = [1, 1, 1, 1]"),
        )
        .unwrap();
        let base = spec();
        let by_path = RunSpec {
            dataset: same.display().to_string(),
            ..base.clone()
        };
        let changed = RunSpec {
            dataset: edited.display().to_string(),
            ..base.clone()
        };
        assert_eq!(base.hash(), by_path.hash());
        assert_ne!(base.hash(), changed.hash());
    }

    #[test]
    fn spec_round_trips_through_json() {
        let s = spec();
        let text = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<RunSpec>(&text).unwrap(), s);
    }

    #[test]
    fn vm_hwm_is_parsed_in_bytes() {
        let status = "Name:\tviper\nVmPeak:\t  999 kB\nVmHWM:\t    2048 kB\nVmRSS:\t 1 kB\n";
        // 2048 kB × 1024 = 2 097 152 bytes
        assert_eq!(parse_vm_hwm(status), Some(2_097_152));
        assert_eq!(parse_vm_hwm("Name: x\n"), None);
        assert!(peak_rss_bytes().unwrap_or(1) > 0);
    }

    #[test]
    fn read_json_names_the_file_on_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("result.json");
        std::fs::write(&p, "{ not json").unwrap();
        let err = format!("{:#}", read_json::<RunResult>(&p).unwrap_err());
        assert!(
            err.contains("result.json") && err.contains("line 1"),
            "{err}"
        );
    }
}
