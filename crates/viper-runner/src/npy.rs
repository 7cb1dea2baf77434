//! Two-dimensional float matrices in NumPy's `.npy` format: N×d descriptors, N×N similarity
//! and relevance matrices, the exchange format with the PyTorch/NumPy tooling.
//!
//! Reading accepts `float32` and `float64` (either endianness, C or Fortran order; Fortran is
//! transposed into row-major) and rejects anything else with an error that names the file:
//! a missing or unreadable file, a file that is not `.npy`, another dtype, a shape that is
//! not 2-D, truncated data, and NaN or infinite values (with their position). Writing is
//! atomic: a temporary file in the target directory, renamed into place.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read};
use std::path::Path;

use anyhow::{bail, Context};
use npyz::{DType, Endianness, NpyFile, NpyHeader, Order, TypeChar, WriterBuilder};

/// A dense row-major matrix: entry (r, c) is `data[r * cols + c]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix<T> {
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// `rows * cols` values, row-major.
    pub data: Vec<T>,
}

impl<T> Matrix<T> {
    /// Wraps row-major data; fails unless `data.len() == rows * cols`.
    pub fn new(rows: usize, cols: usize, data: Vec<T>) -> anyhow::Result<Self> {
        if rows.checked_mul(cols) != Some(data.len()) {
            bail!(
                "a {rows}×{cols} matrix needs {} values, got {}",
                rows.saturating_mul(cols),
                data.len()
            );
        }
        Ok(Self { rows, cols, data })
    }

    /// Row `r`.
    ///
    /// # Panics
    /// If `r >= rows`.
    pub fn row(&self, r: usize) -> &[T] {
        &self.data[r * self.cols..(r + 1) * self.cols]
    }

    /// Fails, naming `path`, unless the matrix is square (N×N) with N ≥ 1; returns N.
    pub fn ensure_square(&self, path: &Path) -> anyhow::Result<usize> {
        if self.rows != self.cols {
            bail!(
                "{}: expected a square N×N matrix, found {}×{}",
                path.display(),
                self.rows,
                self.cols
            );
        }
        if self.rows == 0 {
            bail!("{}: the matrix is empty (0×0)", path.display());
        }
        Ok(self.rows)
    }

    /// Shape as `rows×cols`, for messages.
    pub fn shape_string(&self) -> String {
        format!("{}×{}", self.rows, self.cols)
    }
}

/// A matrix in the float type it was stored with.
#[derive(Debug, Clone, PartialEq)]
pub enum FloatMatrix {
    /// Stored as `float32`.
    F32(Matrix<f32>),
    /// Stored as `float64`.
    F64(Matrix<f64>),
}

impl FloatMatrix {
    /// `(rows, cols)`.
    pub fn shape(&self) -> (usize, usize) {
        match self {
            FloatMatrix::F32(m) => (m.rows, m.cols),
            FloatMatrix::F64(m) => (m.rows, m.cols),
        }
    }

    /// Fails, naming `path`, unless the matrix is square (N×N) with N ≥ 1; returns N.
    pub fn ensure_square(&self, path: &Path) -> anyhow::Result<usize> {
        match self {
            FloatMatrix::F32(m) => m.ensure_square(path),
            FloatMatrix::F64(m) => m.ensure_square(path),
        }
    }

    /// The values as `f32` (float64 files are rounded to nearest).
    pub fn into_f32(self) -> Matrix<f32> {
        match self {
            FloatMatrix::F32(m) => m,
            FloatMatrix::F64(m) => Matrix {
                rows: m.rows,
                cols: m.cols,
                data: m.data.into_iter().map(|v| v as f32).collect(),
            },
        }
    }

    /// The values as `f64` (exact for both stored types).
    pub fn into_f64(self) -> Matrix<f64> {
        match self {
            FloatMatrix::F32(m) => Matrix {
                rows: m.rows,
                cols: m.cols,
                data: m.data.into_iter().map(f64::from).collect(),
            },
            FloatMatrix::F64(m) => m,
        }
    }

    /// Applies `f` to every value (as `f64`, exact), keeping the shape: e.g. a relevance mask
    /// `G > τ` from a graded relevance matrix without first converting it to f64.
    pub fn map<U>(&self, f: impl Fn(f64) -> U) -> Matrix<U> {
        let (rows, cols) = self.shape();
        let data = match self {
            FloatMatrix::F32(m) => m.data.iter().map(|&v| f(f64::from(v))).collect(),
            FloatMatrix::F64(m) => m.data.iter().map(|&v| f(v)).collect(),
        };
        Matrix { rows, cols, data }
    }
}

/// Reads a 2-D `float32` or `float64` `.npy` file in its stored type.
pub fn read_matrix(path: &Path) -> anyhow::Result<FloatMatrix> {
    let shown = path.display();
    let file = File::open(path).with_context(|| format!("{shown}: cannot open"))?;
    let mut reader = BufReader::with_capacity(1 << 20, file);
    let header = NpyHeader::from_reader(&mut reader)
        .with_context(|| format!("{shown}: not a valid .npy file"))?;
    let (rows, cols) = match *header.shape() {
        [rows, cols] => (
            usize::try_from(rows).context("row count overflows usize"),
            usize::try_from(cols).context("column count overflows usize"),
        ),
        ref other => bail!(
            "{shown}: expected a 2-D matrix, found shape {:?} ({}-D)",
            other,
            other.len()
        ),
    };
    let (rows, cols) = (
        rows.with_context(|| format!("{shown}: shape too large"))?,
        cols.with_context(|| format!("{shown}: shape too large"))?,
    );
    let fortran = header.order() == Order::Fortran;
    let dtype = header.dtype();
    let little_endian = match &dtype {
        DType::Plain(ts) => ts.endianness() == Endianness::Little && cfg!(target_endian = "little"),
        _ => false,
    };
    let source = if little_endian {
        Source::Bulk(reader)
    } else {
        Source::Npyz(NpyFile::with_header(header, reader))
    };
    let matrix = match float_width(&dtype) {
        Some(4) => FloatMatrix::F32(read_data::<f32>(source, rows, cols, fortran, path)?),
        Some(8) => FloatMatrix::F64(read_data::<f64>(source, rows, cols, fortran, path)?),
        _ => bail!(
            "{shown}: unsupported dtype '{}', expected float32 ('<f4') or float64 ('<f8')",
            dtype.descr().trim_matches('\'')
        ),
    };
    Ok(matrix)
}

/// Where the data of an opened file is read from: the native little-endian layout is read in
/// bulk (one pass over large blocks, ≈ 5× faster than npyz's per-element path on a 12 000 ×
/// 12 000 matrix); anything else goes through npyz.
enum Source {
    Bulk(BufReader<File>),
    Npyz(NpyFile<BufReader<File>>),
}

/// Reads a 2-D float `.npy` file as `f32` (float64 values rounded to nearest).
pub fn read_f32(path: &Path) -> anyhow::Result<Matrix<f32>> {
    read_matrix(path).map(FloatMatrix::into_f32)
}

/// Reads a 2-D float `.npy` file as `f64`.
pub fn read_f64(path: &Path) -> anyhow::Result<Matrix<f64>> {
    read_matrix(path).map(FloatMatrix::into_f64)
}

/// Byte width of a plain float dtype, `None` for any other dtype.
fn float_width(dtype: &DType) -> Option<u64> {
    match dtype {
        DType::Plain(ts) if ts.type_char() == TypeChar::Float => Some(ts.size_field()),
        _ => None,
    }
}

/// A float type stored in `.npy` files.
trait NpyFloat: npyz::Deserialize + Copy {
    fn is_finite(self) -> bool;
    /// The value of its little-endian bytes (`bytes.len()` is the type's size).
    fn from_le(bytes: &[u8]) -> Self;
}
impl NpyFloat for f32 {
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
    fn from_le(bytes: &[u8]) -> Self {
        f32::from_le_bytes(bytes.try_into().expect("4 bytes"))
    }
}
impl NpyFloat for f64 {
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    fn from_le(bytes: &[u8]) -> Self {
        f64::from_le_bytes(bytes.try_into().expect("8 bytes"))
    }
}

/// `n` little-endian values, read in 4 MiB blocks.
fn read_le<T: NpyFloat>(reader: &mut impl Read, n: usize) -> std::io::Result<Vec<T>> {
    let width = std::mem::size_of::<T>();
    let mut out = Vec::with_capacity(n);
    let mut block = vec![0u8; (4 << 20) / width * width];
    let mut left = n * width;
    while left > 0 {
        let take = left.min(block.len());
        reader.read_exact(&mut block[..take])?;
        out.extend(block[..take].chunks_exact(width).map(T::from_le));
        left -= take;
    }
    Ok(out)
}

fn read_data<T: NpyFloat>(
    source: Source,
    rows: usize,
    cols: usize,
    fortran: bool,
    path: &Path,
) -> anyhow::Result<Matrix<T>> {
    let shown = path.display();
    let stored = match source {
        Source::Bulk(mut reader) => read_le::<T>(&mut reader, rows * cols),
        Source::Npyz(npy) => npy.into_vec::<T>(),
    }
    .with_context(|| format!("{shown}: reading the data of a {rows}×{cols} matrix"))?;
    if stored.len() != rows * cols {
        bail!(
            "{shown}: header says {rows}×{cols} but the file holds {} values",
            stored.len()
        );
    }
    let data = if fortran {
        // Column-major on disk: entry (r, c) is stored at c * rows + r.
        let mut data = Vec::with_capacity(stored.len());
        for r in 0..rows {
            data.extend((0..cols).map(|c| stored[c * rows + r]));
        }
        data
    } else {
        stored
    };
    if let Some(k) = data.iter().position(|v| !v.is_finite()) {
        bail!(
            "{shown}: value at row {}, column {} is not finite (NaN or infinite)",
            k / cols,
            k % cols
        );
    }
    Matrix::new(rows, cols, data).with_context(|| format!("{shown}: inconsistent shape"))
}

/// A float type that can be written to `.npy`.
pub trait WritableFloat: npyz::Serialize + npyz::AutoSerialize + Copy {}
impl WritableFloat for f32 {}
impl WritableFloat for f64 {}

/// Writes `matrix` as a C-order `.npy` file (`<f4` for f32, `<f8` for f64), atomically.
pub fn write_matrix<T: WritableFloat>(path: &Path, matrix: &Matrix<T>) -> anyhow::Result<()> {
    let shown = path.display();
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir).with_context(|| {
        format!(
            "{shown}: cannot create a temporary file in {}",
            dir.display()
        )
    })?;
    {
        let mut out = BufWriter::with_capacity(1 << 20, tmp.as_file_mut());
        let mut writer = npyz::WriteOptions::<T>::new()
            .default_dtype()
            .shape(&[matrix.rows as u64, matrix.cols as u64])
            .writer(&mut out)
            .begin_nd()
            .with_context(|| format!("{shown}: writing the header"))?;
        writer
            .extend(matrix.data.iter().copied())
            .and_then(|()| writer.finish())
            .with_context(|| format!("{shown}: writing the data"))?;
    }
    tmp.as_file()
        .sync_all()
        .with_context(|| format!("{shown}: flushing"))?;
    tmp.persist(path)
        .with_context(|| format!("{shown}: renaming the temporary file into place"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(err: anyhow::Error) -> String {
        format!("{err:#}")
    }

    /// Writes any npyz element type with the given shape and order.
    fn write_raw<T: npyz::AutoSerialize + Copy>(
        path: &Path,
        shape: &[u64],
        order: Order,
        data: &[T],
    ) {
        let mut out = Vec::new();
        let mut w = npyz::WriteOptions::<T>::new()
            .default_dtype()
            .order(order)
            .shape(shape)
            .writer(&mut out)
            .begin_nd()
            .unwrap();
        w.extend(data.iter().copied()).unwrap();
        w.finish().unwrap();
        std::fs::write(path, out).unwrap();
    }

    #[test]
    fn f32_and_f64_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let a = Matrix::new(2, 3, vec![1.0f32, -2.5, 3.25, 0.0, 1e-8, -7.0]).unwrap();
        let p = dir.path().join("a.npy");
        write_matrix(&p, &a).unwrap();
        assert_eq!(read_matrix(&p).unwrap(), FloatMatrix::F32(a.clone()));
        let b = Matrix::new(3, 1, vec![0.1f64, 0.2, 0.3]).unwrap();
        let q = dir.path().join("b.npy");
        write_matrix(&q, &b).unwrap();
        assert_eq!(read_f64(&q).unwrap(), b);
        // Conversions: f64 → f32 rounds, f32 → f64 is exact.
        assert_eq!(read_f32(&q).unwrap().data, vec![0.1f32, 0.2, 0.3]);
        assert_eq!(read_f64(&p).unwrap().data[1], -2.5);
        assert_eq!(a.row(1), &[0.0, 1e-8, -7.0]);
    }

    #[test]
    fn fortran_order_is_transposed_into_row_major() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.npy");
        // Column-major data of [[1, 2, 3], [4, 5, 6]].
        write_raw(
            &p,
            &[2, 3],
            Order::Fortran,
            &[1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0],
        );
        assert_eq!(
            read_f64(&p).unwrap(),
            Matrix::new(2, 3, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap()
        );
    }

    #[test]
    fn big_endian_files_read_like_little_endian_ones() {
        let dir = tempfile::tempdir().unwrap();
        let values = [1.5f64, -2.25, 3.0e-7, 4.0, 5.5, 6.0];
        // NumPy's '>f8' of [[1.5, -2.25, 3e-7], [4, 5.5, 6]]: header, then big-endian bytes.
        let mut out = Vec::new();
        let mut w = npyz::WriteOptions::<f64>::new()
            .dtype(DType::parse("'>f8'").unwrap())
            .shape(&[2, 3])
            .writer(&mut out)
            .begin_nd()
            .unwrap();
        w.extend(values.iter().copied()).unwrap();
        w.finish().unwrap();
        assert_eq!(&out[out.len() - 8..], &6.0f64.to_be_bytes());
        let p = dir.path().join("be.npy");
        std::fs::write(&p, out).unwrap();
        assert_eq!(
            read_f64(&p).unwrap(),
            Matrix::new(2, 3, values.to_vec()).unwrap()
        );
    }

    #[test]
    fn a_large_little_endian_matrix_reads_back_across_read_blocks() {
        // More than one 4 MiB block, and a last block that is not full.
        let (rows, cols) = (1031, 1100);
        let data: Vec<f32> = (0..rows * cols).map(|i| (i as f32).sqrt() - 17.0).collect();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("large.npy");
        let matrix = Matrix::new(rows, cols, data).unwrap();
        write_matrix(&p, &matrix).unwrap();
        assert_eq!(read_f32(&p).unwrap(), matrix);
    }

    #[test]
    fn errors_name_the_file_and_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.npy");
        let e = message(read_matrix(&missing).unwrap_err());
        assert!(e.contains("missing.npy: cannot open"), "{e}");

        let text = dir.path().join("text.npy");
        std::fs::write(&text, "hello, not numpy\n").unwrap();
        let e = message(read_matrix(&text).unwrap_err());
        assert!(e.contains("text.npy: not a valid .npy file"), "{e}");

        let ints = dir.path().join("ints.npy");
        write_raw(&ints, &[3, 2], Order::C, &[1i64; 6]);
        let e = message(read_matrix(&ints).unwrap_err());
        assert!(e.contains("ints.npy: unsupported dtype '<i8'"), "{e}");

        let vector = dir.path().join("vector.npy");
        write_raw(&vector, &[4], Order::C, &[1.0f32; 4]);
        let e = message(read_matrix(&vector).unwrap_err());
        assert!(
            e.contains("vector.npy: expected a 2-D matrix, found shape [4]"),
            "{e}"
        );

        let nan = dir.path().join("nan.npy");
        write_matrix(
            &nan,
            &Matrix::new(2, 2, vec![0.0f32, 1.0, f32::NAN, 0.0]).unwrap(),
        )
        .unwrap();
        let e = message(read_matrix(&nan).unwrap_err());
        assert!(
            e.contains("nan.npy: value at row 1, column 0 is not finite"),
            "{e}"
        );

        let truncated = dir.path().join("truncated.npy");
        let full = dir.path().join("full.npy");
        write_matrix(&full, &Matrix::new(4, 4, vec![0.5f64; 16]).unwrap()).unwrap();
        let bytes = std::fs::read(&full).unwrap();
        std::fs::write(&truncated, &bytes[..bytes.len() - 20]).unwrap();
        let e = message(read_matrix(&truncated).unwrap_err());
        assert!(e.contains("truncated.npy: "), "{e}");

        let square = Matrix::new(2, 3, vec![0.0f32; 6]).unwrap();
        let e = message(square.ensure_square(Path::new("s.npy")).unwrap_err());
        assert_eq!(e, "s.npy: expected a square N×N matrix, found 2×3");
        assert!(Matrix::new(2, 2, vec![0.0f32; 3]).is_err());
    }
}
