"""Type stubs of the native module ``viper_rs._native`` (crates/viper-py)."""

from typing import Any, Callable, Iterable, Literal, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

_FloatMatrix = npt.NDArray[Union[np.float32, np.float64]]
_Relevance = Union[npt.NDArray[np.bool_], npt.NDArray[np.float32], npt.NDArray[np.float64]]
_Stage = Literal["sensory", "working", "long_term"]

class SampleError(RuntimeError):
    """No tuples could be drawn from a replay memory (empty, or every try failed)."""

def r100p_per_query(
    similarity: _FloatMatrix, relevance: _Relevance, threshold: Optional[float] = None
) -> float:
    """Per-query recall at 100 % precision (AirLoop/VIPeR definition).

    ``similarity``: N×N float32/float64; ``relevance``: N×N bool mask, or float ground truth
    with ``threshold`` (relevant where ``relevance > threshold``). The diagonal is ignored; the
    query stays in its ranking as an irrelevant frame with similarity 0. Runs without the GIL.
    Raises ``ValueError`` for bad shapes, dtypes or non-finite values.
    """

def r100p_global(
    similarity: _FloatMatrix, relevance: _Relevance, threshold: Optional[float] = None
) -> float:
    """Global-sweep recall at 100 % precision: one threshold over all off-diagonal pairs."""

def recall_at_k(
    similarity: _FloatMatrix,
    relevance: _Relevance,
    ks: Sequence[int] = (1, 5, 10),
    threshold: Optional[float] = None,
) -> RecallAtK:
    """Recall@k over the queries that have a relevant frame (cut-offs ``ks``, each >= 1)."""

class RecallAtK:
    """Result of :func:`recall_at_k`: ``recall[i]`` is recall@``ks[i]``."""

    @property
    def ks(self) -> list[int]:
        """The cut-offs, in the order requested."""
    @property
    def recall(self) -> list[float]:
        """Recall at each cut-off, in [0, 1]."""
    @property
    def evaluated_queries(self) -> int:
        """Queries with at least one relevant frame (the denominator)."""
    def get(self, k: int) -> Optional[float]:
        """Recall at ``k``, or ``None`` if it was not requested."""
    def as_dict(self) -> dict[int, float]:
        """``{k: recall@k}`` in the order requested."""
    def __getitem__(self, k: int) -> float: ...

class EvalMatrix:
    """Evaluation matrix ``P[i][j]`` (score on env ``j`` after training env ``i``) and its
    AP / BWT / FWT summaries (Díaz-Rodríguez; GEM variants ``gem_*``)."""

    def __init__(
        self, matrix: npt.ArrayLike, baseline: Optional[npt.ArrayLike] = None
    ) -> None: ...
    @property
    def num_envs(self) -> int:
        """T, the number of environments."""
    @property
    def matrix(self) -> npt.NDArray[np.float64]:
        """The T×T matrix."""
    @property
    def baseline(self) -> Optional[list[float]]:
        """The before-training row, if given."""
    def get(self, i: int, j: int) -> float:
        """``P[i][j]`` (``IndexError`` outside the matrix)."""
    def ap(self) -> float:
        """Mean of ``P[i][j]`` over ``i >= j``."""
    def bwt(self) -> Optional[float]:
        """Mean over ``i > j`` of ``P[i][j] - P[j][j]``; ``None`` when T = 1."""
    def fwt(self) -> Optional[float]:
        """Mean of ``P[i][j]`` over ``i < j``; ``None`` when T = 1."""
    def gem_acc(self) -> float:
        """Mean of the last row."""
    def gem_bwt(self) -> Optional[float]:
        """Mean over ``j < T-1`` of ``P[T-1][j] - P[j][j]``; ``None`` when T = 1."""
    def gem_fwt(self) -> Optional[float]:
        """Mean over ``j >= 1`` of ``P[j-1][j] - baseline[j]``; ``None`` without baseline or T = 1."""
    def summary(self) -> dict[str, Optional[float]]:
        """``{"ap", "bwt", "fwt", "gem_acc", "gem_bwt", "gem_fwt"}``."""

def continual_metrics(
    matrix: npt.ArrayLike, baseline: Optional[npt.ArrayLike] = None
) -> dict[str, Optional[float]]:
    """All summaries of an evaluation matrix, as :meth:`EvalMatrix.summary`."""

_RelevanceSource = Union[
    Callable[[Any, Any], float], npt.NDArray[np.float32], npt.NDArray[np.float64]
]

class TupleBatch:
    """Tuples drawn by ``sample``: slots and the objects they hold."""

    @property
    def anchors(self) -> npt.NDArray[np.int64]:
        """Anchor slots, shape (A,)."""
    @property
    def positives(self) -> npt.NDArray[np.int64]:
        """Positive slots, shape (A, m)."""
    @property
    def negatives(self) -> npt.NDArray[np.int64]:
        """Negative slots, shape (A, n)."""
    @property
    def slots(self) -> list[int]:
        """All slots: anchors, then positives, then negatives."""
    @property
    def items(self) -> list[Any]:
        """The objects of ``slots``, same order."""
    @property
    def tries(self) -> int:
        """Tries it took (1 = first)."""

class _ReplayMemory:
    """Methods shared by :class:`MultiStageBank` and :class:`NaiveQueue` (stub only)."""

    def begin_environment(self) -> None:
        """Starts a new environment (also before the first one)."""
    def insert_batch(self, items: Iterable[Any], relevance: _RelevanceSource) -> None:
        """Writes a batch in stream order; relevance from ``relevance(a, b)`` or ``R[a, b]``
        (items then integer indices). A raising callback leaves the memory unchanged."""
    def sample(
        self,
        pos: float,
        neg: float,
        *,
        anchors: int = 4,
        positives: int = 1,
        negatives: int = 1,
        max_tries: int = 10,
        require_distinct_candidates: bool = True,
    ) -> TupleBatch:
        """Draws tuples: positives have relevance ``>= pos``, negatives ``<= neg``."""
    def __len__(self) -> int: ...
    @property
    def capacity(self) -> int:
        """Total number of slots."""
    def occupied_slots(self) -> list[int]:
        """Occupied slots, increasing."""
    def items(self) -> list[Any]:
        """Stored objects in ``occupied_slots`` order."""
    def item(self, slot: int) -> Optional[Any]:
        """The object in ``slot``, if any."""
    def relevance(self, from_slot: int, to_slot: int) -> Optional[float]:
        """Stored relevance between two occupied slots."""
    def relevance_matrix(self) -> npt.NDArray[np.float32]:
        """len×len relevance over ``occupied_slots``."""

class MultiStageBank(_ReplayMemory):
    """VIPeR's multi-stage memory: sensory FIFO → working reservoir → long-term memory."""

    def __init__(
        self,
        sensory: int = 500,
        working: int = 400,
        long_term: int = 100,
        omega: float = 0.5,
        reservoir_count: Literal["seen_in_environment", "offered_to_working"] = "seen_in_environment",
        seed: int = 0,
    ) -> None: ...
    @staticmethod
    def official_code(seed: int = 0) -> MultiStageBank:
        """The official code's 400 / 400 / 200, ω = 0.5."""
    @property
    def sensory(self) -> int:
        """l_sn."""
    @property
    def working(self) -> int:
        """l_wk."""
    @property
    def long_term(self) -> int:
        """l_lt."""
    @property
    def omega(self) -> float:
        """ω."""
    @property
    def reservoir_count(self) -> str:
        """``"seen_in_environment"`` or ``"offered_to_working"``."""
    @property
    def replaced_per_switch(self) -> int:
        """⌊ω·l_lt⌋."""
    @property
    def seen_in_environment(self) -> int:
        """Frames written in the current environment."""
    def stage_of(self, slot: int) -> Optional[_Stage]:
        """Stage of a slot, ``None`` past the capacity."""
    def stage_slots(self, stage: _Stage) -> list[int]:
        """Occupied slots of a stage (sensory oldest first)."""
    def stage_items(self, stage: _Stage) -> list[Any]:
        """Objects of a stage, in ``stage_slots`` order."""

class NaiveQueue(_ReplayMemory):
    """AirLoop's FIFO of the current environment (emptied by ``begin_environment``)."""

    def __init__(self, capacity: int = 1000, seed: int = 0) -> None: ...
    def slots_oldest_first(self) -> list[int]:
        """Stored slots, oldest first."""
    def items_oldest_first(self) -> list[Any]:
        """Stored objects, oldest first."""

class AdaptiveMiner:
    """VIPeR's adaptive miner: loss-difference controller over shared hardness ranks."""

    def __init__(self, t_d: float = 0.05, t_e: float = 0.03) -> None: ...
    @staticmethod
    def official_nordland() -> AdaptiveMiner:
        """``t_d = 0.08``, ``t_e = 0.03``."""
    def select(
        self, sim_ap: npt.ArrayLike, sim_an: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """(positive, negative) candidate index per anchor at the current ranks."""
    def observe(self, triplet_losses: npt.ArrayLike) -> None:
        """Feeds back the chosen triplets' losses (non-finite or empty ignored)."""
    @property
    def positive_rank(self) -> int:
        """Shared positive rank (0 = hardest)."""
    @property
    def negative_rank(self) -> int:
        """Shared negative rank (0 = hardest)."""
    @property
    def previous_loss(self) -> Optional[float]:
        """Last observed batch-mean loss."""
    @property
    def t_d(self) -> float:
        """T_d."""
    @property
    def t_e(self) -> float:
        """T_e."""
