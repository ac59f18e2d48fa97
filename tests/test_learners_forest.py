"""Tests for cascade_torch.learners.forest: scikit-learn parity, TorchScript, feature selection, validation."""
from __future__ import annotations

import io
import os
import tempfile

import numpy as np
import pytest
import torch
from sklearn.ensemble import ExtraTreesRegressor, GradientBoostingRegressor, RandomForestRegressor
from sklearn.tree import DecisionTreeRegressor

from cascade_torch.learners import ForestLearner as ExportedLearner
from cascade_torch.learners.forest import FlatForest, ForestLearner, fit_forest
from cascade_torch.ops.trees import ForestError, floor_to_float32, path_score_matrix

N_FEATURES = 12


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # tiny ops: intra-op threads only add barrier waits (seconds on a busy shared machine)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _data(n: int = 1500, d: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, N_FEATURES)).astype(np.float32)
    w = rng.standard_normal((N_FEATURES, d))
    y = np.tanh(x @ w / 3) + 0.05 * rng.standard_normal((n, d))
    return x, y.astype(np.float32)


def _edge_inputs(est, n: int, seed: int) -> np.ndarray:
    """Rows whose features sit exactly on, just above and just below the trees' thresholds."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, N_FEATURES)).astype(np.float32)
    trees = est.estimators_ if hasattr(est, "estimators_") else [est]
    for f in range(N_FEATURES):
        thr = np.concatenate([t.tree_.threshold[t.tree_.feature == f] for t in trees])
        if thr.size == 0:
            continue
        down = floor_to_float32(thr)
        cands = np.concatenate([
            down,
            np.nextafter(down, np.float32(np.inf)),
            np.nextafter(down, np.float32(-np.inf)),
            thr.astype(np.float32),  # round to nearest: above the threshold half of the time
        ])
        x[:, f] = rng.choice(cands, size=n)
    return x


def _predict(est, x: np.ndarray) -> np.ndarray:
    return np.asarray(est.predict(x), dtype=np.float64).reshape(x.shape[0], -1)


def _apply(est, x: np.ndarray) -> np.ndarray:
    return est.apply(x).reshape(x.shape[0], -1)


_FITTED: dict = {}


def _fitted(kind: str, depth, d: int):
    key = (kind, depth, d)
    if key not in _FITTED:
        x, y = _data(d=d, seed=d)
        cls = RandomForestRegressor if kind == "random" else ExtraTreesRegressor
        est = cls(n_estimators=4, max_depth=depth, max_features=0.5, random_state=1)
        _FITTED[key] = est.fit(x, y[:, 0] if d == 1 else y)
    return _FITTED[key]


@pytest.mark.parametrize("d", [1, 3])
@pytest.mark.parametrize("depth", [1, 5, 15, None])
@pytest.mark.parametrize("kind", ["random", "extra"])
def test_parity_with_sklearn(kind, depth, d):
    est = _fitted(kind, depth, d)
    ff = FlatForest.from_sklearn(est)
    assert ff.n_trees == 4 and ff.out_dim == d and ff.n_features == N_FEATURES
    assert ff.max_depth_ == max(t.tree_.max_depth for t in est.estimators_)
    x = np.concatenate([_edge_inputs(est, 300, seed=2), np.random.default_rng(3).standard_normal((100, N_FEATURES))
                        .astype(np.float32)])
    ref, ref_leaf = _predict(est, x), _apply(est, x)
    xt = torch.from_numpy(x)
    for strategy in ("matmul", "walk", "auto"):
        f = FlatForest.from_state_dict(ff.state_dict(), strategy=strategy)
        out = f(xt)
        assert out.dtype == torch.float32 and out.shape == (x.shape[0], d)
        assert np.abs(out.double().numpy() - ref).max() <= 1e-6, strategy
        assert np.array_equal(f.leaf_nodes(xt).numpy(), ref_leaf), strategy
        one = torch.cat([f(xt[i:i + 1]) for i in range(0, 20)])  # batch-1 path
        assert np.abs(one.double().numpy() - ref[:20]).max() <= 1e-6, strategy


def test_round_to_nearest_thresholds_would_break_parity():
    """The edge inputs really probe the rounding: float32(threshold) instead of rounding down mismatches."""
    est = _fitted("random", 15, 3)
    trees = [t.tree_ for t in est.estimators_]
    x = _edge_inputs(est, 400, seed=5)
    naive = FlatForest([t.children_left for t in trees], [t.children_right for t in trees],
                       [t.feature for t in trees], [t.threshold.astype(np.float32) for t in trees],
                       [t.value for t in trees], N_FEATURES)
    assert not np.array_equal(naive.leaf_nodes(torch.from_numpy(x)).numpy(), _apply(est, x))
    assert np.array_equal(FlatForest.from_sklearn(est).leaf_nodes(torch.from_numpy(x)).numpy(), _apply(est, x))


def test_floor_to_float32():
    t = np.array([0.1, -0.1, 1.0, 2.0**-140, 1e39, -1e39, 3.0000001192092896], dtype=np.float64)
    f = floor_to_float32(t)
    assert f.dtype == np.float32
    assert np.all(f.astype(np.float64) <= t)
    with np.errstate(over="ignore"):
        up = np.nextafter(f, np.float32(np.inf)).astype(np.float64)
    assert np.all(up > t)
    assert f[2] == 1.0


@pytest.mark.parametrize("block_depth", [1, 2, 3, 6])
def test_block_depths_agree(block_depth):
    est = _fitted("extra", None, 3)  # unbounded: leaves at every depth, many absorbing rows
    ff = FlatForest.from_sklearn(est, block_depth=block_depth)
    assert ff.block_depth == block_depth and ff.n_steps == -(-ff.max_depth_ // block_depth)
    x = _edge_inputs(est, 200, seed=7)
    ref_leaf = _apply(est, x)
    for strategy in ("matmul", "walk"):
        f = FlatForest.from_state_dict(ff.state_dict(), strategy=strategy)
        assert np.array_equal(f.leaf_nodes(torch.from_numpy(x)).numpy(), ref_leaf)


def test_score_matrix_picks_the_reached_exit():
    k = 3
    m = torch.from_numpy(path_score_matrix(k))
    for code in range(2 ** (2**k - 1)):
        bits = torch.tensor([1.0] + [float((code >> i) & 1) for i in range(2**k - 1)])  # slot 0 always 1
        h = 1
        while h < 2**k:
            h = 2 * h + (0 if bits[h] > 0 else 1)  # bit 1 = go left
        scores = bits @ m
        assert int(scores.argmax()) == h - 2**k
        assert scores.max() == k and (scores == k).sum() == 1


def test_float16_leaves_close():
    est = _fitted("random", 15, 3)
    x = np.random.default_rng(4).standard_normal((200, N_FEATURES)).astype(np.float32)
    ff16 = FlatForest.from_sklearn(est, leaf_dtype=torch.float16)
    assert ff16.leaf_value.dtype == torch.float16
    out = ff16(torch.from_numpy(x))
    assert out.dtype == torch.float32
    err = np.abs(out.double().numpy() - _predict(est, x)).max()
    assert err <= 2e-3 and err > 0  # half precision really is used
    assert np.array_equal(ff16.leaf_nodes(torch.from_numpy(x)).numpy(), _apply(est, x))
    big = DecisionTreeRegressor(max_depth=2, random_state=0).fit(x, np.full(len(x), 1e6) + x[:, 0])
    with pytest.raises(ForestError, match="float16"):
        FlatForest.from_sklearn(big, leaf_dtype="float16")


def test_torchscript_save_load_round_trip():
    est = _fitted("extra", 15, 3)
    ff = FlatForest.from_sklearn(est)
    x = torch.from_numpy(_edge_inputs(est, 64, seed=8))
    sc = torch.jit.script(ff)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "forest.pt")
        sc.save(path)
        loaded = torch.jit.load(path)
    for _ in range(4):  # the profiling executor re-optimises on the first calls
        for b in (1, 3, 64):
            assert torch.equal(loaded(x[:b]), ff(x[:b]))
            assert torch.equal(sc(x[:b]), ff(x[:b]))
    assert torch.equal(loaded.leaf_nodes(x), ff.leaf_nodes(x))
    assert torch.equal(loaded.used_features(), ff.used_features())
    assert loaded.n_trees == 4 and loaded.out_dim == 3 and loaded.max_depth_ == ff.max_depth_
    with pytest.raises(Exception, match="expected"):
        loaded(x[:, :5])


def test_state_dict_round_trip_weights_only():
    ff = FlatForest.from_sklearn(_fitted("random", 5, 3), leaf_dtype="float16")
    buf = io.BytesIO()
    torch.save({"forest": ff.state_dict()}, buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)["forest"]
    back = FlatForest.from_state_dict(state, **ff.checkpoint_meta())
    x = torch.randn(20, N_FEATURES)
    assert torch.equal(back(x), ff(x))
    assert back.leaf_value.dtype == torch.float16
    with pytest.raises(ForestError, match="lacks"):
        FlatForest.from_state_dict({k: v for k, v in state.items() if k != "blk_exit"})
    bad = dict(state)
    bad["score"] = torch.zeros(4, 4)
    with pytest.raises(ForestError, match="inconsistent"):
        FlatForest.from_state_dict(bad)


def test_used_features_and_selection():
    est = _fitted("random", 5, 3)
    ff = FlatForest.from_sklearn(est)
    expect = np.unique(np.concatenate([t.tree_.feature[t.tree_.feature >= 0] for t in est.estimators_]))
    used = ff.used_features()
    assert used.dtype == torch.int64 and used.tolist() == expect.tolist()
    assert used.numel() < N_FEATURES  # depth 5 on 4 trees leaves features out: the selection is not trivial
    x = torch.from_numpy(_edge_inputs(est, 100, seed=9))
    compact = ff.select_features()
    assert compact.n_features == used.numel()
    assert torch.equal(compact(x[:, used]), ff(x))
    assert torch.equal(compact(x[:, used][:1]), ff(x[:1]))
    order = torch.arange(N_FEATURES).flip(0)  # a superset in another order
    assert torch.equal(ff.select_features(order)(x[:, order]), ff(x))
    mapping = torch.full((N_FEATURES,), -1, dtype=torch.long)
    mapping[used] = torch.arange(used.numel()) + 2  # two spare columns in front
    remapped = ff.remap_features(mapping)
    x_new = torch.zeros(x.shape[0], used.numel() + 2)
    x_new[:, 2:] = x[:, used]
    assert torch.equal(remapped(x_new), ff(x))
    assert torch.equal(torch.jit.script(compact)(x[:, used]), ff(x))
    with pytest.raises(ForestError, match="drops features"):
        ff.select_features(used[1:])
    with pytest.raises(ForestError, match="unique"):
        ff.select_features(torch.cat([used, used[:1]]))


def test_fit_forest_deterministic_and_matches_sklearn():
    x, y = _data(800, 4, seed=11)
    kw = dict(kind="extra", n_trees=3, max_depth=8, max_features="sqrt", min_samples_leaf=2, seed=5)
    a = fit_forest(x, y, **kw)
    b = fit_forest(torch.from_numpy(x), torch.from_numpy(y), n_jobs=2, **kw)
    c = fit_forest(x, y, **{**kw, "seed": 6})
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    sc = c.state_dict()
    assert any(sa[k].shape != sc[k].shape or not torch.equal(sa[k], sc[k]) for k in sa)  # the seed matters
    ref = ExtraTreesRegressor(n_estimators=3, max_depth=8, max_features="sqrt", min_samples_leaf=2,
                              random_state=5).fit(x, y)
    assert np.abs(a(torch.from_numpy(x)).double().numpy() - ref.predict(x)).max() <= 1e-6
    rf = fit_forest(x, y, kind="random", n_trees=2, max_depth=4, max_samples=0.5, seed=0)
    ref = RandomForestRegressor(n_estimators=2, max_depth=4, max_samples=0.5, random_state=0).fit(x, y)
    assert np.abs(rf(torch.from_numpy(x)).double().numpy() - ref.predict(x)).max() <= 1e-6


def test_oob_predictions_match_sklearn():
    x, y = _data(600, 3, seed=12)
    flat, oob = fit_forest(x, y, kind="random", n_trees=12, max_depth=6, seed=3, return_oob=True)
    ref = RandomForestRegressor(n_estimators=12, max_depth=6, random_state=3, oob_score=True).fit(x, y)
    seen = np.zeros((len(ref.estimators_), x.shape[0]), dtype=bool)
    for t, rows in enumerate(ref.estimators_samples_):
        seen[t, rows] = True
    never = seen.all(0)  # in every bootstrap sample: we fall back to the full forest
    assert np.abs(oob.double().numpy() - ref.oob_prediction_)[~never].max() <= 1e-5
    assert np.abs(oob.double().numpy()[never] - ref.predict(x[never])).max(initial=0.0) <= 1e-5
    # the trees are the same as without return_oob
    assert torch.equal(flat(torch.from_numpy(x)), fit_forest(x, y, kind="random", n_trees=12, max_depth=6,
                                                              seed=3)(torch.from_numpy(x)))
    with pytest.raises(ForestError, match="bootstrap"):
        fit_forest(x, y, kind="extra", n_trees=2, return_oob=True)


def test_scale_outputs():
    x, y = _data(200, 3, seed=13)
    ff = fit_forest(x, y, n_trees=3, max_depth=4, seed=0)
    before = ff(torch.from_numpy(x))
    s = torch.tensor([2.0, 0.5, -1.0])
    assert torch.allclose(ff.scale_outputs_(s)(torch.from_numpy(x)), before * s, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(kind="gradient"), "kind"),
        (dict(max_depth=-1), "max_depth"),
        (dict(max_depth=0), "max_depth"),
        (dict(n_trees=0), "n_trees"),
        (dict(n_trees=2.5), "n_trees"),
        (dict(max_features=1.5), "max_features"),
        (dict(max_features="cube"), "max_features"),
        (dict(max_features=100), "max_features"),
        (dict(min_samples_leaf=0), "min_samples_leaf"),
        (dict(max_samples=1.5), "max_samples"),
        (dict(kind="extra", max_samples=0.5), "max_samples"),
        (dict(n_jobs=0), "n_jobs"),
        (dict(seed=-1), "seed"),
        (dict(leaf_dtype="int8"), "leaf_dtype"),
        (dict(block_depth=0), "block_depth"),
        (dict(bootstrap="yes"), "bootstrap"),
    ],
)
def test_bad_arguments_name_the_key(kwargs, key):
    x, y = _data(50, 2)
    with pytest.raises(ValueError, match=key):
        fit_forest(x, y, **kwargs)


def test_bad_inputs():
    x, y = _data(50, 2)
    xn = x.copy()
    xn[3, 4] = np.nan
    with pytest.raises(ForestError, match="finite"):
        fit_forest(xn, y)
    with pytest.raises(ForestError, match="same number of rows"):
        fit_forest(x, y[:-1])
    with pytest.raises(ForestError, match="2-D"):
        fit_forest(x, y[:, 0])
    with pytest.raises(ValueError, match="kind"):
        ForestLearner(kind="boosted")
    with pytest.raises(TypeError, match="GradientBoostingRegressor"):
        FlatForest.from_sklearn(GradientBoostingRegressor(n_estimators=2).fit(x, y[:, 0]))
    with pytest.raises(TypeError, match="not fitted"):
        FlatForest.from_sklearn(RandomForestRegressor())
    ff = FlatForest.from_sklearn(_fitted("random", 1, 3))
    with pytest.raises(ValueError, match="expected"):
        ff(torch.zeros(3, N_FEATURES + 1))
    with pytest.raises(ForestError, match="strategy"):
        FlatForest.from_state_dict(ff.state_dict(), strategy="fastest")


def test_edge_cases():
    x, y = _data(200, 2)
    const = fit_forest(x, np.ones_like(y), n_trees=3, seed=0)  # every tree is a single leaf
    assert const.n_steps == 0 and const.max_depth_ == 0
    assert torch.equal(const(torch.from_numpy(x[:5])), torch.ones(5, 2))
    assert torch.equal(torch.jit.script(const)(torch.from_numpy(x[:1])), torch.ones(1, 2))
    ff = FlatForest.from_sklearn(_fitted("random", 5, 3))
    for strategy in ("matmul", "walk"):
        f = FlatForest.from_state_dict(ff.state_dict(), strategy=strategy)
        assert f(torch.zeros(0, N_FEATURES)).shape == (0, 3)
    x64 = np.random.default_rng(0).standard_normal((30, 2 * N_FEATURES))[:, ::2]  # float64, strided
    est = _fitted("random", 5, 3)
    out = ff(torch.from_numpy(x64))
    assert np.abs(out.double().numpy() - _predict(est, x64.astype(np.float32))).max() <= 1e-6
    tree = DecisionTreeRegressor(max_depth=6, random_state=0).fit(x, y)
    single = FlatForest.from_sklearn(tree)
    assert single.n_trees == 1
    assert np.abs(single(torch.from_numpy(x)).double().numpy() - tree.predict(x)).max() <= 1e-6


def test_learner_protocol_and_hydra():
    from hydra.utils import instantiate

    learner = instantiate({"_target_": "cascade_torch.learners.forest.ForestLearner", "kind": "extra",
                           "n_trees": 2, "max_depth": 4, "max_features": 0.5, "leaf_dtype": "float16", "seed": 3})
    assert isinstance(learner, ExportedLearner)
    x, y = _data(300, 5)
    reg = learner.fit(x, y)
    assert isinstance(reg, torch.nn.Module)
    out = torch.jit.script(reg)(torch.from_numpy(x))
    assert out.shape == (300, 5) and out.dtype == torch.float32
    again = learner.fit(x, y, seed=3)
    assert torch.equal(again.leaf_value, reg.leaf_value)
