//! The quadratic penalty shared by RMAS, MAS, EWC and SI (AirLoop's `L2RegLoss`):
//! `Σ_params Σ_elems Ω̄_old ⊙ (θ − θ*)²`, with Ω̄_old the plain mean of the importances of all
//! previous environments (zero in the first) and θ* the parameters at the start of the current
//! environment. No ½ factor, no normalisation by parameter count.

use std::collections::BTreeMap;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use viper_kernels::elementwise::{anchored_square_sum, running_mean, SampleMap};

use crate::term::{snapshot, NamedVars, TermState};

/// Per-parameter importance bookkeeping and the penalty built from it.
#[derive(Default)]
pub(crate) struct ImportanceAnchor {
    /// Environment in progress, if any.
    env: Option<usize>,
    /// θ*: parameters at the start of the environment.
    theta_star: BTreeMap<String, Tensor>,
    /// Ω of the environment in progress.
    omega_current: BTreeMap<String, Tensor>,
    /// Σ of the Ω of the finished environments.
    omega_old_sum: BTreeMap<String, Tensor>,
    /// Ω̄_old = Σ / finished (recomputed, never saved).
    omega_old_mean: BTreeMap<String, Tensor>,
    /// Number of finished environments whose Ω is in `omega_old_sum`.
    finished: usize,
    /// Images (or steps) averaged into `omega_current`.
    seen: f64,
    /// Upper bound applied to Ω̄_old (None: unbounded). Not saved: it comes from the config.
    omega_cap: Option<f64>,
}

#[derive(Serialize, Deserialize)]
struct AnchorCounters {
    env: Option<usize>,
    finished: usize,
    seen: f64,
}

impl ImportanceAnchor {
    pub(crate) fn begin(&mut self, env: usize, vars: &NamedVars) -> Result<()> {
        if let Some(current) = self.env {
            bail!("begin_environment({env}) while environment {current} is still in progress (call end_environment first; after load_state, just continue with the next step)");
        }
        if vars.is_empty() {
            bail!("begin_environment({env}) got no trainable parameters");
        }
        let mut theta_star = BTreeMap::new();
        let mut omega = BTreeMap::new();
        for (name, var) in vars {
            if theta_star.contains_key(name) {
                bail!("parameter name {name:?} appears twice");
            }
            theta_star.insert(name.clone(), snapshot(var.as_tensor())?);
            omega.insert(name.clone(), var.as_tensor().zeros_like()?);
        }
        if self.finished > 0 {
            let known: Vec<&String> = self.omega_old_sum.keys().collect();
            let now: Vec<&String> = theta_star.keys().collect();
            if known != now {
                bail!("the trainable parameters changed between environments ({} named before, {} now)", known.len(), now.len());
            }
        }
        self.env = Some(env);
        self.theta_star = theta_star;
        self.omega_current = omega;
        self.seen = 0.0;
        self.refresh_mean()
    }

    pub(crate) fn env(&self) -> Result<usize> {
        self.env
            .ok_or_else(|| anyhow!("begin_environment was not called before this hook"))
    }

    pub(crate) fn theta_star(&self, name: &str) -> Result<&Tensor> {
        self.theta_star
            .get(name)
            .ok_or_else(|| anyhow!("parameter {name:?} was not present at begin_environment"))
    }

    /// Running average `Ω ← (Ω·n + f(g))/(n + count)`, `n += count`, with `f` = `map` (|·| or
    /// ·²) of one step's gradient `g` in `grads`, for the variables of `vars` that received one;
    /// the others count as zero. One fused pass per parameter
    /// ([`viper_kernels::elementwise::running_mean`]).
    pub(crate) fn accumulate(
        &mut self,
        grads: &GradStore,
        vars: &NamedVars,
        map: SampleMap,
        count: f64,
    ) -> Result<()> {
        self.env()?;
        let mut grad_of = BTreeMap::new();
        for (name, var) in vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                if !self.omega_current.contains_key(name) {
                    bail!("parameter {name:?} was not present at begin_environment");
                }
                grad_of.insert(name, g);
            }
        }
        let total = self.seen + count;
        for (name, omega) in self.omega_current.iter_mut() {
            *omega = match grad_of.get(name) {
                Some(g) => running_mean(omega, g, map, self.seen, count)?,
                None => ((&*omega * self.seen)? / total)?.detach(),
            };
        }
        self.seen = total;
        Ok(())
    }

    /// Replace Ω of the environment in progress (SI computes it once, at the end).
    pub(crate) fn set_current(&mut self, omega: BTreeMap<String, Tensor>) -> Result<()> {
        self.env()?;
        if omega.keys().ne(self.omega_current.keys()) {
            bail!("importance does not cover the same parameters as θ*");
        }
        self.omega_current = omega.into_iter().map(|(k, v)| (k, v.detach())).collect();
        Ok(())
    }

    pub(crate) fn end(&mut self) -> Result<()> {
        self.env()?;
        let current = std::mem::take(&mut self.omega_current);
        if self.finished == 0 {
            self.omega_old_sum = current;
        } else {
            for (name, omega) in current {
                let sum = self.omega_old_sum.get_mut(&name).ok_or_else(|| {
                    anyhow!("parameter {name:?} missing from earlier importances")
                })?;
                *sum = (&*sum + omega)?;
            }
        }
        self.finished += 1;
        self.env = None;
        self.refresh_mean()
    }

    fn refresh_mean(&mut self) -> Result<()> {
        self.omega_old_mean.clear();
        if self.finished > 0 {
            let k = self.finished as f64;
            for (name, sum) in &self.omega_old_sum {
                let mut mean = (sum / k)?;
                if let Some(cap) = self.omega_cap {
                    mean = mean.minimum(cap)?;
                }
                self.omega_old_mean.insert(name.clone(), mean);
            }
        }
        Ok(())
    }

    /// Clamp Ω̄_old to `max_curvature / 2`, so the penalty's curvature 2Ω̄ never exceeds
    /// `max_curvature` along any element. The saved importances stay unclamped.
    pub(crate) fn limit_curvature(&mut self, max_curvature: f64) -> Result<()> {
        if !(max_curvature.is_finite() && max_curvature > 0.0) {
            bail!("a curvature limit must be a finite number > 0, got {max_curvature}");
        }
        self.omega_cap = Some(max_curvature / 2.0);
        self.refresh_mean()
    }

    /// Elements of Ω̄_old at the cap, and all elements (for the run's log).
    pub(crate) fn capped_elements(&self) -> Result<(usize, usize)> {
        let Some(cap) = self.omega_cap else {
            return Ok((0, 0));
        };
        let (mut at_cap, mut total) = (0usize, 0usize);
        for mean in self.omega_old_mean.values() {
            let v: Vec<f64> = mean
                .flatten_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_vec1()?;
            at_cap += v.iter().filter(|&&x| x >= cap * (1.0 - 1e-6)).count();
            total += v.len();
        }
        Ok((at_cap, total))
    }

    /// `Σ Ω̄_old (θ − θ*)²`, or `None` in the first environment (Ω̄_old = 0).
    pub(crate) fn penalty(&self, vars: &NamedVars) -> Result<Option<Tensor>> {
        self.env()?;
        if self.finished == 0 {
            return Ok(None);
        }
        let mut total: Option<Tensor> = None;
        for (name, var) in vars {
            let star = self.theta_star(name)?;
            let omega = self.omega_old_mean.get(name).ok_or_else(|| {
                anyhow!("parameter {name:?} has no importance from earlier environments")
            })?;
            let term = anchored_square_sum(var.as_tensor(), star, omega)?;
            total = Some(match total {
                Some(t) => (t + term)?,
                None => term,
            });
        }
        Ok(total)
    }

    /// Ω of the environment in progress (for tests and diagnostics).
    pub(crate) fn current(&self) -> &BTreeMap<String, Tensor> {
        &self.omega_current
    }

    /// Ω̄_old (empty in the first environment).
    pub(crate) fn old_mean(&self) -> &BTreeMap<String, Tensor> {
        &self.omega_old_mean
    }

    pub(crate) fn export(&self, prefix: &str, state: &mut TermState) -> Result<()> {
        for (group, map) in [
            ("theta_star", &self.theta_star),
            ("omega_current", &self.omega_current),
            ("omega_old_sum", &self.omega_old_sum),
        ] {
            for (name, t) in map {
                state
                    .tensors
                    .insert(format!("{prefix}{group}/{name}"), t.clone());
            }
        }
        let counters = AnchorCounters {
            env: self.env,
            finished: self.finished,
            seen: self.seen,
        };
        set_counter(state, "anchor", serde_json::to_value(counters)?)
    }

    pub(crate) fn import(
        &mut self,
        prefix: &str,
        state: &mut TermState,
        device: &Device,
    ) -> Result<()> {
        let counters: AnchorCounters = serde_json::from_value(
            state
                .counters
                .get("anchor")
                .cloned()
                .ok_or_else(|| anyhow!("state has no \"anchor\" counters"))?,
        )
        .context("reading the importance counters")?;
        let mut take = |group: &str| -> Result<BTreeMap<String, Tensor>> {
            let key = format!("{prefix}{group}/");
            let names: Vec<String> = state
                .tensors
                .keys()
                .filter(|k| k.starts_with(&key))
                .cloned()
                .collect();
            let mut out = BTreeMap::new();
            for full in names {
                let t = state.tensors.remove(&full).expect("key listed above");
                out.insert(full[key.len()..].to_string(), t.to_device(device)?);
            }
            Ok(out)
        };
        self.theta_star = take("theta_star")?;
        self.omega_current = take("omega_current")?;
        self.omega_old_sum = take("omega_old_sum")?;
        self.env = counters.env;
        self.finished = counters.finished;
        self.seen = counters.seen;
        if self.env.is_some() && self.theta_star.is_empty() {
            bail!("state says an environment is in progress but holds no θ*");
        }
        if self.finished > 0 && self.omega_old_sum.is_empty() {
            bail!(
                "state says {} environment(s) finished but holds no importance",
                self.finished
            );
        }
        self.refresh_mean()
    }
}

/// Sets `state.counters[key] = value`, making `counters` an object first.
pub(crate) fn set_counter(
    state: &mut TermState,
    key: &str,
    value: serde_json::Value,
) -> Result<()> {
    if !state.counters.is_object() {
        state.counters = serde_json::Value::Object(Default::default());
    }
    state
        .counters
        .as_object_mut()
        .expect("made an object above")
        .insert(key.to_string(), value);
    Ok(())
}

/// Reads `state.counters[key]` into `T`.
pub(crate) fn get_counter<T: serde::de::DeserializeOwned>(
    state: &TermState,
    key: &str,
) -> Result<T> {
    let value = state
        .counters
        .get(key)
        .cloned()
        .ok_or_else(|| anyhow!("state has no {key:?} counter"))?;
    serde_json::from_value(value).with_context(|| format!("reading the {key:?} counter"))
}
