//! Saving and restoring a regularizer's state: `<dir>/regularizers.safetensors` (tensors) and
//! `<dir>/regularizers.json` (counters, plus the tensor names so a mismatched pair is detected).
//! Each file is written to a temporary file in `dir` and renamed into place, so a crash never
//! leaves a partial file.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::term::{Regularizer, TermState};

/// File name of the tensors.
pub const TENSORS_FILE: &str = "regularizers.safetensors";
/// File name of the counters.
pub const COUNTERS_FILE: &str = "regularizers.json";
const FORMAT_VERSION: u32 = 1;

#[derive(Serialize, Deserialize)]
struct CountersFile {
    format_version: u32,
    regularizer: String,
    tensor_names: Vec<String>,
    counters: serde_json::Value,
}

/// Writes `reg`'s state into `dir` (created if missing).
pub fn save_state(reg: &dyn Regularizer, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("creating the state directory {}", dir.display()))?;
    let state = reg.export_state()?;
    let tensors: HashMap<String, Tensor> = state
        .tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.contiguous()?)))
        .collect::<Result<_>>()?;
    let tensors_path = dir.join(TENSORS_FILE);
    let tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("creating a temporary file in {}", dir.display()))?;
    candle_core::safetensors::save(&tensors, tmp.path())
        .with_context(|| format!("writing {}", tensors_path.display()))?;
    tmp.persist(&tensors_path)
        .with_context(|| format!("renaming into {}", tensors_path.display()))?;

    let counters = CountersFile {
        format_version: FORMAT_VERSION,
        regularizer: reg.name().to_string(),
        tensor_names: state.tensors.keys().cloned().collect(),
        counters: state.counters,
    };
    let counters_path = dir.join(COUNTERS_FILE);
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("creating a temporary file in {}", dir.display()))?;
    serde_json::to_writer_pretty(&mut tmp, &counters)?;
    tmp.write_all(b"\n")?;
    tmp.persist(&counters_path)
        .with_context(|| format!("renaming into {}", counters_path.display()))?;
    Ok(())
}

/// Restores a state written by [`save_state`] into `reg`, placing tensors on `device`.
pub fn load_state(reg: &mut dyn Regularizer, dir: &Path, device: &Device) -> Result<()> {
    let counters_path: PathBuf = dir.join(COUNTERS_FILE);
    let text = std::fs::read_to_string(&counters_path)
        .with_context(|| format!("reading {}", counters_path.display()))?;
    let file: CountersFile = serde_json::from_str(&text)
        .with_context(|| format!("parsing {}", counters_path.display()))?;
    if file.format_version != FORMAT_VERSION {
        bail!(
            "{}: format_version {} is not supported (expected {FORMAT_VERSION})",
            counters_path.display(),
            file.format_version
        );
    }
    if file.regularizer != reg.name() {
        bail!(
            "{}: the state belongs to a {:?}, not a {:?}",
            counters_path.display(),
            file.regularizer,
            reg.name()
        );
    }
    let tensors_path = dir.join(TENSORS_FILE);
    let bytes = std::fs::read(&tensors_path)
        .with_context(|| format!("reading {}", tensors_path.display()))?;
    let tensors: BTreeMap<String, Tensor> = candle_core::safetensors::load_buffer(&bytes, device)
        .with_context(|| format!("parsing {}", tensors_path.display()))?
        .into_iter()
        .collect();
    let names: Vec<&String> = tensors.keys().collect();
    let listed: Vec<&String> = file.tensor_names.iter().collect();
    if names != listed {
        bail!(
            "{} holds {} tensors but {} lists {}: the two files are from different saves",
            tensors_path.display(),
            names.len(),
            counters_path.display(),
            listed.len()
        );
    }
    reg.import_state(
        TermState {
            tensors,
            counters: file.counters,
        },
        device,
    )
    .with_context(|| format!("restoring the regularizer state from {}", dir.display()))
}
