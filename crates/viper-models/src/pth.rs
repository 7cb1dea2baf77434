//! The state dict inside a PyTorch checkpoint (`torch.save`, zip format), read with candle's
//! pickle reader, no Python: either the file is a bare `model.state_dict()` (AirLoop's and the
//! official VIPeR code's `save_model`), or a dict holding it under a key
//! (`{'model': state_dict, 'epoch': …}`). A DataParallel `module.` prefix is stripped.

use anyhow::{bail, Context};
use candle_core::pickle::{Object, PthTensors, Stack, TensorInfo};
use candle_core::{DType, Tensor};
use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};

/// Keys under which training scripts usually keep the state dict, tried first, in this order.
const STATE_DICT_KEYS: [&str; 5] = ["state_dict", "model", "model_state_dict", "net", "network"];

/// The tensors of one state dict of a `.pth` file (read lazily).
pub struct StateDict {
    path: PathBuf,
    pth: PthTensors,
    /// Name without `module.` → name in the file.
    names: BTreeMap<String, String>,
    /// The key of the top-level dict the state dict was under; `None`: the file is the state dict.
    pub key: Option<String>,
    /// Whether names carried DataParallel's `module.` prefix.
    pub stripped_module: bool,
}

impl StateDict {
    /// Open `path` and find its state dict.
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        let keys = top_level_dict_keys(path)?;
        let found = PthTensors::new(path, None)
            .with_context(|| format!("{}: cannot read the checkpoint", path.display()))?;
        let (pth, key) =
            if !found.tensor_infos().is_empty() {
                (found, None)
            } else {
                let ordered = STATE_DICT_KEYS
                    .iter()
                    .filter(|k| keys.iter().any(|have| have == *k))
                    .map(|k| k.to_string())
                    .chain(
                        keys.iter()
                            .filter(|k| !STATE_DICT_KEYS.contains(&k.as_str()))
                            .cloned(),
                    );
                let mut hit = None;
                for k in ordered {
                    let pth = PthTensors::new(path, Some(&k))
                        .with_context(|| format!("{}: cannot read entry '{k}'", path.display()))?;
                    if !pth.tensor_infos().is_empty() {
                        hit = Some((pth, Some(k)));
                        break;
                    }
                }
                match hit {
                    Some(h) => h,
                    None => bail!(
                    "{}: no state dict found: the file holds no tensors at top level and none of \
                     its dict entries is a state dict (top-level dict entries: {})",
                    path.display(),
                    if keys.is_empty() { "none".to_string() } else { keys.join(", ") }
                ),
                }
            };
        let mut names = BTreeMap::new();
        let mut stripped_module = false;
        for name in pth.tensor_infos().keys() {
            let short = match name.strip_prefix("module.") {
                Some(s) => {
                    stripped_module = true;
                    s.to_string()
                }
                None => name.clone(),
            };
            if let Some(other) = names.insert(short.clone(), name.clone()) {
                bail!(
                    "{}: tensors {other} and {name} both become {short} without the `module.` prefix",
                    path.display()
                );
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            pth,
            names,
            key,
            stripped_module,
        })
    }

    /// Tensor names (without `module.`), sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.names.keys().map(String::as_str)
    }

    /// The name as written in the file.
    pub fn file_name<'a>(&'a self, name: &'a str) -> &'a str {
        self.names.get(name).map(String::as_str).unwrap_or(name)
    }

    /// Shape and dtype of `name` (without reading its data).
    pub fn info(&self, name: &str) -> Option<&TensorInfo> {
        self.pth.tensor_infos().get(self.names.get(name)?)
    }

    /// Shape of `name`.
    pub fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.info(name).map(|i| i.layout.dims().to_vec())
    }

    /// Whether `name` is a floating-point tensor.
    pub fn is_float(&self, name: &str) -> bool {
        self.info(name)
            .is_some_and(|i| matches!(i.dtype, DType::F16 | DType::BF16 | DType::F32 | DType::F64))
    }

    /// Read `name`.
    pub fn tensor(&self, name: &str) -> anyhow::Result<Tensor> {
        let file_name = self.file_name(name);
        self.pth
            .get(file_name)
            .with_context(|| format!("{}: tensor {file_name}", self.path.display()))?
            .with_context(|| format!("{}: no tensor {file_name}", self.path.display()))
    }
}

/// The keys of the top-level pickled dict whose values are dicts (where a state dict may be);
/// also the check that `path` is a torch.save archive at all.
fn top_level_dict_keys(path: &Path) -> anyhow::Result<Vec<String>> {
    let file = std::fs::File::open(path)
        .with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    let mut zip = zip::ZipArchive::new(BufReader::new(file)).map_err(|e| {
        anyhow::anyhow!(
            "{}: not a PyTorch .pth checkpoint: torch.save writes a zip archive and this file \
             is not one ({e}); the legacy format of `_use_new_zipfile_serialization=False` \
             (PyTorch < 1.6) is not read: load and save it again with a recent PyTorch",
            path.display()
        )
    })?;
    let pkl: Vec<String> = zip
        .file_names()
        .filter_map(|n| n.ok().map(|n| n.into_owned()))
        .filter(|n| n.ends_with("data.pkl"))
        .collect();
    let [pkl] = pkl.as_slice() else {
        bail!(
            "{}: a zip archive but not a torch.save checkpoint ({} data.pkl entries, expected 1)",
            path.display(),
            pkl.len()
        );
    };
    let entry = zip
        .by_name(pkl)
        .with_context(|| format!("{}: cannot read {pkl}", path.display()))?;
    let mut stack = Stack::empty();
    let parsed = stack
        .read_loop(&mut BufReader::new(entry))
        .and_then(|_| stack.finalize())
        .map_err(|e| anyhow::anyhow!("{}: cannot parse {pkl}: {e}", path.display()))?;
    Ok(match parsed {
        Object::Dict(kv) => kv
            .into_iter()
            .filter(|(_, v)| matches!(v, Object::Dict(_)))
            .filter_map(|(k, _)| k.unicode().ok())
            .collect(),
        _ => Vec::new(),
    })
}
