//! Evaluation relevance cached on disk: `<dir>/relevance-<sha256>.npy`, keyed by the rule, the
//! network size and the ordered frame paths, written atomically (temp file in the same directory,
//! then rename), so an interrupted run never leaves a partial matrix behind.

use crate::dataset::Frame;
use crate::error::{DatasetError, Result};
use crate::relevance::RelevanceRule;
use npyz::WriterBuilder;
use sha2::{Digest, Sha256};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes a row-major `n×n` f32 matrix as `.npy` (`<f4`, C order), atomically.
pub fn write_matrix_npy(path: &Path, data: &[f32], n: usize) -> Result<()> {
    assert_eq!(data.len(), n * n, "matrix size");
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let io = |e| DatasetError::io(path, e);
    let mut tmp = tempfile::NamedTempFile::new_in(&dir).map_err(io)?;
    {
        let mut writer = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .shape(&[n as u64, n as u64])
            .writer(std::io::BufWriter::new(tmp.as_file_mut()))
            .begin_nd()
            .map_err(io)?;
        writer.extend(data.iter().copied()).map_err(io)?;
        writer.finish().map_err(io)?;
    }
    tmp.as_file_mut().flush().map_err(io)?;
    tmp.persist(path).map_err(|e| io(e.error))?;
    Ok(())
}

/// Reads a square `<f4` `.npy` matrix; returns `(data, n)`.
pub fn read_matrix_npy(path: &Path) -> Result<(Vec<f32>, usize)> {
    let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .map_err(|e| DatasetError::format(path, format!("not a valid .npy file: {e}")))?;
    let shape = npy.shape().to_vec();
    if npy.dtype().descr().trim_matches('\'') != "<f4" || shape.len() != 2 || shape[0] != shape[1] {
        return Err(DatasetError::format(path, "expected a square <f4 matrix"));
    }
    let data: Vec<f32> = npy
        .into_vec()
        .map_err(|e| DatasetError::format(path, format!("truncated matrix: {e}")))?;
    Ok((data, shape[0] as usize))
}

/// A directory of cached relevance matrices.
#[derive(Debug, Clone)]
pub struct RelevanceCache {
    dir: PathBuf,
}

impl RelevanceCache {
    /// A cache in `dir` (created on first write).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        RelevanceCache { dir: dir.into() }
    }

    /// The cache file for this rule, size and frame list.
    pub fn path_for(&self, rule: &RelevanceRule, size: [usize; 2], frames: &[&Frame]) -> PathBuf {
        let mut hash = Sha256::new();
        hash.update(b"viper-relevance-v1\n");
        hash.update(rule.describe().as_bytes());
        hash.update(format!("\n{}x{}\n", size[0], size[1]).as_bytes());
        for frame in frames {
            hash.update(frame.image.to_string_lossy().as_bytes());
            hash.update(b"\n");
        }
        let hex: String = hash.finalize()[..16]
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        self.dir.join(format!("relevance-{hex}.npy"))
    }

    /// The cached matrix if present and of the right size, otherwise `compute()` stored atomically.
    pub fn get_or_compute(
        &self,
        rule: &RelevanceRule,
        size: [usize; 2],
        frames: &[&Frame],
        compute: impl FnOnce() -> Result<Vec<f32>>,
    ) -> Result<Vec<f32>> {
        let path = self.path_for(rule, size, frames);
        if path.is_file() {
            if let Ok((data, n)) = read_matrix_npy(&path) {
                if n == frames.len() {
                    return Ok(data);
                }
            }
        }
        let data = compute()?;
        std::fs::create_dir_all(&self.dir).map_err(|e| DatasetError::io(&self.dir, e))?;
        write_matrix_npy(&path, &data, frames.len())?;
        Ok(data)
    }
}
