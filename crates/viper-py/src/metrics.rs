//! `viper_metrics` on numpy arrays: R@100P, recall@k, the continual-learning summaries.

use numpy::{PyArray2, ToPyArray};
use pyo3::exceptions::{PyIndexError, PyKeyError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use viper_metrics::{ContinualMetrics, EvalMatrix, RecallAtK, Score, ShapeError, SquareMatrix};

use crate::arrays::{
    check_finite, relevance_mask, relevance_matrix, similarity_matrix, small_f64, value_error,
    FloatSlice,
};

/// A retrieval metric over (similarity, relevance), generic over the similarity precision.
trait Metric: Sync {
    type Output: Send;
    fn run<S: Score>(
        &self,
        similarity: SquareMatrix<'_, S>,
        relevant: SquareMatrix<'_, bool>,
    ) -> Result<Self::Output, ShapeError>;
}

/// Validates the inputs, then runs `metric` with the GIL released: finiteness check,
/// relevance mask and the metric itself all run in parallel (rayon), on the caller's buffers
/// when they are C-contiguous.
fn retrieval<M: Metric>(
    py: Python<'_>,
    similarity: &Bound<'_, PyAny>,
    relevance: &Bound<'_, PyAny>,
    threshold: Option<f64>,
    metric: &M,
) -> PyResult<M::Output> {
    let (n, sim) = similarity_matrix(similarity, "similarity")?;
    let (n_rel, rel) = relevance_matrix(relevance, threshold, "relevance")?;
    if n != n_rel {
        return Err(PyValueError::new_err(format!(
            "similarity is {n}×{n} but relevance is {n_rel}×{n_rel}"
        )));
    }
    let sim = sim.slice("similarity")?;
    let rel = rel.slice(threshold, "relevance")?;
    py.detach(|| {
        check_finite(sim, n, "similarity")?;
        let mask = relevance_mask(rel, n, "relevance")?;
        let relevant = SquareMatrix::new(&mask, n).map_err(value_error)?;
        match sim {
            FloatSlice::F32(s) => {
                metric.run(SquareMatrix::new(s, n).map_err(value_error)?, relevant)
            }
            FloatSlice::F64(s) => {
                metric.run(SquareMatrix::new(s, n).map_err(value_error)?, relevant)
            }
        }
        .map_err(value_error)
    })
}

struct PerQuery;
impl Metric for PerQuery {
    type Output = f64;
    fn run<S: Score>(
        &self,
        s: SquareMatrix<'_, S>,
        r: SquareMatrix<'_, bool>,
    ) -> Result<f64, ShapeError> {
        viper_metrics::r100p_per_query(s, r)
    }
}

struct Global;
impl Metric for Global {
    type Output = f64;
    fn run<S: Score>(
        &self,
        s: SquareMatrix<'_, S>,
        r: SquareMatrix<'_, bool>,
    ) -> Result<f64, ShapeError> {
        viper_metrics::r100p_global(s, r)
    }
}

struct Recall(Vec<usize>);
impl Metric for Recall {
    type Output = RecallAtK;
    fn run<S: Score>(
        &self,
        s: SquareMatrix<'_, S>,
        r: SquareMatrix<'_, bool>,
    ) -> Result<RecallAtK, ShapeError> {
        viper_metrics::recall_at_k(s, r, &self.0)
    }
}

/// Per-query recall at 100 % precision (AirLoop/VIPeR definition, the paper's number).
///
/// ``similarity``: N×N float32 or float64 array (e.g. cosine similarities), row = query.
/// ``relevance``: N×N bool mask, or float32/float64 ground truth together with ``threshold``
/// (a pair is relevant where ``relevance > threshold``, strictly, as ``viper metrics r100p``).
///
/// For query ``q``, rank all frames by similarity; ``k_q`` = length of the leading run of
/// relevant frames, ``n_q`` = number of relevant frames, ``r_q = k_q / n_q`` (0 when
/// ``n_q = 0``; such queries still count). Returns the mean of ``r_q`` over all N queries.
/// The diagonal is ignored; the query itself stays in the ranking as an irrelevant frame with
/// similarity 0. A relevant frame tied with the best irrelevant one is not leading.
///
/// C-contiguous inputs are read in place (no copy); the computation releases the GIL and runs
/// rows in parallel. Raises ``ValueError`` for a non-square or mismatched shape, an
/// unsupported dtype, or a NaN/infinite value.
#[pyfunction]
#[pyo3(signature = (similarity, relevance, threshold = None))]
fn r100p_per_query(
    py: Python<'_>,
    similarity: &Bound<'_, PyAny>,
    relevance: &Bound<'_, PyAny>,
    threshold: Option<f64>,
) -> PyResult<f64> {
    retrieval(py, similarity, relevance, threshold, &PerQuery)
}

/// Global-sweep recall at 100 % precision: one similarity threshold for all pairs.
///
/// Candidates are all ordered pairs ``(q, j)``, ``q != j``. With ``θ*`` = the largest
/// similarity over irrelevant pairs, returns ``#{relevant pairs with s > θ*} / #{relevant
/// pairs}`` (1 with no irrelevant pair, 0 with no relevant pair). Inputs, errors and threading
/// as :func:`r100p_per_query`.
#[pyfunction]
#[pyo3(signature = (similarity, relevance, threshold = None))]
fn r100p_global(
    py: Python<'_>,
    similarity: &Bound<'_, PyAny>,
    relevance: &Bound<'_, PyAny>,
    threshold: Option<f64>,
) -> PyResult<f64> {
    retrieval(py, similarity, relevance, threshold, &Global)
}

/// Recall@k: the fraction of queries with a relevant frame among their k most similar frames.
///
/// The query is not in its own database (diagonal ignored); an irrelevant frame tied with the
/// best relevant one ranks first. Queries without any relevant frame are excluded from the
/// denominator (``evaluated_queries``); with none left every recall is 0. ``ks``: cut-offs,
/// each at least 1 (default 1, 5, 10). Inputs, errors and threading as
/// :func:`r100p_per_query`. Returns a :class:`RecallAtK`.
#[pyfunction]
#[pyo3(signature = (similarity, relevance, ks = vec![1, 5, 10], threshold = None))]
fn recall_at_k(
    py: Python<'_>,
    similarity: &Bound<'_, PyAny>,
    relevance: &Bound<'_, PyAny>,
    ks: Vec<i64>,
    threshold: Option<f64>,
) -> PyResult<PyRecallAtK> {
    let ks = ks
        .into_iter()
        .map(|k| {
            usize::try_from(k).ok().filter(|&k| k >= 1).ok_or_else(|| {
                PyValueError::new_err(format!("ks: cut-offs must be at least 1, got {k}"))
            })
        })
        .collect::<PyResult<Vec<usize>>>()?;
    let inner = retrieval(py, similarity, relevance, threshold, &Recall(ks))?;
    Ok(PyRecallAtK { inner })
}

/// Result of :func:`recall_at_k`: ``recall[i]`` is recall@``ks[i]``.
#[pyclass(frozen, module = "viper_rs", name = "RecallAtK")]
struct PyRecallAtK {
    inner: RecallAtK,
}

#[pymethods]
impl PyRecallAtK {
    /// The cut-offs, in the order requested.
    #[getter]
    fn ks(&self) -> Vec<usize> {
        self.inner.ks.clone()
    }

    /// ``recall[i]`` = recall@``ks[i]``, in [0, 1].
    #[getter]
    fn recall(&self) -> Vec<f64> {
        self.inner.recall.clone()
    }

    /// Queries with at least one relevant frame: the denominator of every recall.
    #[getter]
    fn evaluated_queries(&self) -> usize {
        self.inner.evaluated_queries
    }

    /// Recall at cut-off ``k``, or ``None`` if ``k`` was not requested.
    fn get(&self, k: i64) -> Option<f64> {
        usize::try_from(k).ok().and_then(|k| self.inner.get(k))
    }

    /// ``{k: recall@k}`` in the order requested.
    fn as_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, r) in self.inner.ks.iter().zip(&self.inner.recall) {
            d.set_item(k, r)?;
        }
        Ok(d)
    }

    /// Recall at cut-off ``k``; ``KeyError`` if it was not requested.
    fn __getitem__(&self, k: i64) -> PyResult<f64> {
        self.get(k).ok_or_else(|| PyKeyError::new_err(k))
    }

    fn __repr__(&self) -> String {
        let pairs: Vec<String> = self
            .inner
            .ks
            .iter()
            .zip(&self.inner.recall)
            .map(|(k, r)| format!("{k}: {r}"))
            .collect();
        format!(
            "RecallAtK({{{}}}, evaluated_queries={})",
            pairs.join(", "),
            self.inner.evaluated_queries
        )
    }
}

/// The evaluation matrix of a continual run and its AP / BWT / FWT summaries.
///
/// ``matrix``: T×T array-like, ``matrix[i][j]`` = score (R@100P) on environment ``j`` after
/// training environments ``0..=i``. ``baseline``: optional length-T scores before any
/// training. Raises ``ValueError`` unless the matrix is square with T ≥ 1, the baseline has T
/// values and every value is finite.
///
/// Díaz-Rodríguez summaries: :meth:`ap`, :meth:`bwt`, :meth:`fwt`; GEM ones: :meth:`gem_acc`,
/// :meth:`gem_bwt`, :meth:`gem_fwt`. A mean over an empty set (BWT, FWT when T = 1; GEM FWT
/// without a baseline) is ``None``.
#[pyclass(frozen, module = "viper_rs", name = "EvalMatrix")]
struct PyEvalMatrix {
    inner: EvalMatrix,
}

fn eval_matrix(
    matrix: &Bound<'_, PyAny>,
    baseline: Option<&Bound<'_, PyAny>>,
) -> PyResult<EvalMatrix> {
    let (shape, values) = small_f64(matrix, 2, "matrix")?;
    let cols = shape[1];
    let rows: Vec<Vec<f64>> = if cols == 0 {
        vec![Vec::new(); shape[0]]
    } else {
        values.chunks(cols).map(<[f64]>::to_vec).collect()
    };
    let baseline = baseline
        .map(|b| small_f64(b, 1, "baseline").map(|(_, v)| v))
        .transpose()?;
    EvalMatrix::new(rows, baseline).map_err(value_error)
}

fn summary_dict<'py>(py: Python<'py>, s: &ContinualMetrics) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("ap", s.ap)?;
    d.set_item("bwt", s.bwt)?;
    d.set_item("fwt", s.fwt)?;
    d.set_item("gem_acc", s.gem_acc)?;
    d.set_item("gem_bwt", s.gem_bwt)?;
    d.set_item("gem_fwt", s.gem_fwt)?;
    Ok(d)
}

#[pymethods]
impl PyEvalMatrix {
    #[new]
    #[pyo3(signature = (matrix, baseline = None))]
    fn new(matrix: &Bound<'_, PyAny>, baseline: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        Ok(PyEvalMatrix {
            inner: eval_matrix(matrix, baseline)?,
        })
    }

    /// T, the number of environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.inner.num_envs()
    }

    /// The T×T matrix as a float64 array.
    #[getter]
    fn matrix<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let t = self.inner.num_envs();
        numpy::ndarray::Array2::from_shape_fn((t, t), |(i, j)| self.inner.get(i, j)).to_pyarray(py)
    }

    /// The before-training row, or ``None``.
    #[getter]
    fn baseline(&self) -> Option<Vec<f64>> {
        self.inner.baseline().map(<[f64]>::to_vec)
    }

    /// ``P[i][j]``: score on environment ``j`` after training environment ``i``
    /// (``IndexError`` outside ``0..T``).
    fn get(&self, i: usize, j: usize) -> PyResult<f64> {
        let t = self.inner.num_envs();
        if i >= t || j >= t {
            return Err(PyIndexError::new_err(format!(
                "({i}, {j}) is outside the {t}×{t} evaluation matrix"
            )));
        }
        Ok(self.inner.get(i, j))
    }

    /// Díaz-Rodríguez average performance: mean of ``P[i][j]`` over ``i >= j``.
    fn ap(&self) -> f64 {
        self.inner.ap()
    }

    /// Díaz-Rodríguez backward transfer: mean over ``i > j`` of ``P[i][j] - P[j][j]``
    /// (negative = forgetting); ``None`` when T = 1.
    fn bwt(&self) -> Option<f64> {
        self.inner.bwt()
    }

    /// Díaz-Rodríguez forward transfer: mean of ``P[i][j]`` over ``i < j``; ``None`` when T = 1.
    fn fwt(&self) -> Option<f64> {
        self.inner.fwt()
    }

    /// GEM accuracy: mean of the last row.
    fn gem_acc(&self) -> f64 {
        self.inner.gem_acc()
    }

    /// GEM backward transfer: mean over ``j < T-1`` of ``P[T-1][j] - P[j][j]``; ``None`` when T = 1.
    fn gem_bwt(&self) -> Option<f64> {
        self.inner.gem_bwt()
    }

    /// GEM forward transfer: mean over ``j >= 1`` of ``P[j-1][j] - baseline[j]``; ``None``
    /// without a baseline or when T = 1.
    fn gem_fwt(&self) -> Option<f64> {
        self.inner.gem_fwt()
    }

    /// All summaries: ``{"ap", "bwt", "fwt", "gem_acc", "gem_bwt", "gem_fwt"}`` (``None`` where
    /// undefined).
    fn summary<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        summary_dict(py, &self.inner.summary())
    }

    fn __repr__(&self) -> String {
        format!(
            "EvalMatrix(num_envs={}, baseline={})",
            self.inner.num_envs(),
            self.inner.baseline().is_some()
        )
    }
}

/// AP / BWT / FWT (Díaz-Rodríguez) and GEM ACC / BWT / FWT of an evaluation matrix, as a dict
/// (see :class:`EvalMatrix`; same arguments and errors).
#[pyfunction]
#[pyo3(signature = (matrix, baseline = None))]
fn continual_metrics<'py>(
    py: Python<'py>,
    matrix: &Bound<'py, PyAny>,
    baseline: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    summary_dict(py, &eval_matrix(matrix, baseline)?.summary())
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(r100p_per_query, m)?)?;
    m.add_function(wrap_pyfunction!(r100p_global, m)?)?;
    m.add_function(wrap_pyfunction!(recall_at_k, m)?)?;
    m.add_function(wrap_pyfunction!(continual_metrics, m)?)?;
    m.add_class::<PyRecallAtK>()?;
    m.add_class::<PyEvalMatrix>()?;
    Ok(())
}
