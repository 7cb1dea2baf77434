//! Where a run's numbers come from, recorded in `result.json` (not in the hashed spec: none of
//! it changes what is computed, but all of it is needed to trust or reproduce a number): the
//! revision the binary was built from (embedded by `build.rs`, with a dirty flag), its version
//! and features, the machine's SIMD path and thread count, and the SHA-256 of every input file
//! the run read.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::run::{file_sha256, RunSpec};

/// `git rev-parse HEAD` of the tree this binary was built from, or `unknown`.
pub const BUILD_REVISION: &str = env!("VIPER_BUILD_REVISION");
/// `true` when that tree had uncommitted changes, `false`, or `unknown`.
pub const BUILD_DIRTY: &str = env!("VIPER_BUILD_DIRTY");

/// The `provenance` block of `result.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Revision of the source the binary was built from (`unknown` outside a git checkout).
    pub build_revision: String,
    /// Whether that source had uncommitted changes (`None`: unknown).
    pub build_dirty: Option<bool>,
    /// The binary's version (`CARGO_PKG_VERSION`).
    pub version: String,
    /// Cargo features the binary was built with (`cuda`).
    pub features: Vec<String>,
    /// CPU SIMD extensions detected at run time that the kernels can use (`avx512f`, `avx2`,
    /// `fma` on x86-64; `neon` on aarch64), or `scalar`.
    pub simd: String,
    /// Threads of the compute pool (rayon).
    pub threads: usize,
    /// Where the model ran (`cpu`, `cuda:0`).
    pub device: String,
    /// Every input file the run read, with its SHA-256 when the run started.
    pub inputs: Vec<InputFile>,
}

/// One input file of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputFile {
    /// What it is: `dataset spec`, `method`, `profile`, `init`.
    pub role: String,
    /// Its path.
    pub path: PathBuf,
    /// SHA-256 (hex) of its contents.
    pub sha256: String,
}

impl InputFile {
    /// Hashes `path` now.
    pub fn of(role: &str, path: &Path) -> anyhow::Result<Self> {
        Ok(Self {
            role: role.to_string(),
            path: path.to_path_buf(),
            sha256: file_sha256(path)?,
        })
    }
}

impl Provenance {
    /// This binary on this machine, for a run on `device` that read `inputs`.
    pub fn current(device: String, inputs: Vec<InputFile>) -> Self {
        Self {
            build_revision: BUILD_REVISION.to_string(),
            build_dirty: match BUILD_DIRTY {
                "true" => Some(true),
                "false" => Some(false),
                _ => None,
            },
            version: env!("CARGO_PKG_VERSION").to_string(),
            features: features(),
            simd: simd_path(),
            threads: rayon::current_num_threads(),
            device,
            inputs,
        }
    }
}

/// The build revision, `None` when unknown (the `git_revision` field of `result.json`).
pub fn build_revision() -> Option<String> {
    (BUILD_REVISION != "unknown").then(|| BUILD_REVISION.to_string())
}

/// Cargo features of this build that change how numbers are computed.
pub fn features() -> Vec<String> {
    let mut out = Vec::new();
    if cfg!(feature = "cuda") {
        out.push("cuda".to_string());
    }
    out
}

/// The SIMD extensions of this CPU that the kernels (gemm, viper-kernels) dispatch on.
pub fn simd_path() -> String {
    #[allow(unused_mut)]
    let mut found: Vec<&str> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            found.push("avx512f");
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            found.push("avx2");
        }
        if std::arch::is_x86_feature_detected!("fma") {
            found.push("fma");
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        if std::arch::is_aarch64_feature_detected!("neon") {
            found.push("neon");
        }
    }
    if found.is_empty() {
        "scalar".to_string()
    } else {
        found.join("+")
    }
}

/// The files a run of `spec` reads besides its data: dataset spec files and a profile file (a
/// built-in name reads none) and the initial model; `method_file` is the method's config file
/// when it was given as one (the spec keeps the resolved config, not the path).
pub fn spec_inputs(spec: &RunSpec, method_file: Option<&Path>) -> anyhow::Result<Vec<InputFile>> {
    let mut inputs = Vec::new();
    for source in spec.sources() {
        let path = Path::new(&source.dataset);
        if viper_datasets::DatasetSpec::builtin(&source.dataset).is_none() && path.is_file() {
            inputs.push(InputFile::of("dataset spec", path)?);
        }
    }
    if let Some(path) = method_file {
        inputs.push(InputFile::of("method", path)?);
    }
    let profile = Path::new(&spec.profile);
    let named = profile.components().count() == 1 && profile.extension().is_none();
    if !named && profile.is_file() {
        inputs.push(InputFile::of("profile", profile)?);
    }
    if let Some(init) = &spec.init {
        inputs.push(InputFile {
            role: "init".to_string(),
            path: init.path.clone(),
            // checked against the file when the run loads it
            sha256: init.sha256.clone(),
        });
    }
    Ok(inputs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_build_revision_is_a_commit_or_unknown() {
        let r = BUILD_REVISION;
        assert!(
            r == "unknown" || (r.len() == 40 && r.chars().all(|c| c.is_ascii_hexdigit())),
            "{r}"
        );
        assert!(["true", "false", "unknown"].contains(&BUILD_DIRTY));
        let p = Provenance::current("cpu".into(), Vec::new());
        assert!(p.threads >= 1);
        assert!(!p.simd.is_empty());
        assert_eq!(
            p.features.contains(&"cuda".to_string()),
            cfg!(feature = "cuda")
        );
    }
}
