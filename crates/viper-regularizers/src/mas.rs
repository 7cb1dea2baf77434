//! RMAS (relational memory-aware synapses, AirLoop/VIPeR) and MAS (Aljundi et al., AirLoop form).
//!
//! Both measure how sensitive a scalar summary `s` of the step's descriptors is to each parameter:
//! `imp = |∂s/∂θ|` (or `(∂s/∂θ)²`), averaged over the images of the environment with
//! `Ω ← (Ω·n + imp)/(n + B)`, `n += B`. RMAS uses `s = ‖C‖_F` with C the B×B cosine matrix of
//! the descriptors (diagonal included); MAS uses `s` = the mean (non-squared) L2 norm of the
//! descriptors. The penalty is the shared `Σ Ω̄_old (θ − θ*)²`.
//!
//! **Cost:** the importance needs `∂s/∂θ` every step, a second backward pass through the whole
//! network (AirLoop's `autograd.grad(retain_graph=True)`), so RMAS/MAS roughly add one backward
//! pass per step on top of the cheap penalty (a few element-wise passes over the parameters).

use std::collections::BTreeMap;

use anyhow::Result;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use viper_kernels::elementwise::SampleMap;

use crate::anchor::ImportanceAnchor;
use crate::ops::{cosine_matrix, frobenius, matrix_dims, mean_row_norm};
use crate::term::{NamedVars, Regularizer, StepContext, TermState};

/// How one step's gradient becomes an importance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ImportanceMode {
    /// `|∂s/∂θ|`, AirLoop/official VIPeR code (default).
    #[default]
    Abs,
    /// `(∂s/∂θ)²`, VIPeR's paper text (`rmas_importance = "squared"`).
    Squared,
}

/// The summary of the descriptors whose sensitivity is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sensitivity {
    /// `‖C‖_F`, C the B×B cosine matrix (RMAS).
    CosineFrobenius,
    /// Mean L2 norm of the descriptors (MAS).
    MeanNorm,
}

/// RMAS or MAS, depending on [`Sensitivity`].
pub struct OutputSensitivity {
    sensitivity: Sensitivity,
    mode: ImportanceMode,
    eps: f64,
    anchor: ImportanceAnchor,
}

impl OutputSensitivity {
    /// RMAS with the given importance mode and cosine eps (1e-8 by default).
    pub fn rmas(mode: ImportanceMode, eps: f64) -> Self {
        Self {
            sensitivity: Sensitivity::CosineFrobenius,
            mode,
            eps,
            anchor: ImportanceAnchor::default(),
        }
    }

    /// MAS with the given importance mode.
    pub fn mas(mode: ImportanceMode) -> Self {
        Self {
            sensitivity: Sensitivity::MeanNorm,
            mode,
            eps: 1e-8,
            anchor: ImportanceAnchor::default(),
        }
    }

    /// Ω of the environment in progress, per parameter name.
    pub fn current_importance(&self) -> &BTreeMap<String, Tensor> {
        self.anchor.current()
    }

    /// Ω̄_old, the mean importance of the finished environments (empty before the first ends).
    pub fn old_importance(&self) -> &BTreeMap<String, Tensor> {
        self.anchor.old_mean()
    }

    fn summary(&self, descriptors: &Tensor) -> Result<Tensor> {
        match self.sensitivity {
            Sensitivity::CosineFrobenius => frobenius(&cosine_matrix(descriptors, self.eps)?),
            Sensitivity::MeanNorm => mean_row_norm(descriptors),
        }
    }
}

impl Regularizer for OutputSensitivity {
    fn name(&self) -> &'static str {
        match self.sensitivity {
            Sensitivity::CosineFrobenius => "rmas",
            Sensitivity::MeanNorm => "mas",
        }
    }

    fn begin_environment(&mut self, env: usize, vars: &NamedVars) -> Result<()> {
        self.anchor.begin(env, vars)
    }

    fn step_loss(&mut self, ctx: &StepContext<'_>) -> Result<Option<Tensor>> {
        let (b, _) = matrix_dims(ctx.descriptors, "descriptors")?;
        // A separate backward of the summary only: it is not added to the loss.
        let grads = self.summary(ctx.descriptors)?.backward()?;
        let map = match self.mode {
            ImportanceMode::Abs => SampleMap::Abs,
            ImportanceMode::Squared => SampleMap::Square,
        };
        self.anchor.accumulate(&grads, ctx.vars, map, b as f64)?;
        self.anchor.penalty(ctx.vars)
    }

    fn limit_curvature(&mut self, max_curvature: f64) -> Result<()> {
        self.anchor.limit_curvature(max_curvature)
    }

    fn limited_elements(&self) -> Result<(usize, usize)> {
        self.anchor.capped_elements()
    }

    fn end_environment(&mut self, _vars: &NamedVars) -> Result<()> {
        self.anchor.end()
    }

    fn export_state(&self) -> Result<TermState> {
        let mut state = TermState::default();
        self.anchor.export("", &mut state)?;
        Ok(state)
    }

    fn import_state(&mut self, mut state: TermState, device: &Device) -> Result<()> {
        self.anchor.import("", &mut state, device)
    }
}
