"""ops.trees: one table layout, traversal strategies that agree, and the runtime's use of them."""

import io

import numpy as np
import pytest
import torch
from sklearn.ensemble import RandomForestRegressor
from torch import Tensor, nn

from cascade_torch.learners.forest import FlatForest, fit_forest
from cascade_torch.ops.trees import (ForestError, TreeArrays, block_leaf_ids, block_leaf_ids_matmul,
                                     block_leaf_ids_walk, build_tree_tables, floor_to_float32,
                                     node_walk_leaf_nodes, path_score_matrix, tree_depths,
                                     trees_from_node_tables, use_block_matmul)
from cascade_torch.runtime.compile import block_tables, forest_arrays


def _sk_trees(est):
    ts = [m.tree_ for m in est.estimators_]
    return TreeArrays([t.children_left.astype(np.int64) for t in ts], [t.children_right.astype(np.int64) for t in ts],
                      [np.where(t.children_left < 0, -2, t.feature).astype(np.int64) for t in ts],
                      [floor_to_float32(t.threshold) for t in ts], [t.value[:, :, 0] for t in ts])


def _walk(t, X):
    """Reference traversal of the block tables, one level at a time in Python."""
    S = 1 << t.block_depth
    bf, bt, be = (torch.from_numpy(a) for a in (t.blk_feature, t.blk_threshold, t.blk_exit))
    ids = torch.from_numpy(t.root_row).expand(X.shape[0], -1).clone()
    for _ in range(t.n_steps):
        h = torch.ones_like(ids)
        for _l in range(t.block_depth):
            go_left = X.gather(1, bf[ids, h].long()) <= bt[ids, h]
            h = 2 * h + (~go_left).long()
        ids = be[ids, h - S].long()
    return ids


@pytest.mark.parametrize("depth", [1, 5, 12])
def test_block_tables_reproduce_flatforest(depth):
    rng = np.random.default_rng(depth)
    X = rng.normal(size=(500, 10)).astype(np.float32)
    Y = rng.normal(size=(500, 3)).astype(np.float32)
    ff = fit_forest(X, Y, n_trees=3, max_depth=depth, max_features=0.5, seed=depth)
    forest = forest_arrays(ff)
    for L in (None, 1, 3):
        t = block_tables(forest.trees, L)
        ids = _walk(t, torch.from_numpy(X))
        vals = torch.from_numpy(t.leaf_value)[ids].float()  # (N, T, D)
        w = torch.tensor(forest.tree_weight).view(1, -1, 1)
        pred = (vals * w).sum(1)
        assert (pred - ff(torch.from_numpy(X))).abs().max() < 1e-6


@pytest.fixture(scope="module")
def forest():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((900, 16)).astype(np.float32)
    Y = np.tanh(X[:, :4] @ rng.standard_normal((4, 3)))
    est = RandomForestRegressor(n_estimators=5, max_depth=11, max_features=0.5, random_state=0).fit(X, Y)
    Xt = torch.from_numpy(rng.standard_normal((300, 16)).astype(np.float32))
    return est, _sk_trees(est), Xt


@pytest.mark.parametrize("k", [None, 1, 2, 4, 6])
def test_strategies_agree_and_match_sklearn_in_float64(forest, k):
    est, trees, Xt = forest
    t = build_tree_tables(trees, k)
    bt = t.block_tensors()
    args = (bt["blk_feature"], bt["blk_threshold"], bt["blk_exit"], bt["root_row"])
    nodes_ref = torch.from_numpy(np.stack([m.apply(Xt.numpy()) for m in est.estimators_], 1))
    nodes = node_walk_leaf_nodes(Xt, torch.from_numpy(t.children_left), torch.from_numpy(t.children_right),
                                 torch.from_numpy(t.feature), torch.from_numpy(t.threshold), t.max_depth)
    assert torch.equal(nodes, nodes_ref)
    leaf_node = torch.from_numpy(t.leaf_node).long()
    for B in (1, 2, 300):
        x = Xt[:B]
        mm = block_leaf_ids_matmul(x, *args, bt["root_feature"], bt["root_threshold"], bt["score"], t.n_steps)
        wk = block_leaf_ids_walk(x, *args, t.block_depth, t.n_steps)
        assert torch.equal(mm.long(), wk.long())
        for use in (True, False):
            ids = block_leaf_ids(x, *args, bt["root_feature"], bt["root_threshold"], bt["score"], t.block_depth,
                                 t.n_steps, use)
            assert torch.equal(ids.long(), mm.long())
        assert torch.equal(leaf_node[mm.long()].view(B, -1), nodes_ref[:B])
        # float64 sum of the float64 leaf values: scikit-learn's predict to rounding
        pred = torch.from_numpy(t.leaf_value)[mm.long()].view(B, trees.n_trees, -1).mean(1)
        assert np.abs(pred.numpy() - est.predict(x.numpy().astype(np.float64))).max() < 1e-12


def test_single_leaf_trees_take_no_steps():
    trees = TreeArrays([np.array([-1])], [np.array([-1])], [np.array([-2])], [np.array([-2.0], np.float32)],
                       [np.array([[1.5, -2.0]])])
    t = build_tree_tables(trees)
    assert t.n_steps == 0 and t.max_depth == 0
    bt = t.block_tensors()
    ids = block_leaf_ids(torch.zeros(3, 1), bt["blk_feature"], bt["blk_threshold"], bt["blk_exit"], bt["root_row"],
                         bt["root_feature"], bt["root_threshold"], bt["score"], t.block_depth, t.n_steps, True)
    assert ids.tolist() == [0, 0, 0] and t.leaf_value[0].tolist() == [1.5, -2.0]


def test_tables_round_trip_through_node_tables(forest):
    _, trees, _ = forest
    t = build_tree_tables(trees, 3)
    back = trees_from_node_tables(*(torch.from_numpy(getattr(t, n)) for n in (
        "children_left", "children_right", "feature", "threshold", "node_count", "node_leaf", "leaf_value")))
    for name in ("left", "right", "feature", "threshold"):
        for a, b in zip(getattr(trees, name), getattr(back, name)):
            assert np.array_equal(a, b)


def test_tree_depths_and_errors():
    left, right = np.array([1, -1, 3, -1, -1]), np.array([2, -1, 4, -1, -1])
    assert tree_depths(left, right).tolist() == [0, 1, 1, 2, 2]
    with pytest.raises(ForestError, match="reached twice"):
        tree_depths(np.array([1, -1]), np.array([1, -1]))
    m = path_score_matrix(3)
    assert m.shape == (8, 8) and m.dtype == np.float32
    assert use_block_matmul(8, 8) and not use_block_matmul(9, 8)


class _Kernels(nn.Module):
    """Every public kernel of ops.trees in one scripted module (a save/load round trip)."""

    def __init__(self, t) -> None:
        super().__init__()
        for k, v in t.block_tensors().items():
            self.register_buffer(k, v)
        for k in ("children_left", "children_right", "feature", "threshold"):
            self.register_buffer("n_" + k, torch.from_numpy(getattr(t, k)))
        self.k, self.n, self.d = t.block_depth, t.n_steps, t.max_depth

    def forward(self, x: Tensor) -> Tensor:
        mm = block_leaf_ids_matmul(x, self.blk_feature, self.blk_threshold, self.blk_exit, self.root_row,
                                   self.root_feature, self.root_threshold, self.score, self.n)
        wk = block_leaf_ids_walk(x, self.blk_feature, self.blk_threshold, self.blk_exit, self.root_row, self.k, self.n)
        auto = block_leaf_ids(x, self.blk_feature, self.blk_threshold, self.blk_exit, self.root_row,
                              self.root_feature, self.root_threshold, self.score, self.k, self.n,
                              use_block_matmul(x.size(0) * self.root_row.size(0), 256))
        nodes = node_walk_leaf_nodes(x, self.n_children_left, self.n_children_right, self.n_feature,
                                     self.n_threshold, self.d)
        return torch.cat([mm.long(), wk.long(), auto.long(), nodes.reshape(-1)])


def test_kernels_script_and_round_trip(forest):
    _, trees, Xt = forest
    m = _Kernels(build_tree_tables(trees))
    s = torch.jit.script(m)
    buf = io.BytesIO()
    torch.jit.save(s, buf)
    buf.seek(0)
    loaded = torch.jit.load(buf)
    for B in (1, 7, 300):
        x = Xt[:B]
        assert torch.equal(loaded(x), m(x)) and torch.equal(s(x), m(x))


def test_flatforest_and_runtime_share_one_layout(forest):
    est, trees, Xt = forest
    ff = FlatForest.from_sklearn(est, block_depth=3)
    t = build_tree_tables(forest_arrays(ff).trees, 3)
    for name in ("blk_feature", "blk_threshold", "blk_exit", "root_row", "score", "leaf_node"):
        assert np.array_equal(getattr(t, name), getattr(ff, name).numpy()), name


# --------------------------------------------------------------------------- soft routing


def test_soft_leaf_weights_sum_to_one_and_harden_to_the_traversed_leaf():
    from cascade_torch.ops.trees import soft_leaf_weights, soft_path_matrix

    g = torch.Generator().manual_seed(0)
    X = torch.randn(300, 6, generator=g)
    T, d = 3, 4
    I = 2 ** d - 1
    feature = torch.randint(0, 6, (T, I), generator=g)
    threshold = torch.randn(T, I, generator=g)
    threshold[0, 2] = float("inf")  # a node that always goes left
    paths = soft_path_matrix(d)
    width = torch.full((T, I), 0.3)
    w = soft_leaf_weights(X, feature, threshold, width, paths)
    assert w.shape == (300, T, 2 ** d) and torch.allclose(w.sum(2), torch.ones(300, T))
    hard = soft_leaf_weights(X, feature, threshold, None, paths)
    assert torch.equal(hard.sum(2), torch.ones(300, T)) and set(hard.unique().tolist()) == {0.0, 1.0}
    # the leaf a plain walk reaches (x <= t goes left)
    for t in range(T):
        for i in range(0, 300, 37):
            h = 0
            while h < I:
                h = 2 * h + (1 if X[i, feature[t, h]] <= threshold[t, h] else 2)
            assert int(hard[i, t].argmax()) == h - I
    narrow = soft_leaf_weights(X, feature, threshold, torch.full_like(width, 1e-6), paths)
    assert (narrow.argmax(2) == hard.argmax(2)).float().mean() > 0.99
    # gradients reach thresholds, none is NaN (the always-left node included)
    thr = threshold.clone().requires_grad_(True)
    soft_leaf_weights(X, feature, thr, width, paths)[..., 0].sum().backward()
    assert torch.isfinite(thr.grad).all() and thr.grad.abs().sum() > 0
    scripted = torch.jit.script(soft_leaf_weights)
    assert torch.equal(scripted(X, feature, threshold, width, paths), w)
    assert torch.equal(scripted(X, feature, threshold, None, paths), hard)


def test_soft_path_matrix_lists_each_leafs_ancestors():
    from cascade_torch.ops.trees import soft_path_matrix

    assert soft_path_matrix(2).tolist() == [[0, 1], [0, 3 + 1], [3 + 0, 2], [3 + 0, 3 + 2]]
