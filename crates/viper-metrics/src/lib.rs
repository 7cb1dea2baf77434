//! Place-recognition and continual-learning metrics for viper-rs.
//!
//! VIPeR (like AirLoop) evaluates each environment by self-retrieval: every test frame is a
//! query against all frames of the same environment, with an N×N similarity matrix (cosine)
//! and an N×N relevance mask from the ground truth. This crate turns those into numbers, and
//! the per-environment numbers of a continual run into AP / BWT / FWT:
//!
//! - [`r100p_per_query`]: recall at 100 % precision as AirLoop/VIPeR define it (the number
//!   in the paper's tables), computed without sorting.
//! - [`r100p_global`]: the loop-closure variant with one threshold for all pairs.
//! - [`recall_at_k`]: recall@k (1, 5, 10 by default).
//! - [`EvalMatrix`]: the (T+1)×T evaluation matrix (with the before-training row) and its
//!   summaries in the Díaz-Rodríguez (default) and GEM conventions; serde JSON round trip.
//!
//! Matrices are passed as borrowed row-major [`SquareMatrix`] views: similarities as `f32` or
//! `f64`, relevance as `bool` (the caller applies its threshold, e.g. `G > τ`). The retrieval
//! metrics are `O(N²)` with `O(N)` extra memory and run rows in parallel with rayon; at
//! N = 12 000 (a capped RobotCar traversal) that is 144 M pairs, so sorting rows is avoided.
//!
//! Tie rule everywhere: a relevant frame tied with an irrelevant one ranks *after* it.
//!
//! The crate depends on rayon and serde only (no tensor library), so it can score
//! descriptors from any source.
#![warn(missing_docs)]

mod continual;
mod kernel;
mod matrix;
mod r100p;
mod recall;

pub use continual::{ContinualMetrics, EvalMatrix, EvalMatrixError};
pub use matrix::{Score, ShapeError, SquareMatrix};
pub use r100p::{r100p_global, r100p_per_query};
pub use recall::{recall_at_k, RecallAtK, DEFAULT_KS};
