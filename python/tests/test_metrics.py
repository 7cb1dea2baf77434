"""viper_rs metrics against plain numpy references."""

import numpy as np
import pytest

import viper_rs


def airloop_r100p(sim, gt, threshold):
    """AirLoop's recall at 100 % precision (utils/evaluation.py), transcribed with numpy.

    The diagonals of the similarity and ground-truth matrices are set to 0 first; then, per
    query, all N frames (self included) are ranked by similarity, the leading run of relevant
    frames is measured with a cumulative product, and r_i = k_i / max(n_i, 1e-6).
    """
    sim = np.array(sim, dtype=np.float64)
    gt = np.array(gt, dtype=np.float64)
    np.fill_diagonal(sim, 0.0)
    np.fill_diagonal(gt, 0.0)
    relevant = gt > threshold
    recalls = []
    for i in range(sim.shape[0]):
        order = np.argsort(-sim[i], kind="stable")
        ranked = relevant[i, order].astype(np.float64)
        k = np.cumprod(ranked).sum()
        n = ranked.sum()
        recalls.append(k / max(n, 1e-6))
    return float(np.mean(recalls))


def global_r100p(sim, relevant):
    """Sort all off-diagonal pairs by similarity and sweep the threshold down."""
    n = sim.shape[0]
    off = ~np.eye(n, dtype=bool)
    s, r = sim[off], relevant[off]
    total = r.sum()
    if total == 0:
        return 0.0
    order = np.argsort(-s, kind="stable")
    recalled = 0
    for k in order:
        if not r[k]:
            break
        recalled += 1
    return recalled / total


def reference_recall(sim, relevant, ks):
    """Recall@k by ranking each query's database (all other frames)."""
    n = sim.shape[0]
    hits = {k: 0 for k in ks}
    evaluated = 0
    for q in range(n):
        others = np.array([j for j in range(n) if j != q])
        rel = relevant[q, others]
        if not rel.any():
            continue
        evaluated += 1
        ranked = rel[np.argsort(-sim[q, others], kind="stable")]
        first = int(np.argmax(ranked))  # rank of the best relevant frame, 0-based
        for k in ks:
            hits[k] += first < k
    return evaluated, {k: (hits[k] / evaluated if evaluated else 0.0) for k in ks}


def random_problem(n, seed, dtype=np.float32):
    """Cosine-like similarities (continuous: no ties) and a Nordland-like ground truth."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 8))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    sim = (x @ x.T + rng.normal(scale=0.05, size=(n, n))).astype(dtype)
    offsets = np.arange(n)[:, None] - np.arange(n)[None, :]
    gt = 1.0 / (np.abs(offsets) + 1.0)
    # some extra random relevant pairs so not every row is a neat band
    gt[rng.random((n, n)) < 0.02] = 1.0
    return sim, gt


@pytest.mark.parametrize("n", [1, 2, 3, 17, 64, 65, 200])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_r100p_per_query_matches_airloop(n, dtype):
    sim, gt = random_problem(n, seed=n, dtype=dtype)
    threshold = 1 / 3.5  # Nordland's test criterion: |Δframe| <= 2
    expected = airloop_r100p(sim, gt, threshold)
    got_float = viper_rs.r100p_per_query(sim, gt, threshold=threshold)
    got_mask = viper_rs.r100p_per_query(sim, gt > threshold)
    assert got_float == pytest.approx(expected, abs=1e-12)
    assert got_mask == got_float


def test_r100p_per_query_self_entry_and_ties():
    # The Rust crate's hand-computed example: ties with the best irrelevant frame are misses.
    sim = np.array(
        [[9.0, 0.8, 0.5, 0.5], [0.8, 9.0, 0.1, 0.1], [0.5, 0.1, 9.0, 0.5], [0.5, 0.1, 0.5, 9.0]]
    )
    rel = np.array(
        [
            [True, True, True, False],
            [True, True, False, False],
            [True, False, True, False],
            [False, False, False, True],
        ]
    )
    assert viper_rs.r100p_per_query(sim, rel) == 0.375
    # relevant frames at or below 0 never lead: the query itself ranks first at similarity 0
    sim = np.array([[1.0, -0.2, -0.5], [-0.2, 1.0, 0.0], [-0.5, 0.0, 1.0]])
    rel = np.array([[1, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=bool)
    assert viper_rs.r100p_per_query(sim, rel) == 0.0
    assert airloop_r100p(sim, rel.astype(float), 0.5) == 0.0


@pytest.mark.parametrize("n", [2, 5, 40, 130])
def test_r100p_global_matches_sorted_sweep(n):
    sim, gt = random_problem(n, seed=100 + n, dtype=np.float64)
    relevant = gt > 1 / 3.5
    assert viper_rs.r100p_global(sim, relevant) == pytest.approx(
        global_r100p(sim, relevant), abs=1e-12
    )


def test_r100p_global_edge_cases():
    sim = np.array([[0.0, -0.3], [-0.3, 0.0]], dtype=np.float32)
    assert viper_rs.r100p_global(sim, np.array([[0, 1], [1, 0]], dtype=bool)) == 1.0
    assert viper_rs.r100p_global(sim, np.eye(2, dtype=bool)) == 0.0


@pytest.mark.parametrize("n", [3, 30, 100])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_recall_at_k_matches_ranking(n, dtype):
    sim, gt = random_problem(n, seed=200 + n, dtype=dtype)
    relevant = gt > 0.4
    relevant[0] = False  # a query without any relevant frame is excluded
    ks = [1, 2, 5, 10, 50]
    got = viper_rs.recall_at_k(sim, relevant, ks)
    evaluated, expected = reference_recall(sim.astype(np.float64), relevant, ks)
    assert got.ks == ks
    assert got.evaluated_queries == evaluated
    for k in ks:
        assert got[k] == pytest.approx(expected[k], abs=1e-12)
        assert got.get(k) == got[k]
    assert got.get(3) is None
    assert list(got.as_dict()) == ks
    with pytest.raises(KeyError):
        got[3]
    default = viper_rs.recall_at_k(sim, gt, threshold=0.4)
    assert default.ks == [1, 5, 10]


def test_recall_at_k_no_relevant_frame():
    got = viper_rs.recall_at_k(np.eye(3), np.eye(3, dtype=bool))
    assert got.evaluated_queries == 0
    assert got.recall == [0.0, 0.0, 0.0]


def test_layouts_give_the_same_result():
    sim, gt = random_problem(50, seed=7, dtype=np.float64)
    threshold = 1 / 3.5
    expected = viper_rs.r100p_per_query(sim, gt, threshold=threshold)
    # Fortran order, a transposed view, a strided slice, plain lists: all copied to C order
    fortran = np.asfortranarray(sim)
    assert viper_rs.r100p_per_query(fortran, gt, threshold=threshold) == expected
    assert viper_rs.r100p_per_query(sim.T.copy().T, gt.T.copy().T, threshold=threshold) == expected
    wide = np.zeros((50, 100))
    wide[:, ::2] = sim
    assert viper_rs.r100p_per_query(wide[:, ::2], gt, threshold=threshold) == expected
    assert viper_rs.r100p_per_query(sim.tolist(), gt.tolist(), threshold=threshold) == expected
    # a read-only buffer is fine (nothing is written)
    frozen = sim.copy()
    frozen.flags.writeable = False
    assert viper_rs.r100p_per_query(frozen, gt, threshold=threshold) == expected
    # float32 ground truth is compared in float64, as `viper metrics`
    gt32 = gt.astype(np.float32)
    assert viper_rs.r100p_per_query(sim, gt32, threshold=threshold) == airloop_r100p(
        sim, gt32.astype(np.float64), threshold
    )


def test_inputs_are_not_modified():
    sim, gt = random_problem(20, seed=3)
    sim_before, gt_before = sim.copy(), gt.copy()
    viper_rs.r100p_per_query(sim, gt, threshold=0.3)
    viper_rs.r100p_global(sim, gt, threshold=0.3)
    viper_rs.recall_at_k(sim, gt, threshold=0.3)
    assert np.array_equal(sim, sim_before) and np.array_equal(gt, gt_before)


@pytest.mark.parametrize(
    "fn", [viper_rs.r100p_per_query, viper_rs.r100p_global, viper_rs.recall_at_k]
)
def test_retrieval_errors(fn):
    sim = np.eye(3, dtype=np.float32)
    mask = np.eye(3, dtype=bool)
    cases = [
        ((np.zeros((3, 4), np.float32), mask), {}, "square"),
        ((np.zeros(9, np.float32), mask), {}, "2-D"),
        ((np.zeros((3, 3, 1), np.float32), mask), {}, "2-D"),
        ((np.zeros((0, 0), np.float32), np.zeros((0, 0), bool)), {}, "empty"),
        ((np.eye(4, dtype=np.float32), mask), {}, "4×4 but relevance is 3×3"),
        ((np.eye(3, dtype=np.int64), mask), {}, "float32 or float64"),
        ((np.eye(3, dtype=np.float16), mask), {}, "float32 or float64"),
        ((sim, np.eye(3, dtype=np.int32)), {}, "bool, float32 or float64"),
        ((sim, np.eye(3)), {}, "pass threshold"),
        ((sim, mask), {"threshold": 0.5}, "boolean mask"),
        ((sim, np.eye(3)), {"threshold": float("nan")}, "threshold must be a finite"),
        ((sim, np.eye(3)), {"threshold": float("inf")}, "threshold must be a finite"),
    ]
    for args, kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            fn(*args, **kwargs)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_rejected(bad):
    sim = np.eye(4, dtype=np.float32)
    sim[2, 1] = bad
    with pytest.raises(ValueError, match=r"similarity\[2, 1\] is not finite"):
        viper_rs.r100p_per_query(sim, np.eye(4, dtype=bool))
    gt = np.eye(4)
    gt[3, 0] = bad
    with pytest.raises(ValueError, match=r"relevance\[3, 0\] is not finite"):
        viper_rs.r100p_global(np.eye(4), gt, threshold=0.5)


def test_invalid_bool_bytes_are_rejected():
    raw = np.zeros((3, 3), dtype=np.uint8)
    raw[1, 2] = 2
    with pytest.raises(ValueError, match=r"relevance\[1, 2\] is not a valid boolean"):
        viper_rs.r100p_per_query(np.eye(3), raw.view(np.bool_))


def test_wrong_types():
    with pytest.raises((TypeError, ValueError)):
        viper_rs.r100p_per_query("not a matrix", np.eye(2, dtype=bool))
    with pytest.raises(ValueError, match="at least 1"):
        viper_rs.recall_at_k(np.eye(2), np.eye(2, dtype=bool), [1, 0])
    with pytest.raises(ValueError, match="at least 1"):
        viper_rs.recall_at_k(np.eye(2), np.eye(2, dtype=bool), [-1])


# --- continual metrics ---------------------------------------------------------------------


def reference_continual(p, b=None):
    p = np.asarray(p, dtype=np.float64)
    t = p.shape[0]
    i, j = np.indices((t, t))
    out = {
        "ap": p[i >= j].mean(),
        "bwt": (p - np.diag(p)[None, :])[i > j].mean() if t > 1 else None,
        "fwt": p[i < j].mean() if t > 1 else None,
        "gem_acc": p[-1].mean(),
        "gem_bwt": np.mean([p[-1, k] - p[k, k] for k in range(t - 1)]) if t > 1 else None,
        "gem_fwt": None,
    }
    if b is not None and t > 1:
        out["gem_fwt"] = np.mean([p[k - 1, k] - b[k] for k in range(1, t)])
    return out


@pytest.mark.parametrize("t", [1, 2, 3, 6])
@pytest.mark.parametrize("with_baseline", [False, True])
def test_continual_metrics_match_numpy(t, with_baseline):
    rng = np.random.default_rng(t)
    p = rng.random((t, t))
    b = rng.random(t) if with_baseline else None
    expected = reference_continual(p, b)
    m = viper_rs.EvalMatrix(p, b)
    got = m.summary()
    assert set(got) == set(expected)
    for key, value in expected.items():
        if value is None:
            assert got[key] is None, key
        else:
            assert got[key] == pytest.approx(value, abs=1e-12), key
    assert viper_rs.continual_metrics(p, b) == got
    assert m.ap() == got["ap"] and m.bwt() == got["bwt"] and m.fwt() == got["fwt"]
    assert m.gem_acc() == got["gem_acc"] and m.gem_bwt() == got["gem_bwt"]
    assert m.gem_fwt() == got["gem_fwt"]
    assert m.num_envs == t
    assert np.array_equal(m.matrix, p)
    assert m.get(t - 1, 0) == p[t - 1, 0]
    assert (m.baseline is None) == (b is None)


def test_continual_hand_computed():
    p = [[0.8, 0.3, 0.2], [0.6, 0.9, 0.4], [0.5, 0.7, 0.7]]
    s = viper_rs.continual_metrics(p, [0.1, 0.1, 0.5])
    assert s["ap"] == pytest.approx(0.7)
    assert s["bwt"] == pytest.approx(-0.7 / 3)
    assert s["fwt"] == pytest.approx(0.3)
    assert s["gem_acc"] == pytest.approx(1.9 / 3)
    assert s["gem_bwt"] == pytest.approx(-0.25)
    assert s["gem_fwt"] == pytest.approx(0.05)


def test_continual_errors():
    with pytest.raises(ValueError, match="row 0 has 3 values, expected 2"):
        viper_rs.EvalMatrix(np.zeros((2, 3)))
    with pytest.raises(ValueError):
        viper_rs.EvalMatrix([[1.0, 2.0], [3.0]])  # ragged
    with pytest.raises(ValueError, match="2-D"):
        viper_rs.EvalMatrix([1.0, 2.0])
    with pytest.raises(ValueError, match="no rows"):
        viper_rs.EvalMatrix(np.zeros((0, 0)))
    with pytest.raises(ValueError, match=r"matrix\[1\]\[0\] is not a finite"):
        viper_rs.continual_metrics([[1.0, 0.0], [np.nan, 1.0]])
    with pytest.raises(ValueError, match="baseline has 1 values, expected 2"):
        viper_rs.EvalMatrix(np.eye(2), [0.0])
    with pytest.raises(ValueError, match=r"baseline\[0\] is not a finite"):
        viper_rs.EvalMatrix(np.eye(1), [np.inf])
    with pytest.raises(IndexError):
        viper_rs.EvalMatrix(np.eye(2)).get(2, 0)
