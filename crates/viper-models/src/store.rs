//! The parameter store: every tensor of a model (trainable weights, frozen weights and
//! BatchNorm running statistics) as a named candle `Var`, created with seeded
//! PyTorch-style initial values.
//!
//! Modules are built from a `VarBuilder` whose backend is this store, so a module asks for
//! `vb.get_with_hints(shape, "weight", init)` exactly as it would from a `VarMap`. The
//! difference is determinism: the values come from a `ChaCha8Rng` seeded from the model
//! seed and the tensor's full name, so they do not depend on the order of construction.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// Name suffixes of tensors that are state, not parameters (PyTorch "buffers").
const BUFFER_SUFFIXES: [&str; 3] = ["running_mean", "running_var", "num_batches_tracked"];

/// True when `name` is a buffer (BatchNorm running statistics), never trained.
pub fn is_buffer(name: &str) -> bool {
    BUFFER_SUFFIXES.iter().any(|s| name.ends_with(s))
}

/// Named tensors of one model, shared by the modules that read them.
#[derive(Clone, Default)]
pub struct ParamStore {
    vars: Arc<Mutex<BTreeMap<String, Var>>>,
    seed: u64,
}

impl ParamStore {
    /// An empty store whose initial values derive from `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            vars: Arc::default(),
            seed,
        }
    }

    /// A `VarBuilder` that creates (or returns) tensors of this store.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), dtype, device.clone())
    }

    /// All tensors, sorted by name.
    pub fn vars(&self) -> Vec<(String, Var)> {
        let map = self.vars.lock().unwrap_or_else(|e| e.into_inner());
        map.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
    }

    /// The tensor called `name`, if any.
    pub fn get(&self, name: &str) -> Option<Var> {
        self.vars
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(name)
            .cloned()
    }

    fn create(
        &self,
        shape: &Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        let mut rng = ChaCha8Rng::seed_from_u64(name_seed(self.seed, name));
        let n = shape.elem_count();
        let values: Vec<f64> = match init {
            Init::Const(c) => vec![c; n],
            Init::Randn { mean, stdev } => {
                let d = Normal::new(mean, stdev)
                    .map_err(|e| candle_core::Error::Msg(format!("{name}: {e}")))?;
                (0..n).map(|_| d.sample(&mut rng)).collect()
            }
            Init::Uniform { lo, up } => uniform(&mut rng, lo, up, n, name)?,
            Init::Kaiming { fan, .. } => {
                // PyTorch's default for Linear/Conv: kaiming_uniform(a = sqrt 5) = U(-1/sqrt(fan), 1/sqrt(fan)).
                let bound = 1.0 / (fan.for_shape(shape).max(1) as f64).sqrt();
                uniform(&mut rng, -bound, bound, n, name)?
            }
        };
        Tensor::from_vec(values, shape.clone(), dev)?.to_dtype(dtype)
    }
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, up: f64, n: usize, name: &str) -> Result<Vec<f64>> {
    if lo == up {
        return Ok(vec![lo; n]);
    }
    let d = Uniform::new(lo, up).map_err(|e| candle_core::Error::Msg(format!("{name}: {e}")))?;
    Ok((0..n).map(|_| d.sample(rng)).collect())
}

/// FNV-1a of the name, mixed with the model seed: a stable per-tensor seed.
fn name_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    for b in name.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

impl candle_nn::var_builder::SimpleBackend for ParamStore {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        if let Some(v) = self.get(name) {
            if v.shape() != &s {
                candle_core::bail!(
                    "tensor {name}: shape {:?} already created, {:?} requested",
                    v.dims(),
                    s.dims()
                );
            }
            return Ok(v.as_tensor().clone());
        }
        let t = self.create(&s, name, h, dtype, dev)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        self.vars
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        match self.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("tensor {name} does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.get(name).is_some()
    }
}

/// PyTorch's default init for a Linear/Conv weight of this shape: U(±1/sqrt(fan_in)).
pub fn pytorch_default(shape: &[usize]) -> Init {
    let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
    let b = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// PyTorch's default init for the bias of a Linear/Conv with this fan-in.
pub fn pytorch_bias(fan_in: usize) -> Init {
    let b = 1.0 / (fan_in.max(1) as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}
