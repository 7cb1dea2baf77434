//! A borrowed, row-major N×N matrix view and the shape errors the metrics report.

use std::fmt;

/// A borrowed row-major N×N matrix: entry (i, j) is `data[i * n + j]`.
///
/// The metrics take similarity and relevance as two views of the same size, so a caller holding
/// a dense matrix read from disk (or computed in one go) passes it without copying.
#[derive(Debug)]
pub struct SquareMatrix<'a, T> {
    data: &'a [T],
    n: usize,
}

// Manual impls: a view is copyable whatever `T` is (derive would require `T: Copy`).
impl<T> Clone for SquareMatrix<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SquareMatrix<'_, T> {}

impl<'a, T> SquareMatrix<'a, T> {
    /// Views `data` as an `n`×`n` row-major matrix.
    ///
    /// Fails with [`ShapeError::WrongLength`] unless `data.len() == n * n`.
    pub fn new(data: &'a [T], n: usize) -> Result<Self, ShapeError> {
        match n.checked_mul(n) {
            Some(len) if len == data.len() => Ok(Self { data, n }),
            _ => Err(ShapeError::WrongLength { len: data.len(), n }),
        }
    }

    /// Number of rows (= number of columns).
    pub fn n(&self) -> usize {
        self.n
    }

    /// Row `i` as a slice of length `n`.
    ///
    /// # Panics
    /// If `i >= n`.
    pub fn row(&self, i: usize) -> &'a [T] {
        &self.data[i * self.n..(i + 1) * self.n]
    }

    /// The whole matrix, row-major.
    pub fn as_slice(&self) -> &'a [T] {
        self.data
    }
}

/// Why a metric could not be computed from the given matrices.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ShapeError {
    /// The data slice does not hold exactly n×n entries.
    WrongLength {
        /// Length of the slice.
        len: usize,
        /// Requested side.
        n: usize,
    },
    /// The matrices are 0×0: there is no query to average over.
    Empty,
    /// Similarity and relevance matrices have different sizes.
    Mismatch {
        /// Side of the similarity matrix.
        similarity: usize,
        /// Side of the relevance matrix.
        relevance: usize,
    },
}

impl fmt::Display for ShapeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ShapeError::WrongLength { len, n } => {
                write!(f, "matrix data has {len} entries, expected {n}×{n}")
            }
            ShapeError::Empty => write!(f, "the matrices are empty (0×0): no query to evaluate"),
            ShapeError::Mismatch {
                similarity,
                relevance,
            } => write!(
                f,
                "similarity matrix is {similarity}×{similarity} but relevance matrix is \
                 {relevance}×{relevance}"
            ),
        }
    }
}

impl std::error::Error for ShapeError {}

/// Checks that the two views have the same, non-zero side and returns it.
pub(crate) fn same_side<A, B>(
    sim: &SquareMatrix<'_, A>,
    relevant: &SquareMatrix<'_, B>,
) -> Result<usize, ShapeError> {
    if sim.n() != relevant.n() {
        Err(ShapeError::Mismatch {
            similarity: sim.n(),
            relevance: relevant.n(),
        })
    } else if sim.n() == 0 {
        Err(ShapeError::Empty)
    } else {
        Ok(sim.n())
    }
}

/// A similarity value type the metrics accept: `f32` or `f64` (sealed).
pub trait Score: Copy + PartialOrd + Send + Sync + sealed::Sealed + 'static {
    /// Zero, the similarity AirLoop assigns to a frame paired with itself.
    const ZERO: Self;
    /// Negative infinity: the threshold when there is no irrelevant entry.
    const NEG_INFINITY: Self;
}

impl Score for f32 {
    const ZERO: Self = 0.0;
    const NEG_INFINITY: Self = f32::NEG_INFINITY;
}

impl Score for f64 {
    const ZERO: Self = 0.0;
    const NEG_INFINITY: Self = f64::NEG_INFINITY;
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for f64 {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_row_major() {
        let data = [1, 2, 3, 4, 5, 6, 7, 8, 9];
        let m = SquareMatrix::new(&data, 3).unwrap();
        assert_eq!(m.row(1), &[4, 5, 6]);
        assert_eq!(m.n(), 3);
    }

    #[test]
    fn wrong_length_is_rejected() {
        let data = [0.0f32; 8];
        let err = SquareMatrix::new(&data, 3).unwrap_err();
        assert_eq!(err, ShapeError::WrongLength { len: 8, n: 3 });
        assert_eq!(err.to_string(), "matrix data has 8 entries, expected 3×3");
        // n*n overflowing usize must not wrap around to a "valid" length.
        assert!(SquareMatrix::new(&data, usize::MAX).is_err());
    }
}
