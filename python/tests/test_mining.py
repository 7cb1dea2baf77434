"""viper_rs.AdaptiveMiner against a transcription of VIPeR's controller."""

import numpy as np
import pytest

import viper_rs


def at_rank(row, rank, hardest_first):
    """Index of the candidate at hardness ``rank`` (stable: ties keep the lower index)."""
    order = np.argsort(-row if hardest_first else row, kind="stable")
    return int(order[min(rank, len(row) - 1)])


class ReferenceController:
    """VIPeR's loss-difference controller (paper §IV) in plain Python."""

    def __init__(self, t_d=0.05, t_e=0.03):
        self.t_d, self.t_e = t_d, t_e
        self.i = self.j = 0
        self.previous = None
        self.shape = (1, 1)

    def select(self, sim_ap, sim_an):
        self.shape = (sim_ap.shape[1], sim_an.shape[1])
        self.clamp()
        pos = [at_rank(r, self.i, hardest_first=False) for r in sim_ap]
        neg = [at_rank(r, self.j, hardest_first=True) for r in sim_an]
        return pos, neg

    def clamp(self):
        self.i = min(self.i, self.shape[0] - 1)
        self.j = min(self.j, self.shape[1] - 1)

    def observe(self, losses):
        losses = np.asarray(losses, dtype=np.float32)
        if losses.size == 0:
            return
        loss = np.float32(losses.astype(np.float64).mean())
        if not np.isfinite(loss):
            return
        if self.previous is not None:
            delta = loss - self.previous
            if delta > np.float32(self.t_d):
                self.i += 1
                self.j += 1
            elif -delta > np.float32(self.t_e):
                self.i = max(self.i - 1, 0)
                self.j = max(self.j - 1, 0)
            self.clamp()
        self.previous = loss


def test_rank_zero_is_the_hardest():
    miner = viper_rs.AdaptiveMiner()
    sim_ap = np.array([[0.9], [0.8]], dtype=np.float32)
    sim_an = np.array([[0.1, 0.7, 0.3], [0.6, 0.2, 0.4]], dtype=np.float32)
    pos, neg = miner.select(sim_ap, sim_an)
    assert pos.dtype == np.int64 and neg.dtype == np.int64
    assert pos.tolist() == [0, 0] and neg.tolist() == [1, 0]
    assert miner.positive_rank == 0 and miner.negative_rank == 0
    assert miner.previous_loss is None


def test_controller_moves_ranks():
    miner = viper_rs.AdaptiveMiner(t_d=0.05, t_e=0.03)
    sim_ap = np.array([[0.9, 0.5, 0.7]])
    sim_an = np.array([[0.1, 0.7, 0.3, 0.5]])
    miner.select(sim_ap, sim_an)
    miner.observe([0.5])  # first step: only recorded
    assert (miner.positive_rank, miner.negative_rank) == (0, 0)
    assert miner.previous_loss == pytest.approx(0.5)
    miner.observe([0.6, 0.6])  # +0.1 > t_d: easier
    assert (miner.positive_rank, miner.negative_rank) == (1, 1)
    pos, neg = miner.select(sim_ap, sim_an)
    assert pos.tolist() == [2] and neg.tolist() == [3]  # 2nd lowest s_ap, 2nd highest s_an
    miner.observe([0.62])  # within the band: stay
    assert miner.negative_rank == 1
    miner.observe([0.5])  # -0.12 > t_e: harder
    assert miner.negative_rank == 0
    miner.observe([float("nan")])  # ignored
    miner.observe([])  # ignored
    assert miner.previous_loss == pytest.approx(0.5)
    for loss in (0.7, 0.9, 1.1, 1.3, 1.5, 1.7):  # ranks clamp at the last candidate
        miner.observe([loss])
    assert (miner.positive_rank, miner.negative_rank) == (2, 3)


def test_matches_reference_on_a_random_run():
    rng = np.random.default_rng(0)
    miner, reference = viper_rs.AdaptiveMiner.official_nordland(), ReferenceController(0.08, 0.03)
    assert (miner.t_d, miner.t_e) == (pytest.approx(0.08), pytest.approx(0.03))
    loss = 0.5
    for step in range(300):
        m, n = (1, 5) if step < 150 else (2, 10)
        sim_ap = rng.random((4, m)).astype(np.float32)
        sim_an = rng.random((4, n)).astype(np.float32)
        if step % 17 == 0:
            sim_an[:, 1] = sim_an[:, 0]  # ties
        pos, neg = miner.select(sim_ap, sim_an)
        ref_pos, ref_neg = reference.select(sim_ap, sim_an)
        assert pos.tolist() == ref_pos and neg.tolist() == ref_neg, step
        loss = max(0.0, loss + rng.normal(scale=0.06))
        losses = np.full(4, loss, dtype=np.float32) + rng.normal(scale=0.01, size=4)
        miner.observe(losses)
        reference.observe(losses)
        assert (miner.positive_rank, miner.negative_rank) == (reference.i, reference.j), step


def test_errors():
    miner = viper_rs.AdaptiveMiner()
    with pytest.raises(ValueError, match="anchors"):
        miner.select(np.zeros((2, 1)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="at least one positive and one negative"):
        miner.select(np.zeros((2, 0)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="2-D"):
        miner.select(np.zeros(2), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="1-D"):
        miner.observe(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="finite"):
        viper_rs.AdaptiveMiner(t_d=float("nan"))
    # no anchors is fine: nothing to choose
    pos, neg = miner.select(np.zeros((0, 1)), np.zeros((0, 3)))
    assert pos.shape == (0,) and neg.shape == (0,)
