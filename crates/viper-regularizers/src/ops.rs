//! Differentiable building blocks shared by the terms.
//!
//! Every square root here is taken of a value clamped away from zero: candle's `sqrt` backward
//! divides by `2·sqrt(x)`, which is 0/0 = NaN for a zero vector even when the incoming gradient
//! is zero.

use anyhow::{bail, Result};
use candle_core::{DType, Tensor, D};

/// Checks that `t` is a B×d matrix with B ≥ 1 and returns (B, d).
pub(crate) fn matrix_dims(t: &Tensor, what: &str) -> Result<(usize, usize)> {
    match t.dims() {
        [b, d] if *b > 0 && *d > 0 => Ok((*b, *d)),
        dims => bail!("{what} must be a non-empty B×d matrix, got shape {dims:?}"),
    }
}

/// Checks that student and teacher descriptors have the same B×d shape.
pub(crate) fn same_shape(student: &Tensor, teacher: &Tensor) -> Result<(usize, usize)> {
    let s = matrix_dims(student, "student descriptors")?;
    let t = matrix_dims(teacher, "teacher descriptors")?;
    if s != t {
        bail!("teacher descriptors are {t:?} but student descriptors are {s:?}: they must describe the same images");
    }
    Ok(s)
}

/// B×B cosine matrix `C_ij = g_i·g_j / max(‖g_i‖‖g_j‖, eps)` (diagonal included).
pub(crate) fn cosine_matrix(g: &Tensor, eps: f64) -> Result<Tensor> {
    let dot = g.matmul(&g.t()?)?;
    let sq = g.sqr()?.sum_keepdim(1)?; // B×1
    let denom = sq
        .matmul(&sq.t()?)?
        .clamp(eps * eps, f64::INFINITY)?
        .sqrt()?;
    Ok((dot / denom)?)
}

/// `sqrt(Σ x²)` of all elements.
pub(crate) fn frobenius(x: &Tensor) -> Result<Tensor> {
    Ok(x.sqr()?.sum_all()?.clamp(1e-30, f64::INFINITY)?.sqrt()?)
}

/// Mean over rows of the L2 norm of each row.
pub(crate) fn mean_row_norm(g: &Tensor) -> Result<Tensor> {
    Ok(g.sqr()?
        .sum(1)?
        .clamp(1e-30, f64::INFINITY)?
        .sqrt()?
        .mean_all()?)
}

/// Element-wise SmoothL1 (PyTorch `smooth_l1_loss`, reduction none):
/// `0.5 x²/β` where `|x| < β`, else `|x| − 0.5 β`, with `x = a − b`.
pub(crate) fn smooth_l1_elementwise(a: &Tensor, b: &Tensor, beta: f64) -> Result<Tensor> {
    let x = (a - b)?;
    let abs = x.abs()?;
    let quadratic = (x.sqr()? * (0.5 / beta))?;
    let linear = (&abs - 0.5 * beta)?;
    let small = abs.lt(beta)?;
    Ok(small.where_cond(&quadratic, &linear)?)
}

/// Mean SmoothL1 over all elements.
pub(crate) fn smooth_l1_mean(a: &Tensor, b: &Tensor, beta: f64) -> Result<Tensor> {
    Ok(smooth_l1_elementwise(a, b, beta)?.mean_all()?)
}

/// `max(x, 0)` whose gradient is exactly 0 at `x = 0` (candle's `relu` passes 1 there).
pub(crate) fn relu_strict(x: &Tensor) -> Result<Tensor> {
    let mask = x.gt(0.0)?.to_dtype(x.dtype())?;
    Ok((x * mask)?)
}

/// InCloud's angle tensor, flattened: `A[a,b,c] = ⟨n(g_b − g_a), n(g_c − g_a)⟩` (B³ values),
/// with `n(v) = v / max(‖v‖, 1e-12)` (PyTorch `F.normalize`), so degenerate triples give 0.
pub(crate) fn angle_tensor(g: &Tensor) -> Result<Tensor> {
    let (b, d) = matrix_dims(g, "descriptors")?;
    // diff[a, b] = g[b] − g[a]
    let rows = g.unsqueeze(0)?.broadcast_as((b, b, d))?;
    let anchors = g.unsqueeze(1)?.broadcast_as((b, b, d))?;
    let diff = (rows - anchors)?;
    let norm = diff
        .sqr()?
        .sum_keepdim(D::Minus1)?
        .clamp(1e-24, f64::INFINITY)?
        .sqrt()?;
    let unit = diff.broadcast_div(&norm)?.contiguous()?;
    let angles = unit.matmul(&unit.transpose(1, 2)?.contiguous()?)?; // B×B×B
    Ok(angles.flatten_all()?)
}

/// The identity-complement mask `1 − I` (B×B) in `dtype`.
pub(crate) fn off_diagonal_mask(b: usize, like: &Tensor) -> Result<Tensor> {
    let eye = Tensor::eye(b, DType::F32, like.device())?.to_dtype(like.dtype())?;
    Ok((eye.ones_like()? - eye)?)
}
