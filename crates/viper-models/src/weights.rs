//! Reading and writing safetensors files with checks that name the offending tensor.
//!
//! * [`read_checked`] reads a file and matches it against the tensors a model expects:
//!   a missing tensor, a wrong shape or a non-float dtype is an error naming it;
//!   unexpected names are returned for the caller to report or reject.
//! * [`write_atomic`] writes tensors plus string metadata to a temporary file in the target
//!   directory and renames it into place, so a crash never leaves a partial file.

use anyhow::{bail, Context};
use candle_core::safetensors::Load;
use candle_core::{DType, Device, Tensor};
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;

/// The tensors of a file that match an expected set, and what did not match.
#[derive(Debug)]
pub struct CheckedFile {
    /// Expected name → tensor read from the file (converted to the expected dtype).
    pub tensors: BTreeMap<String, Tensor>,
    /// Names in the file that were not expected and not ignored.
    pub unexpected: Vec<String>,
    /// Names in the file that the caller chose to ignore.
    pub ignored: Vec<String>,
    /// The file's string metadata.
    pub metadata: HashMap<String, String>,
}

/// Read `path` and match it against `expected` (name → shape). `ignore(name)` marks file
/// tensors that are allowed to be left unused (e.g. a VGG classifier).
pub fn read_checked(
    path: &Path,
    expected: &BTreeMap<String, Vec<usize>>,
    dtype: DType,
    device: &Device,
    ignore: &dyn Fn(&str) -> bool,
) -> anyhow::Result<CheckedFile> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read weights {}", path.display()))?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file: {e}", path.display()))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file: {e}", path.display()))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let mut tensors = BTreeMap::new();
    let (mut unexpected, mut ignored) = (Vec::new(), Vec::new());
    let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
    names.sort();
    for name in names {
        let view = st
            .tensor(&name)
            .map_err(|e| anyhow::anyhow!("{}: tensor {name}: {e}", path.display()))?;
        let Some(shape) = expected.get(&name) else {
            if ignore(&name) {
                ignored.push(name);
            } else {
                unexpected.push(name);
            }
            continue;
        };
        if !matches!(
            view.dtype(),
            Dtype::F16 | Dtype::BF16 | Dtype::F32 | Dtype::F64
        ) {
            bail!(
                "{}: tensor {name} has dtype {:?}, expected a float type (F32)",
                path.display(),
                view.dtype()
            );
        }
        if view.shape() != shape.as_slice() {
            bail!(
                "{}: tensor {name} has shape {:?}, the model expects {:?}",
                path.display(),
                view.shape(),
                shape
            );
        }
        let t = view
            .load(device)
            .and_then(|t| t.to_dtype(dtype))
            .with_context(|| format!("{}: tensor {name}", path.display()))?;
        tensors.insert(name, t);
    }
    let missing: Vec<&String> = expected
        .keys()
        .filter(|k| !tensors.contains_key(*k))
        .collect();
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(8).map(|s| s.as_str()).collect();
        bail!(
            "{}: {} tensor(s) missing: {}{}",
            path.display(),
            missing.len(),
            shown.join(", "),
            if missing.len() > 8 { ", …" } else { "" }
        );
    }
    Ok(CheckedFile {
        tensors,
        unexpected,
        ignored,
        metadata,
    })
}

/// Write `tensors` (as f32) and `metadata` to `path` atomically (temp file + rename).
pub fn write_atomic(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> anyhow::Result<()> {
    let f32s: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), t.to_dtype(DType::F32)?.contiguous()?)))
        .collect::<candle_core::Result<_>>()?;
    let bytes = safetensors::serialize(f32s.iter().map(|(n, t)| (n.as_str(), t)), Some(metadata))
        .with_context(|| format!("cannot encode {}", path.display()))?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("cannot create a file in {}", dir.display()))?;
    tmp.write_all(&bytes)
        .with_context(|| format!("cannot write {}", path.display()))?;
    tmp.persist(path)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {}", path.display(), e.error))?;
    Ok(())
}

/// The string metadata of a safetensors file (reads only the header).
pub fn read_metadata(path: &Path) -> anyhow::Result<HashMap<String, String>> {
    use std::io::Read;
    let mut f = std::fs::File::open(path)
        .with_context(|| format!("cannot read weights {}", path.display()))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|_| {
        anyhow::anyhow!(
            "{}: not a valid safetensors file (too short)",
            path.display()
        )
    })?;
    let n = u64::from_le_bytes(len);
    if n > 100_000_000 {
        bail!(
            "{}: not a valid safetensors file (header of {n} bytes)",
            path.display()
        );
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|_| {
        anyhow::anyhow!(
            "{}: not a valid safetensors file (truncated header)",
            path.display()
        )
    })?;
    let json: serde_json::Value = serde_json::from_slice(&header).map_err(|e| {
        anyhow::anyhow!(
            "{}: not a valid safetensors file (header: {e})",
            path.display()
        )
    })?;
    let mut out = HashMap::new();
    if let Some(meta) = json.get("__metadata__").and_then(|m| m.as_object()) {
        for (k, v) in meta {
            if let Some(s) = v.as_str() {
                out.insert(k.clone(), s.to_string());
            }
        }
    }
    Ok(out)
}
