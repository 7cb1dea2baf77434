"""viper_rs replay memories: capacity, stage properties, relevance bookkeeping, sampling."""

import numpy as np
import pytest

import viper_rs


def frame_relevance(a, b):
    """Nordland-like relevance between (environment, frame) items: 1 / (|Δframe| + 1)."""
    return 1.0 / (abs(a[1] - b[1]) + 1.0)


def stream(bank, env, frames, batch=8, relevance=frame_relevance):
    for start in range(0, frames, batch):
        bank.insert_batch([(env, p) for p in range(start, min(start + batch, frames))], relevance)


def test_multistage_defaults_and_capacity():
    bank = viper_rs.MultiStageBank()
    assert (bank.sensory, bank.working, bank.long_term, bank.omega) == (500, 400, 100, 0.5)
    assert bank.capacity == 1000 and len(bank) == 0
    assert bank.reservoir_count == "seen_in_environment"
    assert bank.replaced_per_switch == 50
    official = viper_rs.MultiStageBank.official_code()
    assert (official.sensory, official.working, official.long_term) == (400, 400, 200)
    assert bank.stage_of(0) == "sensory" and bank.stage_of(500) == "working"
    assert bank.stage_of(999) == "long_term" and bank.stage_of(1000) is None


def test_multistage_stages_over_environments():
    bank = viper_rs.MultiStageBank(sensory=10, working=6, long_term=4, omega=0.5, seed=1)
    bank.begin_environment()
    for written in range(1, 41):
        bank.insert_batch([(0, written - 1)], frame_relevance)
        assert len(bank) <= bank.capacity
        assert len(bank) == min(written, 10) + min(max(written - 10, 0), 6)
        assert bank.seen_in_environment == written
    # sensory is a FIFO of the last 10 frames, oldest first
    assert bank.stage_items("sensory") == [(0, p) for p in range(30, 40)]
    working = bank.stage_items("working")
    assert len(working) == 6 and all(p < 30 for _, p in working)
    assert len(set(working)) == 6
    assert bank.stage_items("long_term") == []
    # first switch: long-term filled with distinct working frames; sensory and working cleared
    bank.begin_environment()
    long_term = bank.stage_items("long_term")
    assert len(long_term) == 4 and set(long_term) <= set(working)
    assert bank.stage_items("sensory") == [] and bank.stage_items("working") == []
    assert len(bank) == 4 and bank.seen_in_environment == 0
    # second environment, then the switch replaces ⌊ω·l_lt⌋ = 2 long-term frames
    stream(bank, 1, 40)
    bank.begin_environment()
    envs = [env for env, _ in bank.stage_items("long_term")]
    assert sorted(envs) == [0, 0, 1, 1]
    # an environment shorter than the sensory FIFO leaves nothing behind
    stream(bank, 2, 5)
    bank.begin_environment()
    assert sorted(env for env, _ in bank.stage_items("long_term")) == [0, 0, 1, 1]


def test_stage_slots_partition_the_occupied_slots():
    bank = viper_rs.MultiStageBank(sensory=5, working=4, long_term=3, seed=2)
    stream(bank, 0, 30, batch=3)
    bank.begin_environment()
    stream(bank, 1, 7, batch=2)
    slots = sorted(s for st in ("sensory", "working", "long_term") for s in bank.stage_slots(st))
    assert slots == bank.occupied_slots()
    for stage in ("sensory", "working", "long_term"):
        assert all(bank.stage_of(s) == stage for s in bank.stage_slots(stage))
        assert bank.stage_items(stage) == [bank.item(s) for s in bank.stage_slots(stage)]
    assert bank.items() == [bank.item(s) for s in bank.occupied_slots()]


def test_relevance_is_stored_for_every_pair():
    # asymmetric relevance: both directions are kept
    def rel(a, b):
        return float(a[1] * 10 + b[1])

    bank = viper_rs.MultiStageBank(sensory=4, working=3, long_term=2, seed=3)
    stream(bank, 0, 20, batch=3, relevance=rel)
    bank.begin_environment()
    stream(bank, 1, 5, batch=2, relevance=rel)
    items = bank.items()
    expected = np.array([[rel(a, b) for b in items] for a in items], dtype=np.float32)
    assert np.array_equal(bank.relevance_matrix(), expected)
    s = bank.occupied_slots()
    assert bank.relevance(s[0], s[1]) == rel(bank.item(s[0]), bank.item(s[1]))
    free = next(k for k in range(bank.capacity) if k not in s)
    assert bank.relevance(s[0], free) is None


def test_precomputed_matrix_equals_callback():
    n = 60
    gt = np.fromfunction(lambda i, j: 1.0 / (np.abs(i - j) + 1.0), (n, n)).astype(np.float32)
    a = viper_rs.MultiStageBank(sensory=8, working=6, long_term=4, seed=11)
    b = viper_rs.MultiStageBank(sensory=8, working=6, long_term=4, seed=11)
    for env in range(2):
        a.begin_environment()
        b.begin_environment()
        for start in range(0, n, 6):
            frames = list(range(start, start + 6))
            a.insert_batch(frames, gt)
            b.insert_batch(frames, lambda x, y: float(gt[x, y]))
    for stage in ("sensory", "working", "long_term"):
        assert a.stage_items(stage) == b.stage_items(stage)
    assert np.array_equal(a.relevance_matrix(), b.relevance_matrix())
    # float64 matrices are accepted too (rounded to float32)
    c = viper_rs.NaiveQueue(capacity=5)
    c.insert_batch(np.arange(3), gt.astype(np.float64))
    assert np.array_equal(c.relevance_matrix(), gt[:3, :3])


def test_same_seed_same_state_different_seed_differs():
    def run(seed):
        bank = viper_rs.MultiStageBank(sensory=3, working=5, long_term=4, seed=seed)
        stream(bank, 0, 200, batch=4)
        return bank.stage_items("working")

    assert run(5) == run(5)
    assert any(run(5) != run(s) for s in range(6, 10))


def test_reservoir_keeps_offered_frames_uniformly():
    # textbook reservoir (offered_to_working): each of the K offered frames survives with
    # probability l_wk / K
    working, frames, runs = 4, 41, 400
    counts = np.zeros(frames)
    for seed in range(runs):
        bank = viper_rs.MultiStageBank(
            sensory=1, working=working, long_term=0, reservoir_count="offered_to_working", seed=seed
        )
        stream(bank, 0, frames, batch=frames, relevance=lambda a, b: 0.0)
        for _, p in bank.stage_items("working"):
            counts[p] += 1
    offered = frames - 1  # the last frame is still in the sensory FIFO
    assert counts.sum() == runs * working and counts[frames - 1] == 0
    freq = counts[:offered] / runs
    p = working / offered
    assert np.all(np.abs(freq - p) < 5 * np.sqrt(p * (1 - p) / runs))
    # first and second halves of the stream are equally likely to be kept
    assert abs(freq[: offered // 2].mean() - freq[offered // 2 :].mean()) < 0.03


def test_failing_callback_leaves_the_memory_unchanged():
    bank = viper_rs.MultiStageBank(sensory=4, working=3, long_term=2, seed=4)
    stream(bank, 0, 12, batch=3)
    before = (bank.items(), bank.relevance_matrix(), bank.seen_in_environment)
    calls = []

    def flaky(a, b):
        calls.append((a, b))
        if len(calls) > 5:
            raise KeyError("no pose for this frame")
        return 1.0

    with pytest.raises(KeyError, match="no pose"):
        bank.insert_batch([(0, 100), (0, 101)], flaky)
    assert bank.items() == before[0]
    assert np.array_equal(bank.relevance_matrix(), before[1], equal_nan=True)
    assert bank.seen_in_environment == before[2]
    with pytest.raises(TypeError):
        bank.insert_batch([(0, 200)], lambda a, b: "close")
    assert bank.items() == before[0]
    # the memory still works, and continues like an untouched twin
    twin = viper_rs.MultiStageBank(sensory=4, working=3, long_term=2, seed=4)
    stream(twin, 0, 12, batch=3)
    bank.insert_batch([(0, 12)], frame_relevance)
    twin.insert_batch([(0, 12)], frame_relevance)
    assert bank.items() == twin.items()


def test_matrix_mode_errors():
    gt = np.eye(4, dtype=np.float32)
    bank = viper_rs.MultiStageBank(sensory=2, working=2, long_term=2)
    with pytest.raises(ValueError, match="integers in 0..4"):
        bank.insert_batch([0, 4], gt)
    with pytest.raises(ValueError, match="integers in 0..4"):
        bank.insert_batch(["a"], gt)
    with pytest.raises(ValueError, match="integers in 0..4"):
        bank.insert_batch([-1], gt)
    with pytest.raises(ValueError, match="square"):
        bank.insert_batch([0], np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match="float32 or float64"):
        bank.insert_batch([0], np.eye(2, dtype=np.int64))
    bank.insert_batch(["x"], lambda a, b: 1.0)
    with pytest.raises(ValueError, match="not an index"):
        bank.insert_batch([1], gt)
    with pytest.raises(TypeError, match="callable"):
        bank.insert_batch([1], 0.5)
    assert bank.items() == ["x"]


def test_config_errors():
    for kwargs, message in [
        ({"sensory": 0}, "sensory size"),
        ({"omega": 1.5}, "omega"),
        ({"omega": float("nan")}, "omega"),
        ({"working": -1}, "non-negative"),
        ({"sensory": 10_000, "working": 10_000}, "at most 16384"),
        ({"reservoir_count": "all"}, "reservoir_count"),
    ]:
        with pytest.raises(ValueError, match=message):
            viper_rs.MultiStageBank(**kwargs)
    with pytest.raises(ValueError, match="stage"):
        viper_rs.MultiStageBank().stage_slots("short_term")
    for capacity in (0, -3, 20_000):
        with pytest.raises(ValueError):
            viper_rs.NaiveQueue(capacity=capacity)


def test_naive_queue_is_a_fifo_of_the_environment():
    q = viper_rs.NaiveQueue(capacity=5)
    assert q.capacity == 5 and len(q) == 0
    q.begin_environment()
    q.insert_batch(list("abc"), lambda a, b: 1.0)
    assert q.items_oldest_first() == ["a", "b", "c"]
    q.insert_batch(list("defg"), lambda a, b: 1.0)
    assert len(q) == 5
    assert q.items_oldest_first() == list("cdefg")
    assert [q.item(s) for s in q.slots_oldest_first()] == list("cdefg")
    q.begin_environment()
    assert len(q) == 0 and q.items() == []


def test_sampling_respects_the_cuts():
    bank = viper_rs.MultiStageBank(sensory=30, working=20, long_term=10, seed=9)
    stream(bank, 0, 80)
    cut = 1 / 5.5  # Nordland's training cuts: positive |Δ| <= 4, negative |Δ| >= 5
    for _ in range(20):
        t = bank.sample(cut, cut, anchors=4, positives=2, negatives=5)
        assert t.anchors.shape == (4,) and t.positives.shape == (4, 2)
        assert t.negatives.shape == (4, 5) and t.tries >= 1
        assert len(t.slots) == len(t.items) == 4 + 8 + 20
        assert t.items == [bank.item(s) for s in t.slots]
        for a, pos, neg in zip(t.anchors, t.positives, t.negatives):
            anchor = bank.item(int(a))
            assert all(abs(bank.item(int(p))[1] - anchor[1]) <= 4 for p in pos)
            assert all(abs(bank.item(int(n))[1] - anchor[1]) >= 5 for n in neg)
            assert all(bank.relevance(int(a), int(p)) >= cut for p in pos)


def test_sampling_errors():
    with pytest.raises(viper_rs.SampleError, match="empty"):
        viper_rs.NaiveQueue(capacity=3).sample(0.5, 0.5)
    q = viper_rs.NaiveQueue(capacity=3)
    q.insert_batch([0, 1, 2], lambda a, b: 1.0)  # everything positive, nothing negative
    with pytest.raises(viper_rs.SampleError, match="no valid tuple in 10 tries"):
        q.sample(0.5, 0.5)
    assert issubclass(viper_rs.SampleError, RuntimeError)
    with pytest.raises(ValueError, match="non-negative"):
        q.sample(0.5, 0.5, anchors=-1)
    with pytest.raises(ValueError, match="at most"):
        q.sample(0.5, 0.5, anchors=1 << 40, negatives=1 << 30)
