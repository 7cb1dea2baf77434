//! Distillation terms: the student's descriptors are pulled towards the structure of the frozen
//! previous-environment model's (the teacher's) descriptors of the same images.
//!
//! * **PKD** (VIPeR): `H = G Gᵀ·s` on raw descriptors, diagonal multiplied by 0 (it stays in the
//!   softmax, as in CCL and the official code), `KL(softmax_row(H_t) ‖ softmax_row(H_s))`,
//!   batch mean (Σ over rows / B). `s = 1/√d` (paper) or `0.01/round(√d)` (official code).
//! * **RKD** (AirLoop): SmoothL1 (mean) between the B×B cosine matrices.
//! * **AKD** (InCloud): SmoothL1 between B×B×B angle tensors, `ReLU(ℓ − margin)`, mean over the
//!   positive elements (over all when none is positive).
//! * **KD**: SmoothL1 (mean) between the raw descriptors.
//!
//! All are inactive (loss `None`) until an environment has ended, because there is no teacher
//! before that. The teacher tensor is detached here, so no gradient can reach it.

use anyhow::{anyhow, Result};
use candle_core::{Device, Tensor, D};
use serde::{Deserialize, Serialize};

use crate::anchor::{get_counter, set_counter};
use crate::ops::{
    angle_tensor, cosine_matrix, off_diagonal_mask, relu_strict, same_shape, smooth_l1_elementwise,
    smooth_l1_mean,
};
use crate::term::{NamedVars, Regularizer, StepContext, TermState};

/// Scale applied to the Gram matrix in PKD.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PkdScale {
    /// `1/√d`, the paper's text.
    Paper,
    /// `t/round(√d)` with `t` = [`Distillation::pkd`]'s `official_t` (0.01): what the official
    /// code's `H / round(√d) * t` evaluates to (0.01/32 for d = 1024). The default, because
    /// the published λ₂ = 2 was tuned with it.
    #[default]
    Official,
}

/// Which distillation loss.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DistillKind {
    /// Probabilistic (KL) distillation of the Gram matrix.
    Pkd {
        /// Gram-matrix scale.
        scale: PkdScale,
        /// `t` of the official scale.
        official_t: f64,
    },
    /// SmoothL1 between cosine matrices.
    Rkd {
        /// Cosine eps.
        eps: f64,
        /// SmoothL1 β.
        beta: f64,
    },
    /// InCloud angle-tensor distillation.
    Akd {
        /// Margin subtracted from each element before the ReLU.
        margin: f64,
        /// SmoothL1 β.
        beta: f64,
    },
    /// SmoothL1 between raw descriptors.
    Kd {
        /// SmoothL1 β.
        beta: f64,
    },
}

/// A distillation term.
pub struct Distillation {
    kind: DistillKind,
    /// A teacher exists once an environment has ended.
    teacher_ready: bool,
    env: Option<usize>,
}

#[derive(Serialize, Deserialize)]
struct DistillCounters {
    teacher_ready: bool,
    env: Option<usize>,
}

impl Distillation {
    /// A term of the given kind, with no teacher yet.
    pub fn new(kind: DistillKind) -> Self {
        Self {
            kind,
            teacher_ready: false,
            env: None,
        }
    }

    /// PKD with the given scale.
    pub fn pkd(scale: PkdScale, official_t: f64) -> Self {
        Self::new(DistillKind::Pkd { scale, official_t })
    }

    /// The unweighted loss between student and teacher descriptors (both B×d).
    pub fn loss(&self, student: &Tensor, teacher: &Tensor) -> Result<Tensor> {
        let teacher = teacher.detach();
        let (b, d) = same_shape(student, &teacher)?;
        match self.kind {
            DistillKind::Pkd { scale, official_t } => {
                let s = match scale {
                    PkdScale::Paper => 1.0 / (d as f64).sqrt(),
                    PkdScale::Official => official_t / (d as f64).sqrt().round(),
                };
                let mask = off_diagonal_mask(b, student)?;
                let h_s = (student.matmul(&student.t()?)?.mul(&mask)? * s)?;
                let h_t = (teacher.matmul(&teacher.t()?)?.mul(&mask)? * s)?;
                let log_q = candle_nn::ops::log_softmax(&h_t, D::Minus1)?;
                let q = log_q.exp()?;
                let log_p = candle_nn::ops::log_softmax(&h_s, D::Minus1)?;
                Ok(((q * (log_q - log_p)?)?.sum_all()? / b as f64)?)
            }
            DistillKind::Rkd { eps, beta } => smooth_l1_mean(
                &cosine_matrix(student, eps)?,
                &cosine_matrix(&teacher, eps)?,
                beta,
            ),
            DistillKind::Akd { margin, beta } => {
                let ell =
                    smooth_l1_elementwise(&angle_tensor(student)?, &angle_tensor(&teacher)?, beta)?;
                let ell = relu_strict(&(ell - margin)?)?;
                let positive = ell.gt(0.0)?.to_dtype(candle_core::DType::F64)?.sum_all()?;
                let positive = positive.to_scalar::<f64>()?;
                if positive > 0.0 {
                    // Non-positive elements are exactly 0 after the ReLU, so the sum is over the
                    // positive ones.
                    Ok((ell.sum_all()? / positive)?)
                } else {
                    Ok(ell.mean_all()?)
                }
            }
            DistillKind::Kd { beta } => smooth_l1_mean(student, &teacher, beta),
        }
    }
}

impl Regularizer for Distillation {
    fn name(&self) -> &'static str {
        match self.kind {
            DistillKind::Pkd { .. } => "pkd",
            DistillKind::Rkd { .. } => "rkd",
            DistillKind::Akd { .. } => "akd",
            DistillKind::Kd { .. } => "kd",
        }
    }

    fn needs_teacher(&self) -> bool {
        self.teacher_ready
    }

    fn begin_environment(&mut self, env: usize, _vars: &NamedVars) -> Result<()> {
        if let Some(current) = self.env {
            return Err(anyhow!("begin_environment({env}) while environment {current} is still in progress (call end_environment first; after load_state, just continue with the next step)"));
        }
        self.env = Some(env);
        Ok(())
    }

    fn step_loss(&mut self, ctx: &StepContext<'_>) -> Result<Option<Tensor>> {
        let env = self
            .env
            .ok_or_else(|| anyhow!("begin_environment was not called before step_loss"))?;
        if !self.teacher_ready {
            return Ok(None);
        }
        let teacher = ctx.teacher_descriptors.ok_or_else(|| {
            anyhow!(
                "{} needs the teacher's descriptors in environment {env} (needs_teacher() is true) but none were given",
                self.name()
            )
        })?;
        Ok(Some(self.loss(ctx.descriptors, teacher)?))
    }

    fn end_environment(&mut self, _vars: &NamedVars) -> Result<()> {
        if self.env.take().is_none() {
            return Err(anyhow!("end_environment called without begin_environment"));
        }
        self.teacher_ready = true;
        Ok(())
    }

    fn export_state(&self) -> Result<TermState> {
        let mut state = TermState::default();
        let counters = DistillCounters {
            teacher_ready: self.teacher_ready,
            env: self.env,
        };
        set_counter(&mut state, "distill", serde_json::to_value(counters)?)?;
        Ok(state)
    }

    fn import_state(&mut self, state: TermState, _device: &Device) -> Result<()> {
        let counters: DistillCounters = get_counter(&state, "distill")?;
        self.teacher_ready = counters.teacher_ready;
        self.env = counters.env;
        Ok(())
    }
}
