//! `viper_memory`'s replay memories holding Python objects: the multi-stage bank and the
//! naive queue, with relevance from a Python callback or a precomputed matrix.

use std::cell::RefCell;
use std::collections::{HashMap, HashSet};

use numpy::{PyArray1, PyArray2, PyUntypedArray, ToPyArray};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use viper_memory::{
    Cuts, MultiStageConfig, NaiveQueueConfig, ReplayMemory, ReservoirCount, SampleError, Stage,
    TupleSpec,
};

use crate::arrays::{index_array, similarity_matrix, value_error, FloatArray, FloatSlice};

/// Most slots a memory may have: its relevance matrix (slots² f32) stays within 1 GiB.
const MAX_SLOTS: usize = 16_384;
/// Most slots one `sample` call may draw (anchors × candidates).
const MAX_DRAWN: usize = 1 << 24;

/// What the Rust memory stores: a key to the Python object, and the object's value when it
/// is a non-negative integer (its row and column in a precomputed relevance matrix).
#[derive(Debug, Clone)]
struct Item {
    key: u64,
    index: Option<usize>,
}

/// A replay memory of Python objects: the Rust memory over [`Item`]s, the objects by key, and
/// the generator every random choice draws from.
struct Core<M> {
    memory: M,
    objects: HashMap<u64, Py<PyAny>>,
    next_key: u64,
    rng: ChaCha8Rng,
}

/// Where relevance values come from for one `insert_batch`.
enum Relevance<'py> {
    /// `relevance(a, b) -> float`, called on the stored objects.
    Callback(Bound<'py, PyAny>),
    /// `R[a, b]`, the items being indices into the N×N matrix.
    Matrix(usize, FloatArray<'py>),
}

fn relevance_source<'py>(relevance: &Bound<'py, PyAny>) -> PyResult<Relevance<'py>> {
    if relevance.cast::<PyUntypedArray>().is_ok() {
        let (n, matrix) = similarity_matrix(relevance, "relevance")?;
        return Ok(Relevance::Matrix(n, matrix));
    }
    if relevance.is_callable() {
        return Ok(Relevance::Callback(relevance.clone()));
    }
    Err(PyTypeError::new_err(format!(
        "relevance must be a callable relevance(a, b) -> float or an N×N numpy array, got {}",
        relevance.get_type()
    )))
}

fn sample_error(e: SampleError) -> PyErr {
    crate::SampleError::new_err(e.to_string())
}

fn size(name: &str, value: i64) -> PyResult<usize> {
    usize::try_from(value)
        .map_err(|_| PyValueError::new_err(format!("{name} must be non-negative, got {value}")))
}

impl<M: ReplayMemory<Item> + Clone> Core<M> {
    fn new(memory: M, seed: u64) -> Self {
        Core {
            memory,
            objects: HashMap::new(),
            next_key: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    fn object<'py>(&self, py: Python<'py>, item: &Item) -> Option<Bound<'py, PyAny>> {
        self.objects.get(&item.key).map(|o| o.bind(py).clone())
    }

    /// Drops the objects no slot holds any more.
    fn prune(&mut self) {
        let store = self.memory.store();
        let live: HashSet<u64> = store
            .occupied_slots()
            .into_iter()
            .filter_map(|s| store.item(s).map(|i| i.key))
            .collect();
        self.objects.retain(|k, _| live.contains(k));
    }

    fn begin_environment(&mut self) {
        self.memory.begin_environment(&mut self.rng);
        self.prune();
    }

    fn insert_batch(
        &mut self,
        py: Python<'_>,
        items: &Bound<'_, PyAny>,
        relevance: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let source = relevance_source(relevance)?;
        let objects: Vec<Bound<'_, PyAny>> = items.try_iter()?.collect::<PyResult<_>>()?;
        let indices: Vec<Option<usize>> = objects
            .iter()
            .map(|o| {
                o.extract::<i64>()
                    .ok()
                    .and_then(|i| usize::try_from(i).ok())
            })
            .collect();
        if let Relevance::Matrix(n, _) = &source {
            let n = *n;
            for (k, (object, index)) in objects.iter().zip(&indices).enumerate() {
                if index.is_none_or(|i| i >= n) {
                    return Err(PyValueError::new_err(format!(
                        "with a relevance matrix the items must be integers in 0..{n} (row and \
                         column of the {n}×{n} matrix); item {k} is {}",
                        object.repr()?
                    )));
                }
            }
            let store = self.memory.store();
            for slot in store.occupied_slots() {
                if let Some(item) = store.item(slot) {
                    if item.index.is_none_or(|i| i >= n) {
                        return Err(PyValueError::new_err(format!(
                            "the item stored in slot {slot} is not an index into this {n}×{n} \
                             relevance matrix"
                        )));
                    }
                }
            }
        }
        let mut batch = Vec::with_capacity(objects.len());
        for (object, index) in objects.into_iter().zip(indices) {
            let key = self.next_key;
            self.next_key += 1;
            self.objects.insert(key, object.unbind());
            batch.push(Item { key, index });
        }
        let Core {
            memory,
            objects,
            rng,
            ..
        } = self;
        match source {
            Relevance::Matrix(n, matrix) => {
                // Validated above: every item involved indexes the matrix; nothing can fail.
                match matrix.slice("relevance")? {
                    FloatSlice::F32(r) => {
                        let f = |a: &Item, b: &Item| lookup(r, n, a, b, f32::NAN);
                        memory.insert_batch(batch, &f, rng);
                    }
                    FloatSlice::F64(r) => {
                        let f = |a: &Item, b: &Item| lookup(r, n, a, b, f64::NAN) as f32;
                        memory.insert_batch(batch, &f, rng);
                    }
                }
            }
            Relevance::Callback(callback) => {
                let new_keys: Vec<u64> = batch.iter().map(|i| i.key).collect();
                let backup = (memory.clone(), rng.clone());
                let failure: RefCell<Option<PyErr>> = RefCell::new(None);
                let f = |a: &Item, b: &Item| -> f32 {
                    if failure.borrow().is_some() {
                        return f32::NAN;
                    }
                    let (Some(oa), Some(ob)) = (objects.get(&a.key), objects.get(&b.key)) else {
                        return f32::NAN;
                    };
                    match callback
                        .call1((oa.bind(py), ob.bind(py)))
                        .and_then(|v| v.extract::<f64>())
                    {
                        Ok(v) => v as f32,
                        Err(e) => {
                            *failure.borrow_mut() = Some(e);
                            f32::NAN
                        }
                    }
                };
                memory.insert_batch(batch, &f, rng);
                if let Some(e) = failure.into_inner() {
                    // leave the memory as it was before the call
                    (*memory, *rng) = backup;
                    for key in new_keys {
                        objects.remove(&key);
                    }
                    return Err(e);
                }
            }
        }
        self.prune();
        Ok(())
    }

    fn store(&self) -> &viper_memory::SlotStore<Item> {
        self.memory.store()
    }

    fn objects_of<'py>(&self, py: Python<'py>, slots: &[usize]) -> Vec<Bound<'py, PyAny>> {
        slots
            .iter()
            .filter_map(|&s| self.store().item(s))
            .filter_map(|i| self.object(py, i))
            .collect()
    }

    fn relevance_matrix<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        let store = self.store();
        let slots = store.occupied_slots();
        let len = slots.len();
        numpy::ndarray::Array2::from_shape_fn((len, len), |(i, j)| {
            store.relevance(slots[i], slots[j]).unwrap_or(f32::NAN)
        })
        .to_pyarray(py)
    }

    #[allow(clippy::too_many_arguments)]
    fn sample(
        &mut self,
        py: Python<'_>,
        pos: f32,
        neg: f32,
        anchors: i64,
        positives: i64,
        negatives: i64,
        max_tries: i64,
        require_distinct_candidates: bool,
    ) -> PyResult<PyTupleBatch> {
        let spec = TupleSpec {
            anchors: size("anchors", anchors)?,
            positives: size("positives", positives)?,
            negatives: size("negatives", negatives)?,
            max_tries: size("max_tries", max_tries)?,
            require_distinct_candidates,
        };
        let drawn = spec
            .positives
            .checked_add(spec.negatives)
            .and_then(|c| c.checked_add(1))
            .and_then(|c| c.checked_mul(spec.anchors));
        if drawn.is_none_or(|d| d > MAX_DRAWN) {
            return Err(PyValueError::new_err(format!(
                "anchors × (1 + positives + negatives) must be at most {MAX_DRAWN}"
            )));
        }
        let cuts = Cuts { pos, neg };
        let Core { memory, rng, .. } = self;
        let batch = memory.sample(&spec, &cuts, rng).map_err(sample_error)?;
        let slots = batch.slots();
        let (a, m, n) = (batch.anchors.len(), spec.positives, spec.negatives);
        let out = PyTupleBatch {
            anchors: batch.anchors.clone(),
            positives: batch.positives.clone(),
            negatives: batch.negatives.clone(),
            shape: (a, m, n),
            tries: batch.tries,
            items: slots
                .iter()
                .map(|&s| {
                    self.store()
                        .item(s)
                        .and_then(|i| self.objects.get(&i.key))
                        .map(|o| o.clone_ref(py))
                        .unwrap_or_else(|| py.None())
                })
                .collect(),
            slots,
        };
        Ok(out)
    }
}

/// `R[a, b]` for items indexing the row-major N×N matrix `r`; `nan` for any other pair
/// (never happens: `insert_batch` checks the indices first).
fn lookup<T: Copy>(r: &[T], n: usize, a: &Item, b: &Item, nan: T) -> T {
    match (a.index, b.index) {
        (Some(i), Some(j)) if i < n && j < n => r[i * n + j],
        _ => nan,
    }
}

/// Tuples drawn by ``sample``: slot indices and the objects they hold.
///
/// ``anchors`` has shape (A,), ``positives`` (A, m), ``negatives`` (A, n): anchor ``a``'s
/// positives are ``positives[a]``. Slots may repeat (everything is drawn with replacement).
/// ``slots`` and ``items`` list the batch in the training order: anchors, then positives, then
/// negatives.
#[pyclass(frozen, module = "viper_rs", name = "TupleBatch")]
struct PyTupleBatch {
    anchors: Vec<usize>,
    positives: Vec<usize>,
    negatives: Vec<usize>,
    shape: (usize, usize, usize),
    /// Tries it took (1 = first).
    #[pyo3(get)]
    tries: usize,
    slots: Vec<usize>,
    items: Vec<Py<PyAny>>,
}

#[pymethods]
impl PyTupleBatch {
    /// Anchor slots, shape (A,).
    #[getter]
    fn anchors<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        index_array(py, &self.anchors)
    }

    /// Positive slots, shape (A, m).
    #[getter]
    fn positives<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let (a, m, _) = self.shape;
        index_matrix(py, &self.positives, a, m)
    }

    /// Negative slots, shape (A, n).
    #[getter]
    fn negatives<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let (a, _, n) = self.shape;
        index_matrix(py, &self.negatives, a, n)
    }

    /// All slots in batch order (anchors, positives, negatives).
    #[getter]
    fn slots(&self) -> Vec<usize> {
        self.slots.clone()
    }

    /// The objects of :attr:`slots`, in the same order.
    #[getter]
    fn items(&self, py: Python<'_>) -> Vec<Py<PyAny>> {
        self.items.iter().map(|o| o.clone_ref(py)).collect()
    }

    fn __repr__(&self) -> String {
        let (a, m, n) = self.shape;
        format!(
            "TupleBatch(anchors={a}, positives_per_anchor={m}, negatives_per_anchor={n}, tries={})",
            self.tries
        )
    }
}

/// A rows×cols int64 array of the row-major `values` (of length rows × cols).
fn index_matrix<'py>(
    py: Python<'py>,
    values: &[usize],
    rows: usize,
    cols: usize,
) -> Bound<'py, PyArray2<i64>> {
    numpy::ndarray::Array2::from_shape_fn((rows, cols), |(i, j)| {
        values.get(i * cols + j).map_or(-1, |&v| v as i64)
    })
    .to_pyarray(py)
}

fn stage_name(stage: Stage) -> &'static str {
    match stage {
        Stage::Sensory => "sensory",
        Stage::Working => "working",
        Stage::LongTerm => "long_term",
    }
}

fn parse_stage(name: &str) -> PyResult<Stage> {
    match name {
        "sensory" => Ok(Stage::Sensory),
        "working" => Ok(Stage::Working),
        "long_term" => Ok(Stage::LongTerm),
        other => Err(PyValueError::new_err(format!(
            "stage must be 'sensory', 'working' or 'long_term', got {other:?}"
        ))),
    }
}

/// The methods both memories share, each a thin wrapper of [`Core`]; `$extra` adds the
/// class's own methods to the same `#[pymethods]` block.
macro_rules! replay_memory_methods {
    ($class:ty, { $($extra:tt)* }) => {
        #[pymethods]
        impl $class {
            $($extra)*

            /// Starts a new environment (call it also before the first one): the memory's
            /// environment-switch update.
            fn begin_environment(&mut self) {
                self.core.begin_environment();
            }

            /// Writes one incoming batch, in stream order.
            ///
            /// ``relevance`` is either a callable ``relevance(a, b) -> float`` over the stored
            /// objects (larger = closer; may be asymmetric), or an N×N float32/float64 array,
            /// the items then being integer indices into it (``relevance[a, b]``). If the
            /// callable raises, the exception propagates and the memory is left as it was
            /// before the call.
            fn insert_batch(
                &mut self,
                py: Python<'_>,
                items: &Bound<'_, PyAny>,
                relevance: &Bound<'_, PyAny>,
            ) -> PyResult<()> {
                self.core.insert_batch(py, items, relevance)
            }

            /// Draws training tuples over all occupied slots (AirLoop's sampler).
            ///
            /// Anchors are uniform over the occupied slots; for each, ``positives`` slots with
            /// relevance ``>= pos`` and ``negatives`` with relevance ``<= neg``, uniform with
            /// replacement; up to ``max_tries`` redraws when some anchor lacks candidates
            /// (fewer than ``positives`` / ``negatives`` distinct ones when
            /// ``require_distinct_candidates``). Raises :class:`SampleError` when the memory
            /// is empty or no try succeeded.
            #[pyo3(signature = (pos, neg, *, anchors = 4, positives = 1, negatives = 1, max_tries = 10, require_distinct_candidates = true))]
            #[allow(clippy::too_many_arguments)]
            fn sample(
                &mut self,
                py: Python<'_>,
                pos: f32,
                neg: f32,
                anchors: i64,
                positives: i64,
                negatives: i64,
                max_tries: i64,
                require_distinct_candidates: bool,
            ) -> PyResult<PyTupleBatch> {
                self.core.sample(
                    py,
                    pos,
                    neg,
                    anchors,
                    positives,
                    negatives,
                    max_tries,
                    require_distinct_candidates,
                )
            }

            /// Number of occupied slots.
            fn __len__(&self) -> usize {
                self.core.store().len()
            }

            /// Total number of slots.
            #[getter]
            fn capacity(&self) -> usize {
                self.core.store().capacity()
            }

            /// The occupied slots, in increasing order.
            fn occupied_slots(&self) -> Vec<usize> {
                self.core.store().occupied_slots()
            }

            /// The stored objects, in :meth:`occupied_slots` order.
            fn items<'py>(&self, py: Python<'py>) -> Vec<Bound<'py, PyAny>> {
                self.core.objects_of(py, &self.core.store().occupied_slots())
            }

            /// The object in ``slot``, or ``None`` (empty slot or past the capacity).
            fn item<'py>(&self, py: Python<'py>, slot: usize) -> Option<Bound<'py, PyAny>> {
                self.core
                    .store()
                    .item(slot)
                    .and_then(|i| self.core.object(py, i))
            }

            /// Stored relevance of the object in slot ``from_slot`` to the one in ``to_slot``;
            /// ``None`` unless both are occupied.
            fn relevance(&self, from_slot: usize, to_slot: usize) -> Option<f32> {
                self.core.store().relevance(from_slot, to_slot)
            }

            /// The len×len float32 relevance matrix over :meth:`occupied_slots` (row = from).
            fn relevance_matrix<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
                self.core.relevance_matrix(py)
            }
        }
    };
}

/// VIPeR's multi-stage memory bank: sensory FIFO → working memory (reservoir) → long-term
/// memory mixed at environment switches (``viper_memory::MultiStageBank``).
///
/// Slots ``[0, sensory)`` are the sensory FIFO, then ``working`` working-memory slots, then
/// ``long_term`` long-term slots; defaults are the paper's 500 / 400 / 100 and ω = 0.5.
/// ``reservoir_count`` is ``"seen_in_environment"`` (the paper) or ``"offered_to_working"``
/// (textbook reservoir sampling). ``seed`` seeds the generator of every random choice
/// (reservoir, long-term mixing, sampling). Raises ``ValueError`` for a sensory size of 0, ω
/// outside [0, 1] or more than 16 384 slots in all.
#[pyclass(module = "viper_rs", name = "MultiStageBank")]
struct PyMultiStageBank {
    core: Core<viper_memory::MultiStageBank<Item>>,
}

replay_memory_methods!(PyMultiStageBank, {
    #[new]
    #[pyo3(signature = (sensory = 500, working = 400, long_term = 100, omega = 0.5, reservoir_count = "seen_in_environment", seed = 0))]
    fn new(
        sensory: i64,
        working: i64,
        long_term: i64,
        omega: f64,
        reservoir_count: &str,
        seed: u64,
    ) -> PyResult<Self> {
        let reservoir_count = match reservoir_count {
            "seen_in_environment" => ReservoirCount::SeenInEnvironment,
            "offered_to_working" => ReservoirCount::OfferedToWorking,
            other => {
                return Err(PyValueError::new_err(format!(
                    "reservoir_count must be 'seen_in_environment' or 'offered_to_working', \
                     got {other:?}"
                )))
            }
        };
        let config = MultiStageConfig {
            sensory: size("sensory", sensory)?,
            working: size("working", working)?,
            long_term: size("long_term", long_term)?,
            omega,
            reservoir_count,
        };
        let total = config
            .sensory
            .checked_add(config.working)
            .and_then(|s| s.checked_add(config.long_term));
        if total.is_none_or(|t| t > MAX_SLOTS) {
            return Err(PyValueError::new_err(format!(
                "sensory + working + long_term must be at most {MAX_SLOTS} slots"
            )));
        }
        let bank = viper_memory::MultiStageBank::new(config).map_err(value_error)?;
        Ok(PyMultiStageBank {
            core: Core::new(bank, seed),
        })
    }

    /// The official code's sizes: 400 / 400 / 200, ω = 0.5.
    #[staticmethod]
    #[pyo3(signature = (seed = 0))]
    fn official_code(seed: u64) -> PyResult<Self> {
        let bank = viper_memory::MultiStageBank::new(MultiStageConfig::official_code())
            .map_err(value_error)?;
        Ok(PyMultiStageBank {
            core: Core::new(bank, seed),
        })
    }

    /// l_sn, the sensory FIFO size.
    #[getter]
    fn sensory(&self) -> usize {
        self.core.memory.config().sensory
    }

    /// l_wk, the working memory size.
    #[getter]
    fn working(&self) -> usize {
        self.core.memory.config().working
    }

    /// l_lt, the long-term memory size.
    #[getter]
    fn long_term(&self) -> usize {
        self.core.memory.config().long_term
    }

    /// ω, the fraction of long-term slots replaced at each switch once it is full.
    #[getter]
    fn omega(&self) -> f64 {
        self.core.memory.config().omega
    }

    /// What the reservoir probability counts: ``"seen_in_environment"`` or
    /// ``"offered_to_working"``.
    #[getter]
    fn reservoir_count(&self) -> &'static str {
        match self.core.memory.config().reservoir_count {
            ReservoirCount::SeenInEnvironment => "seen_in_environment",
            ReservoirCount::OfferedToWorking => "offered_to_working",
        }
    }

    /// ⌊ω·l_lt⌋: long-term slots replaced at each switch once it is full.
    #[getter]
    fn replaced_per_switch(&self) -> usize {
        self.core.memory.config().replaced_per_switch()
    }

    /// Frames written in the current environment.
    #[getter]
    fn seen_in_environment(&self) -> u64 {
        self.core.memory.seen_in_environment()
    }

    /// The stage of ``slot`` (``"sensory"``, ``"working"``, ``"long_term"``), or ``None``
    /// past the capacity.
    fn stage_of(&self, slot: usize) -> Option<&'static str> {
        self.core.memory.stage_of(slot).map(stage_name)
    }

    /// Occupied slots of one stage; sensory oldest first, the others in slot order.
    fn stage_slots(&self, stage: &str) -> PyResult<Vec<usize>> {
        Ok(self.core.memory.stage_slots(parse_stage(stage)?))
    }

    /// The objects of one stage, in :meth:`stage_slots` order.
    fn stage_items<'py>(&self, py: Python<'py>, stage: &str) -> PyResult<Vec<Bound<'py, PyAny>>> {
        let slots = self.core.memory.stage_slots(parse_stage(stage)?);
        Ok(self.core.objects_of(py, &slots))
    }

    fn __repr__(&self) -> String {
        let c = self.core.memory.config();
        format!(
            "MultiStageBank(sensory={}, working={}, long_term={}, omega={}, len={})",
            c.sensory,
            c.working,
            c.long_term,
            c.omega,
            self.core.store().len()
        )
    }
});

/// AirLoop's memory: a FIFO of the last ``capacity`` frames of the current environment
/// (``viper_memory::NaiveQueue``), emptied by :meth:`begin_environment`.
///
/// ``seed`` seeds the generator :meth:`sample` draws from. Raises ``ValueError`` unless
/// 1 <= capacity <= 16 384.
#[pyclass(module = "viper_rs", name = "NaiveQueue")]
struct PyNaiveQueue {
    core: Core<viper_memory::NaiveQueue<Item>>,
}

replay_memory_methods!(PyNaiveQueue, {
    #[new]
    #[pyo3(signature = (capacity = 1000, seed = 0))]
    fn new(capacity: i64, seed: u64) -> PyResult<Self> {
        let capacity = size("capacity", capacity)?;
        if !(1..=MAX_SLOTS).contains(&capacity) {
            return Err(PyValueError::new_err(format!(
                "capacity must be in 1..={MAX_SLOTS}, got {capacity}"
            )));
        }
        let queue = viper_memory::NaiveQueue::new(NaiveQueueConfig { capacity });
        Ok(PyNaiveQueue {
            core: Core::new(queue, seed),
        })
    }

    /// The stored frames' slots, oldest first.
    fn slots_oldest_first(&self) -> Vec<usize> {
        self.core.memory.slots_oldest_first()
    }

    /// The stored objects, oldest first.
    fn items_oldest_first<'py>(&self, py: Python<'py>) -> Vec<Bound<'py, PyAny>> {
        self.core
            .objects_of(py, &self.core.memory.slots_oldest_first())
    }

    fn __repr__(&self) -> String {
        format!(
            "NaiveQueue(capacity={}, len={})",
            self.core.store().capacity(),
            self.core.store().len()
        )
    }
});

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyMultiStageBank>()?;
    m.add_class::<PyNaiveQueue>()?;
    m.add_class::<PyTupleBatch>()?;
    Ok(())
}
