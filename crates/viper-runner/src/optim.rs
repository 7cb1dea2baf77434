//! SGD with momentum, PyTorch semantics (`torch.optim.SGD`), because candle-nn's `SGD` has none.
//!
//! Per parameter `p` with gradient `g`, every step:
//! ```text
//! g   ← g + weight_decay · p                      (when weight_decay ≠ 0)
//! buf ← g                                         (first step)
//! buf ← momentum · buf + (1 − dampening) · g      (later steps)
//! d   ← g + momentum · buf   (Nesterov)   or   d ← buf
//! p   ← p − lr · d
//! ```
//! With `momentum = 0` no buffer is kept and this is plain SGD.
//!
//! With `max_grad_norm = m`, the gradients are first scaled as `torch.nn.utils.clip_grad_norm_`
//! does: `g ← g · min(1, m / (‖g‖ + 1e-6))`, where `‖g‖` is the L2 norm over all variables.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use candle_nn::Optimizer;
use serde::{Deserialize, Serialize};
use viper_kernels::elementwise::{heavy_ball_buffer, sub_scaled_in_place};

/// Hyper-parameters of [`SgdMomentum`] (PyTorch names and defaults, except `lr`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SgdConfig {
    /// Learning rate.
    pub lr: f64,
    /// Momentum factor μ (0 disables the buffer).
    #[serde(default)]
    pub momentum: f64,
    /// Dampening applied to the gradient in the buffer update (not on the first step).
    #[serde(default)]
    pub dampening: f64,
    /// L2 penalty added to the gradient: `g += weight_decay · p`.
    #[serde(default)]
    pub weight_decay: f64,
    /// Nesterov momentum (requires `momentum > 0` and `dampening = 0`, as in PyTorch).
    #[serde(default)]
    pub nesterov: bool,
    /// Clip the global gradient L2 norm to this value before the update (`None`: no clipping).
    /// Absent from a config's JSON when unset, so older run hashes stay valid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_grad_norm: Option<f64>,
}

impl SgdConfig {
    /// Plain SGD with heavy-ball momentum `momentum` at `lr` (no dampening, weight decay,
    /// Nesterov or clipping): the form every method config and the pretraining's SGD phase use.
    pub fn heavy_ball(lr: f64, momentum: f64) -> Self {
        Self {
            lr,
            momentum,
            dampening: 0.0,
            weight_decay: 0.0,
            nesterov: false,
            max_grad_norm: None,
        }
    }

    /// The largest curvature `h` of a quadratic `½hθ²` on which this optimizer does not diverge
    /// (weight decay and clipping aside): `2(1+μ)/(η(1−d))` for heavy-ball momentum μ with
    /// dampening d, `2(1+μ)/(η(1+2μ))` for Nesterov, from the roots of the update's
    /// characteristic polynomial (the root at −1 crosses first). Used to bound the curvature of
    /// the quadratic penalties (`training.penalty_curvature_limit`).
    pub fn max_stable_curvature(&self) -> f64 {
        let (m, d) = (self.momentum, self.dampening);
        if self.nesterov {
            2.0 * (1.0 + m) / (self.lr * (1.0 + 2.0 * m))
        } else if m == 0.0 {
            2.0 / self.lr
        } else {
            2.0 * (1.0 + m) / (self.lr * (1.0 - d))
        }
    }

    /// Checks the combinations PyTorch rejects, with a message naming the field.
    pub fn validate(&self) -> anyhow::Result<()> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            bail!(
                "optimizer.lr must be a positive finite number, got {}",
                self.lr
            );
        }
        for (name, v) in [
            ("momentum", self.momentum),
            ("dampening", self.dampening),
            ("weight_decay", self.weight_decay),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("optimizer.{name} must be a finite number ≥ 0, got {v}");
            }
        }
        if let Some(m) = self.max_grad_norm {
            if !(m.is_finite() && m > 0.0) {
                bail!("optimizer.max_grad_norm must be a positive finite number, got {m}");
            }
        }
        if self.nesterov && (self.momentum <= 0.0 || self.dampening != 0.0) {
            bail!("optimizer.nesterov requires momentum > 0 and dampening = 0");
        }
        Ok(())
    }
}

/// SGD with momentum over a fixed list of variables; implements [`candle_nn::Optimizer`].
#[derive(Debug)]
pub struct SgdMomentum {
    vars: Vec<Var>,
    config: SgdConfig,
    /// One momentum buffer per variable, `None` until the variable first receives a gradient.
    buffers: Vec<Option<Tensor>>,
}

impl Optimizer for SgdMomentum {
    type Config = SgdConfig;

    fn new(vars: Vec<Var>, config: SgdConfig) -> candle_core::Result<Self> {
        let vars: Vec<Var> = vars.into_iter().filter(|v| v.dtype().is_float()).collect();
        let buffers = vec![None; vars.len()];
        Ok(Self {
            vars,
            config,
            buffers,
        })
    }

    fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        let c = self.config;
        let scale = match c.max_grad_norm {
            Some(max) => clip_scale(&self.vars, grads, max)?,
            None => 1.0,
        };
        for (var, buffer) in self.vars.iter().zip(self.buffers.iter_mut()) {
            let Some(grad) = grads.get(var) else { continue };
            let mut grad = if scale < 1.0 {
                (grad * scale)?
            } else {
                grad.clone()
            };
            if c.weight_decay != 0.0 {
                grad = (grad + (var.as_tensor() * c.weight_decay)?)?;
            }
            let direction = if c.momentum != 0.0 {
                let next = match buffer.as_ref() {
                    None => grad.clone(),
                    Some(buf) => heavy_ball_buffer(buf, &grad, c.momentum, 1.0 - c.dampening)?,
                };
                // Detached copy: the buffer must not hold the step's autograd graph.
                let next = next.detach();
                let direction = if c.nesterov {
                    (&grad + (&next * c.momentum)?)?
                } else {
                    next.clone()
                };
                *buffer = Some(next);
                direction
            } else {
                grad
            };
            // one pass each, the same rounding as the candle ops they replace
            sub_scaled_in_place(var, &direction, c.lr)?;
        }
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.config.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr;
    }
}

impl SgdMomentum {
    /// Drops every momentum buffer: the next step starts from zero momentum, as a fresh
    /// optimizer would.
    pub fn reset_momentum(&mut self) {
        self.buffers.iter_mut().for_each(|b| *b = None);
    }

    /// The configuration in use.
    pub fn config(&self) -> &SgdConfig {
        &self.config
    }

    /// The momentum buffers keyed `buf.<index>` (only those that exist yet).
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        self.buffers
            .iter()
            .enumerate()
            .filter_map(|(i, b)| b.as_ref().map(|b| (format!("buf.{i}"), b.clone())))
            .collect()
    }

    /// Restores buffers saved by [`SgdMomentum::state_tensors`]; shapes must match the variables.
    pub fn load_state_tensors(&mut self, mut state: HashMap<String, Tensor>) -> anyhow::Result<()> {
        let mut buffers = vec![None; self.vars.len()];
        for (i, (var, slot)) in self.vars.iter().zip(buffers.iter_mut()).enumerate() {
            if let Some(t) = state.remove(&format!("buf.{i}")) {
                if t.dims() != var.dims() {
                    bail!(
                        "optimizer state buf.{i} has shape {:?}, parameter has {:?}",
                        t.dims(),
                        var.dims()
                    );
                }
                *slot = Some(t.to_dtype(var.dtype())?.to_device(var.device())?);
            }
        }
        if let Some(extra) = state.keys().next() {
            bail!(
                "optimizer state has entry {extra} but the model has only {} parameters",
                self.vars.len()
            );
        }
        self.buffers = buffers;
        Ok(())
    }

    /// Writes the momentum buffers to a safetensors file, atomically.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        crate::atomic::write_safetensors(path, &self.state_tensors())
    }

    /// Reads buffers written by [`SgdMomentum::save`].
    pub fn load(&mut self, path: &Path, device: &Device) -> anyhow::Result<()> {
        let state = candle_core::safetensors::load(path, device)
            .with_context(|| format!("reading optimizer state {}", path.display()))?;
        self.load_state_tensors(state)
            .with_context(|| format!("in optimizer state {}", path.display()))
    }
}

/// `min(1, max / (‖g‖ + 1e-6))` over every variable that has a gradient (PyTorch's rule).
fn clip_scale(vars: &[Var], grads: &GradStore, max: f64) -> candle_core::Result<f64> {
    let mut squares = 0.0f64;
    for var in vars {
        if let Some(g) = grads.get(var) {
            squares += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    Ok((max / (squares.sqrt() + 1e-6)).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// |θ| after `steps` of this optimizer on ½hθ² from θ = 1.
    fn quadratic_run(config: SgdConfig, h: f64, steps: usize) -> f64 {
        let dev = Device::Cpu;
        let p = Var::from_tensor(&Tensor::new(&[1f64], &dev).unwrap()).unwrap();
        let mut opt = SgdMomentum::new(vec![p.clone()], config).unwrap();
        for _ in 0..steps {
            let loss = (p.as_tensor().sqr().unwrap().sum_all().unwrap() * (0.5 * h)).unwrap();
            opt.backward_step(&loss).unwrap();
        }
        p.as_tensor().to_vec1::<f64>().unwrap()[0].abs()
    }

    #[test]
    fn max_stable_curvature_separates_convergence_from_divergence() {
        for (momentum, dampening, nesterov) in [
            (0.0, 0.0, false),
            (0.9, 0.0, false),
            (0.9, 0.5, false),
            (0.5, 0.0, true),
            (0.9, 0.0, true),
        ] {
            let c = SgdConfig {
                lr: 0.002,
                momentum,
                dampening,
                weight_decay: 0.0,
                nesterov,
                max_grad_norm: None,
            };
            let bound = c.max_stable_curvature();
            let inside = quadratic_run(c, 0.97 * bound, 3000);
            let outside = quadratic_run(c, 1.03 * bound, 3000);
            assert!(
                inside < 1e-3,
                "μ {momentum} d {dampening} nesterov {nesterov}: |θ| {inside} at 0.97× the bound"
            );
            // diverged: large, or overflowed to inf/NaN
            assert!(
                outside.is_nan() || outside > 1e3,
                "μ {momentum} d {dampening} nesterov {nesterov}: |θ| {outside} at 1.03× the bound"
            );
        }
        // the figure quoted for EWC: μ 0.9, η 0.002 → 1900
        let paper = SgdConfig::heavy_ball(0.002, 0.9);
        assert!((paper.max_stable_curvature() - 1900.0).abs() < 1e-9);
    }

    fn cfg(momentum: f64, dampening: f64, wd: f64, nesterov: bool) -> SgdConfig {
        SgdConfig {
            lr: 0.1,
            momentum,
            dampening,
            weight_decay: wd,
            nesterov,
            max_grad_norm: None,
        }
    }

    /// Loss = sum(c ⊙ p) has the constant gradient c, so each step is easy to follow by hand.
    fn run_steps(config: SgdConfig, c: &[f32], p0: &[f32], steps: usize) -> Vec<f32> {
        let dev = Device::Cpu;
        let p = Var::from_slice(p0, p0.len(), &dev).unwrap();
        let ct = Tensor::from_slice(c, c.len(), &dev).unwrap();
        let mut opt = SgdMomentum::new(vec![p.clone()], config).unwrap();
        for _ in 0..steps {
            let loss = (p.as_tensor() * &ct).unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
        }
        p.as_tensor().to_vec1().unwrap()
    }

    fn assert_close(got: &[f32], want: &[f32]) {
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "got {got:?}, want {want:?}");
        }
    }

    #[test]
    fn plain_sgd_without_momentum() {
        // g = 2, lr 0.1: p = 1 − 0.2 − 0.2 = 0.6
        assert_close(
            &run_steps(cfg(0.0, 0.0, 0.0, false), &[2.0], &[1.0], 2),
            &[0.6],
        );
    }

    #[test]
    fn momentum_matches_hand_computed_steps() {
        // g = 1, μ = 0.9, lr = 0.1.
        // step 1: buf = 1           → p = 1 − 0.1           = 0.9
        // step 2: buf = 0.9 + 1 = 1.9 → p = 0.9 − 0.19      = 0.71
        // step 3: buf = 1.71 + 1 = 2.71 → p = 0.71 − 0.271  = 0.439
        assert_close(
            &run_steps(cfg(0.9, 0.0, 0.0, false), &[1.0], &[1.0], 3),
            &[0.439],
        );
    }

    #[test]
    fn dampening_is_not_applied_on_the_first_step() {
        // g = 1, μ = 0.5, dampening 0.5, lr 0.1.
        // step 1: buf = 1                     → p = 1 − 0.1   = 0.9
        // step 2: buf = 0.5·1 + 0.5·1 = 1     → p = 0.9 − 0.1 = 0.8
        assert_close(
            &run_steps(cfg(0.5, 0.5, 0.0, false), &[1.0], &[1.0], 2),
            &[0.8],
        );
    }

    #[test]
    fn nesterov_uses_gradient_plus_momentum_times_buffer() {
        // g = 1, μ = 0.9, lr 0.1.
        // step 1: buf = 1,   d = 1 + 0.9·1   = 1.9  → p = 1 − 0.19    = 0.81
        // step 2: buf = 1.9, d = 1 + 0.9·1.9 = 2.71 → p = 0.81 − 0.271 = 0.539
        assert_close(
            &run_steps(cfg(0.9, 0.0, 0.0, true), &[1.0], &[1.0], 2),
            &[0.539],
        );
    }

    #[test]
    fn weight_decay_adds_to_the_gradient() {
        // g = 1 + 0.5·p, no momentum, lr 0.1, p0 = 2.
        // step 1: g = 2    → p = 2 − 0.2     = 1.8
        // step 2: g = 1.9  → p = 1.8 − 0.19  = 1.61
        assert_close(
            &run_steps(cfg(0.0, 0.0, 0.5, false), &[1.0], &[2.0], 2),
            &[1.61],
        );
    }

    #[test]
    fn gradient_norm_is_clipped_over_all_elements() {
        // c = [3, 4]: ‖g‖ = 5 > 1, so g ← g/(5 + 1e-6) ≈ [0.6, 0.8]; lr 0.1 → p = −[0.06, 0.08].
        let clipped = SgdConfig {
            max_grad_norm: Some(1.0),
            ..cfg(0.0, 0.0, 0.0, false)
        };
        assert_close(
            &run_steps(clipped, &[3.0, 4.0], &[0.0, 0.0], 1),
            &[-0.06, -0.08],
        );
        // ‖g‖ = 5 < 10 leaves the gradient alone: p = −0.1·[3, 4].
        let loose = SgdConfig {
            max_grad_norm: Some(10.0),
            ..cfg(0.0, 0.0, 0.0, false)
        };
        assert_close(
            &run_steps(loose, &[3.0, 4.0], &[0.0, 0.0], 1),
            &[-0.3, -0.4],
        );
    }

    #[test]
    fn vector_parameters_update_elementwise() {
        // c = [1, −2], μ = 0.9, two steps: Δ = −0.1·(1 + 1.9)·c = −0.29·c
        let got = run_steps(cfg(0.9, 0.0, 0.0, false), &[1.0, -2.0], &[0.0, 0.0], 2);
        assert_close(&got, &[-0.29, 0.58]);
    }

    #[test]
    fn saved_state_resumes_identically() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opt.safetensors");
        let config = cfg(0.9, 0.0, 0.0, false);
        let c = Tensor::new(&[1.0f32, 3.0], &dev).unwrap();
        let step = |opt: &mut SgdMomentum, p: &Var| {
            let loss = (p.as_tensor() * &c).unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
        };
        // Uninterrupted: three steps.
        let p = Var::new(&[1.0f32, 1.0], &dev).unwrap();
        let mut opt = SgdMomentum::new(vec![p.clone()], config).unwrap();
        for _ in 0..3 {
            step(&mut opt, &p);
        }
        // Interrupted after one step, state saved, fresh optimizer loads it.
        let q = Var::new(&[1.0f32, 1.0], &dev).unwrap();
        let mut first = SgdMomentum::new(vec![q.clone()], config).unwrap();
        step(&mut first, &q);
        first.save(&path).unwrap();
        let mut second = SgdMomentum::new(vec![q.clone()], config).unwrap();
        second.load(&path, &dev).unwrap();
        step(&mut second, &q);
        step(&mut second, &q);
        let a: Vec<f32> = p.as_tensor().to_vec1().unwrap();
        let b: Vec<f32> = q.as_tensor().to_vec1().unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn load_rejects_mismatched_shapes() {
        let dev = Device::Cpu;
        let p = Var::new(&[1.0f32, 1.0], &dev).unwrap();
        let mut opt = SgdMomentum::new(vec![p], cfg(0.9, 0.0, 0.0, false)).unwrap();
        let mut bad = HashMap::new();
        bad.insert(
            "buf.0".to_string(),
            Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap(),
        );
        let err = opt.load_state_tensors(bad).unwrap_err().to_string();
        assert!(err.contains("buf.0") && err.contains("[3]"), "{err}");
    }

    #[test]
    fn validate_rejects_bad_combinations() {
        assert!(cfg(0.9, 0.0, 0.0, false).validate().is_ok());
        let err = cfg(0.0, 0.0, 0.0, true).validate().unwrap_err().to_string();
        assert!(err.contains("nesterov"), "{err}");
        let mut c = cfg(0.9, 0.0, 0.0, false);
        c.lr = -1.0;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("optimizer.lr"));
    }
}
