"""Python bindings of viper-rs (the Rust implementation of VIPeR).

Everything here runs in Rust (the native module ``viper_rs._native``, built by maturin from
``crates/viper-py``):

- metrics on numpy matrices: :func:`r100p_per_query`, :func:`r100p_global`,
  :func:`recall_at_k`, and the continual-learning summaries (:class:`EvalMatrix`,
  :func:`continual_metrics`);
- replay memories holding Python objects: :class:`MultiStageBank` (VIPeR) and
  :class:`NaiveQueue` (AirLoop), with relevance from a callback or a precomputed matrix;
- VIPeR's :class:`AdaptiveMiner`.

Bad input raises ``ValueError`` / ``TypeError``; a failed draw from a memory raises
:class:`SampleError`.
"""

from ._native import (
    AdaptiveMiner,
    EvalMatrix,
    MultiStageBank,
    NaiveQueue,
    RecallAtK,
    SampleError,
    TupleBatch,
    continual_metrics,
    r100p_global,
    r100p_per_query,
    recall_at_k,
)

__all__ = [
    "AdaptiveMiner",
    "EvalMatrix",
    "MultiStageBank",
    "NaiveQueue",
    "RecallAtK",
    "SampleError",
    "TupleBatch",
    "continual_metrics",
    "r100p_global",
    "r100p_per_query",
    "recall_at_k",
]
