//! `viper_mining`'s adaptive miner on numpy arrays.

use numpy::PyArray1;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use viper_mining::{AdaptiveConfig, AdaptiveMiner, Miner, Similarities};

use crate::arrays::{index_array, small_f32, value_error};

/// VIPeR's adaptive miner: a loss-difference controller over hardness ranks shared by all
/// anchors (``viper_mining::AdaptiveMiner``).
///
/// A negative rank ``j`` and a positive rank ``i`` start at 0 (the hardest: highest
/// ``s_an``, lowest ``s_ap``). After each observed step with batch-mean loss ``L_k`` and
/// ``ΔL = L_k - L_{k-1}``: ``ΔL > t_d`` moves both ranks one step easier, ``-ΔL > t_e`` one
/// step harder, otherwise they stay; ranks are clamped to the candidates of the last
/// :meth:`select`. The first observed step only records the loss. Defaults ``t_d = 0.05``,
/// ``t_e = 0.03``; ``ValueError`` for non-finite thresholds.
#[pyclass(module = "viper_rs", name = "AdaptiveMiner")]
struct PyAdaptiveMiner {
    inner: AdaptiveMiner,
}

/// One index per anchor.
type Indices<'py> = Bound<'py, PyArray1<i64>>;

fn miner(t_d: f32, t_e: f32) -> PyResult<PyAdaptiveMiner> {
    if !(t_d.is_finite() && t_e.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "t_d and t_e must be finite, got t_d={t_d}, t_e={t_e}"
        )));
    }
    Ok(PyAdaptiveMiner {
        inner: AdaptiveMiner::new(AdaptiveConfig { t_d, t_e }),
    })
}

#[pymethods]
impl PyAdaptiveMiner {
    #[new]
    #[pyo3(signature = (t_d = 0.05, t_e = 0.03))]
    fn new(t_d: f32, t_e: f32) -> PyResult<Self> {
        miner(t_d, t_e)
    }

    /// The official code's Nordland setting: ``t_d = 0.08``, ``t_e = 0.03``.
    #[staticmethod]
    fn official_nordland() -> PyResult<Self> {
        let c = AdaptiveConfig::official_nordland();
        miner(c.t_d, c.t_e)
    }

    /// Picks one positive and one negative per anchor at the current ranks.
    ///
    /// ``sim_ap``: (A, m) similarities of each anchor to its m candidate positives;
    /// ``sim_an``: (A, n) to its n candidate negatives (array-likes, read as float32). Returns
    /// ``(positive, negative)``, two int64 arrays of shape (A,) indexing each anchor's
    /// candidates. Ties keep the lower index first. ``ValueError`` unless both are 2-D with
    /// the same A and m, n >= 1.
    fn select<'py>(
        &mut self,
        py: Python<'py>,
        sim_ap: &Bound<'py, PyAny>,
        sim_an: &Bound<'py, PyAny>,
    ) -> PyResult<(Indices<'py>, Indices<'py>)> {
        let (ap_shape, ap) = small_f32(sim_ap, 2, "sim_ap")?;
        let (an_shape, an) = small_f32(sim_an, 2, "sim_an")?;
        if ap_shape[0] != an_shape[0] {
            return Err(PyValueError::new_err(format!(
                "sim_ap has {} anchors (rows) but sim_an has {}",
                ap_shape[0], an_shape[0]
            )));
        }
        let sims = Similarities::new(ap_shape[0], ap_shape[1], an_shape[1], &ap, &an)
            .map_err(value_error)?;
        let chosen = self.inner.select(&sims);
        Ok((
            index_array(py, &chosen.positive),
            index_array(py, &chosen.negative),
        ))
    }

    /// Reports the losses of the triplets the last :meth:`select` chose (1-D array-like, one
    /// per triplet). Empty or non-finite feedback is ignored.
    fn observe(&mut self, triplet_losses: &Bound<'_, PyAny>) -> PyResult<()> {
        let (_, losses) = small_f32(triplet_losses, 1, "triplet_losses")?;
        self.inner.observe(&losses);
        Ok(())
    }

    /// Current shared positive rank ``i`` (0 = lowest ``s_ap``).
    #[getter]
    fn positive_rank(&self) -> usize {
        self.inner.positive_rank()
    }

    /// Current shared negative rank ``j`` (0 = highest ``s_an``).
    #[getter]
    fn negative_rank(&self) -> usize {
        self.inner.negative_rank()
    }

    /// The last observed batch-mean loss (``None`` before the first step).
    #[getter]
    fn previous_loss(&self) -> Option<f32> {
        self.inner.previous_loss()
    }

    /// T_d: a loss increase above it makes mining easier.
    #[getter]
    fn t_d(&self) -> f32 {
        self.inner.config().t_d
    }

    /// T_e: a loss decrease above it makes mining harder.
    #[getter]
    fn t_e(&self) -> f32 {
        self.inner.config().t_e
    }

    fn __repr__(&self) -> String {
        format!(
            "AdaptiveMiner(t_d={}, t_e={}, positive_rank={}, negative_rank={})",
            self.inner.config().t_d,
            self.inner.config().t_e,
            self.inner.positive_rank(),
            self.inner.negative_rank()
        )
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyAdaptiveMiner>()?;
    Ok(())
}
