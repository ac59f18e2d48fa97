"""Hard random forests, the paper's weak learner: fitted by scikit-learn, evaluated as flat tensors.

``fit_forest`` fits scikit-learn's multi-output ``RandomForestRegressor`` or
``ExtraTreesRegressor`` and converts it with ``FlatForest.from_sklearn`` into an
``nn.Module`` that scripts with ``torch.jit.script`` and reproduces ``predict``.
The module keeps scikit-learn's tree arrays, padded to ``(n_trees, max_nodes)``
with leaves pointing to themselves, and a derived *block layout* that the hot
path uses: every tree is cut into complete subtrees ("blocks") of ``k`` levels,
so a forest of depth ``D`` is traversed in ``ceil(D / k)`` fixed steps for all
trees and samples at once. For a small batch a step tests all ``2**k - 1``
nodes of the current block and resolves the path with one tiny matmul and an
argmax (few TorchScript ops, which is what costs time at batch 1); for a large
batch the same tables are walked one level at a time (least work per sample).
Thresholds are rounded down to the largest float32 not above scikit-learn's
float64 threshold, which makes ``x <= t`` in float32 identical to
scikit-learn's float64 comparison of a float32 input.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor, nn

from ..config.constraints import FLAT_FOREST, FOREST, check, check_value, forest_rules
from ..config.defaults import learner_defaults

__all__ = [
    "ForestError",
    "FlatForest",
    "ForestLearner",
    "fit_forest",
    "oob_predictions",
    "floor_to_float32",
    "block_leaf_ids_matmul",
    "block_leaf_ids_walk",
]

LEAF_DTYPES = {"float32": torch.float32, "float16": torch.float16}
FLOAT16_MAX = 65504.0
# Largest block depth chosen automatically: a block of k levels costs a
# (rows, 2**k) @ (2**k, 2**k) matmul per step, cheap up to k = 6 at batch 1.
DEFAULT_MAX_BLOCK_DEPTH = 6
# Batch rows (batch * n_trees) up to which the all-nodes-of-a-block matmul path
# beats the level walk; measured with tools/bench_forest.py.
DEFAULT_MATMUL_MAX_ROWS = 256


_BUFFERS = ("children_left", "children_right", "feature", "threshold", "node_count", "node_leaf", "leaf_node",
            "blk_feature", "blk_threshold", "blk_exit", "root_row", "root_feature", "root_threshold", "score",
            "tree_weight", "meta", "leaf_value")
_STRATEGIES: Tuple[str, ...] = FLAT_FOREST["strategy"][0].choices  # type: ignore[union-attr]


class ForestError(ValueError):
    """A forest argument or input is invalid; the message names the key, the value and what was expected."""


# --------------------------------------------------------------------------- pure helpers


def floor_to_float32(threshold: np.ndarray) -> np.ndarray:
    """Round float64 thresholds down to the largest float32 not above them.

    scikit-learn compares a float32 feature value ``x`` with a float64
    threshold ``t``; for float32 ``x``, ``x <= t`` holds exactly when
    ``x <= floor32(t)``, so the comparison can be done in float32 without error.

    Args:
        threshold: (n,) float64 thresholds.

    Returns:
        (n,) float32 thresholds ``t32`` with ``t32 <= threshold`` and no float32 in between.
    """
    t64 = np.asarray(threshold, dtype=np.float64)
    with np.errstate(over="ignore"):
        t32 = t64.astype(np.float32)
    over = t32.astype(np.float64) > t64
    t32[over] = np.nextafter(t32[over], np.float32(-np.inf))
    return t32


def _tree_depths(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Depth of every node of one tree (root 0), level by level; ``left/right`` use -1 at leaves."""
    depth = np.zeros(left.shape[0], dtype=np.int64)
    frontier = np.zeros(1, dtype=np.int64)
    d = 0
    while frontier.size:
        depth[frontier] = d
        inner = frontier[left[frontier] >= 0]
        frontier = np.concatenate([left[inner], right[inner]])
        d += 1
    return depth


def _score_matrix(k: int) -> np.ndarray:
    """(2**k, 2**k) matrix that turns a block's test bits into per-exit path scores.

    Slot 0 of a block is a test that is always true (offset row); slots
    1..2**k-1 are the block's nodes in heap order (children of i: 2i, 2i+1);
    exit e is heap position 2**k + e. With ``bit = (x <= t)`` (1 = go left),
    ``bits @ M`` counts, for every exit, the nodes on its path whose test agrees
    with the path: exactly ``k`` for the exit reached, at most ``k - 1`` for
    any other, so ``argmax`` picks the exit.
    """
    s = 1 << k
    m = np.zeros((s, s), dtype=np.float32)
    for e in range(s):
        h = s + e
        while h > 1:
            parent = h >> 1
            if h & 1:  # right turn: agrees when the bit is 0
                m[parent, e] = -1.0
                m[0, e] += 1.0
            else:
                m[parent, e] = 1.0
            h = parent
    return m


@dataclass
class _Trees:
    """scikit-learn's arrays of every tree (children -1 at leaves, feature -2 at leaves)."""

    left: List[np.ndarray]
    right: List[np.ndarray]
    feature: List[np.ndarray]
    threshold: List[np.ndarray]  # float32, already rounded down
    value: List[np.ndarray]  # (n_nodes, D) float64 or float32


def _build_layout(trees: _Trees, block_depth: Optional[int], max_block_depth: int) -> dict:
    """Turn per-tree arrays into the padded scikit-learn buffers plus the block layout.

    Leaf ids: every leaf gets a row of ``leaf_value``. Leaves reached before the
    last step must survive the remaining steps, so they also get an absorbing
    block row (all exits point back to itself); these come first so that their
    row id equals their leaf id. Real blocks follow.
    """
    n_trees = len(trees.left)
    depths = [_tree_depths(l, r) for l, r in zip(trees.left, trees.right)]
    max_depth = int(max(int(d.max()) for d in depths))
    if max_depth == 0:
        k, n_steps = 1, 0
    elif block_depth is None:
        n_steps = -(-max_depth // max_block_depth)
        k = -(-max_depth // n_steps)
    else:
        k = int(block_depth)
        n_steps = -(-max_depth // k)
    s = 1 << k

    leaf_masks = [l < 0 for l in trees.left]
    steps_to_reach = [-(-d // k) for d in depths]  # steps after which a node is reached
    absorbing = [m & (st < n_steps) for m, st in zip(leaf_masks, steps_to_reach)]
    n_absorb = int(sum(int(a.sum()) for a in absorbing))
    leaf_id: List[np.ndarray] = []
    nxt_abs, nxt_leaf = 0, n_absorb
    for m, a in zip(leaf_masks, absorbing):
        ids = np.full(m.shape[0], -1, dtype=np.int64)
        na, nl = int(a.sum()), int((m & ~a).sum())
        ids[a] = np.arange(nxt_abs, nxt_abs + na)
        ids[m & ~a] = np.arange(nxt_leaf, nxt_leaf + nl)
        nxt_abs += na
        nxt_leaf += nl
        leaf_id.append(ids)
    n_leaves = nxt_leaf
    out_dim = int(trees.value[0].shape[1])

    block_row: List[np.ndarray] = []
    nxt_row = n_absorb
    for l, d in zip(trees.left, depths):
        rows = np.full(l.shape[0], -1, dtype=np.int64)
        roots = np.nonzero((l >= 0) & (d % k == 0))[0]
        rows[roots] = np.arange(nxt_row, nxt_row + roots.size)
        nxt_row += roots.size
        block_row.append(rows)
    n_rows = nxt_row
    if (n_rows + 1) * s >= 2**31:  # int32 slot ids in the level walk
        raise ForestError(f"forest too large for the block layout: {n_rows} rows x {s} slots >= 2**31")

    blk_feature = np.zeros((n_rows, s), dtype=np.int32)
    blk_threshold = np.full((n_rows, s), np.inf, dtype=np.float32)
    blk_exit = np.zeros((n_rows, s), dtype=np.int32)
    blk_exit[:n_absorb] = np.arange(n_absorb, dtype=np.int32)[:, None]
    leaf_value = np.zeros((n_leaves, out_dim), dtype=np.float64)
    leaf_node = np.zeros(n_leaves, dtype=np.int32)
    root_row = np.zeros(n_trees, dtype=np.int64)

    for t in range(n_trees):
        l, r = trees.left[t], trees.right[t]
        f, th, d = trees.feature[t], trees.threshold[t], depths[t]
        lid, brow = leaf_id[t], block_row[t]
        is_leaf = l < 0
        ident = np.where(is_leaf, lid, brow)  # id of a node met at a block boundary
        root_row[t] = ident[0]
        leaves = np.nonzero(is_leaf)[0]
        leaf_value[lid[leaves]] = trees.value[t][leaves]
        leaf_node[lid[leaves]] = leaves
        # heap position of every node inside its block, and the block's row
        local = np.zeros(l.shape[0], dtype=np.int64)
        row = np.full(l.shape[0], -1, dtype=np.int64)
        frontier = np.zeros(1, dtype=np.int64)
        local[0], row[0] = 1, brow[0]
        while frontier.size:
            inner = frontier[~is_leaf[frontier]]
            for child, bit in ((l[inner], 0), (r[inner], 1)):
                starts = d[child] % k == 0
                local[child] = np.where(starts, 1, 2 * local[inner] + bit)
                row[child] = np.where(starts, brow[child], row[inner])
            frontier = np.concatenate([l[inner], r[inner]])
        inner = np.nonzero(~is_leaf)[0]
        blk_feature[row[inner], local[inner]] = f[inner]
        blk_threshold[row[inner], local[inner]] = th[inner]
        # exits of nodes on a block's last level
        last = inner[d[inner] % k == k - 1]
        for child, bit in ((l[last], 0), (r[last], 1)):
            blk_exit[row[last], 2 * local[last] + bit - s] = ident[child]
        # a leaf inside a block owns every exit below its heap position
        inside = leaves[d[leaves] % k != 0]
        for lev in range(1, k):
            sel = inside[d[inside] % k == lev]
            if sel.size == 0:
                continue
            span = 1 << (k - lev)
            cols = local[sel][:, None] * span - s + np.arange(span)[None, :]
            blk_exit[row[sel][:, None], cols] = lid[sel][:, None]

    max_nodes = max(int(l.shape[0]) for l in trees.left)
    pad_left = np.zeros((n_trees, max_nodes), dtype=np.int32)
    pad_right = np.zeros((n_trees, max_nodes), dtype=np.int32)
    pad_feature = np.full((n_trees, max_nodes), -2, dtype=np.int32)
    pad_threshold = np.full((n_trees, max_nodes), -2.0, dtype=np.float32)
    node_leaf = np.full((n_trees, max_nodes), -1, dtype=np.int32)
    for t in range(n_trees):
        l, r = trees.left[t], trees.right[t]
        n = l.shape[0]
        own = np.arange(max_nodes, dtype=np.int32)
        pad_left[t], pad_right[t] = own, own  # leaves and padding point to themselves
        pad_left[t, :n] = np.where(l < 0, own[:n], l)
        pad_right[t, :n] = np.where(r < 0, own[:n], r)
        pad_feature[t, :n] = np.where(l < 0, -2, trees.feature[t])
        pad_threshold[t, :n] = np.where(l < 0, np.float32(-2.0), trees.threshold[t])
        node_leaf[t, :n] = leaf_id[t]

    return dict(
        root_feature=blk_feature[root_row] if n_steps else np.zeros((n_trees, s), dtype=np.int32),
        root_threshold=blk_threshold[root_row] if n_steps else np.full((n_trees, s), np.inf, dtype=np.float32),
        children_left=pad_left,
        children_right=pad_right,
        feature=pad_feature,
        threshold=pad_threshold,
        node_count=np.array([l.shape[0] for l in trees.left], dtype=np.int32),
        node_leaf=node_leaf,
        leaf_value=leaf_value,
        leaf_node=leaf_node,
        blk_feature=blk_feature,
        blk_threshold=blk_threshold,
        blk_exit=blk_exit,
        root_row=root_row,
        score=_score_matrix(k),
        block_depth=k,
        n_steps=n_steps,
        max_depth=max_depth,
    )


@torch.jit.script
def block_leaf_ids_matmul(
    x: Tensor,
    blk_feature: Tensor,
    blk_threshold: Tensor,
    blk_exit: Tensor,
    root_row: Tensor,
    root_feature: Tensor,
    root_threshold: Tensor,
    score: Tensor,
    n_steps: int,
) -> Tensor:
    """Leaf ids by testing every node of the current block at once (few ops: for small batches).

    Args:
        x: (B, F) float32 features.
        blk_feature: (n_rows, S) int32 feature tested in each block slot (S = 2**k).
        blk_threshold: (n_rows, S) float32 thresholds (+inf in padding and slot 0).
        blk_exit: (n_rows, S) int32 next row (or leaf id after the last step) per exit.
        root_row: (T,) int64 first row of every tree.
        root_feature: (T, S) int32, ``blk_feature[root_row]`` (saves two lookups).
        root_threshold: (T, S) float32, ``blk_threshold[root_row]``.
        score: (S, S) float32 path-score matrix of ``_score_matrix``.
        n_steps: number of block steps, >= 1.

    Returns:
        (B * T,) leaf ids, sample-major.
    """
    b = x.size(0)
    t = root_row.size(0)
    s = score.size(0)
    exits = blk_exit.view(-1)
    # comparisons write straight into the float buffer the matmul reads: one op less per step
    bits = torch.empty(b * t, s, dtype=score.dtype, device=x.device)
    if b == 1:
        # every tree reads the same sample: a stride-0 view, no copy, and the root rows need no lookup
        xr = x.expand(t, x.size(1))
        torch.le(xr.gather(1, root_feature), root_threshold, out=bits)
        row = torch.take(exits, torch.add(torch.mm(bits, score).argmax(1), root_row, alpha=s))
        for _ in range(n_steps - 1):
            torch.le(xr.gather(1, blk_feature.index_select(0, row)), blk_threshold.index_select(0, row), out=bits)
            row = torch.take(exits, torch.add(torch.mm(bits, score).argmax(1), row, alpha=s))
        return row
    row = root_row.repeat(b)
    for _ in range(n_steps):
        xv = x.gather(1, blk_feature.index_select(0, row).view(b, t * s)).view(b * t, s)
        torch.le(xv, blk_threshold.index_select(0, row), out=bits)
        row = torch.take(exits, torch.add(torch.mm(bits, score).argmax(1), row, alpha=s))
    return row


@torch.jit.script
def block_leaf_ids_walk(
    x: Tensor,
    blk_feature: Tensor,
    blk_threshold: Tensor,
    blk_exit: Tensor,
    root_row: Tensor,
    block_depth: int,
    n_steps: int,
) -> Tensor:
    """Leaf ids by walking the block tables one level at a time (least work: for large batches).

    Args: as ``block_leaf_ids_matmul``, with ``block_depth`` = k instead of the score matrix.

    Returns:
        (B * T,) leaf ids, sample-major.
    """
    b = x.size(0)
    t = root_row.size(0)
    s = 1 << block_depth
    feat = blk_feature.view(-1)
    thr = blk_threshold.view(-1)
    exits = blk_exit.view(-1)
    # int32 slot ids halve the memory traffic of the (B * T,) state tensors
    row = root_row.to(torch.int32).repeat(b)
    for _ in range(n_steps):
        base = row * s
        g = base + 1
        for _lv in range(block_depth):
            xv = x.gather(1, feat.index_select(0, g).view(b, t)).view(-1)
            go_right = xv > thr.index_select(0, g)
            # heap child inside the block: base + 2 * (g - base) + go_right
            g = torch.add(go_right, g, alpha=2) - base
        row = exits.index_select(0, g - s)
    return row


# --------------------------------------------------------------------------- the module


class FlatForest(nn.Module):
    """A fitted regression forest as flat tensors; ``forward(x) == estimator.predict(x)``.

    Buffers (scikit-learn's arrays, padded to ``(n_trees, max_nodes)``; padding
    and leaves point to themselves, ``feature`` is -2 there):
    ``children_left``, ``children_right``, ``feature`` (int32), ``threshold``
    (float32, rounded down from scikit-learn's float64), ``node_count`` (T,),
    ``node_leaf`` (T, M) leaf id of a leaf node (-1 otherwise),
    ``leaf_value`` (n_leaves, D) in ``leaf_dtype``, ``leaf_node`` (n_leaves,)
    node index of each leaf id. Block layout used by ``forward``:
    ``blk_feature``/``blk_threshold``/``blk_exit`` (n_rows, 2**k),
    ``root_row`` (T,), ``root_feature``/``root_threshold`` (T, 2**k), ``score``
    (2**k, 2**k), ``tree_weight`` (1, T) = 1/T, ``meta`` (n_features, out_dim,
    block_depth, n_steps, max_depth).

    Attributes:
        n_trees: number of trees T.
        n_features: number of input columns F.
        out_dim: number of outputs D.
        max_depth_: actual depth of the deepest leaf.
        block_depth: k, levels per block step; n_steps: steps per forward.
        strategy: "auto" (matmul path for ``B * T <= matmul_max_rows``, else level walk),
            "matmul" or "walk".
    """

    def __init__(
        self,
        children_left: Sequence[np.ndarray],
        children_right: Sequence[np.ndarray],
        feature: Sequence[np.ndarray],
        threshold: Sequence[np.ndarray],
        value: Sequence[np.ndarray],
        n_features: int,
        *,
        leaf_dtype: Union[torch.dtype, str] = torch.float32,
        block_depth: Optional[int] = None,
        strategy: str = "auto",
        matmul_max_rows: int = DEFAULT_MATMUL_MAX_ROWS,
    ) -> None:
        """Build from per-tree scikit-learn arrays.

        Args:
            children_left, children_right: per tree (n_nodes,) ints, -1 at leaves; nodes in
                scikit-learn order (children after their parent, root 0).
            feature: per tree (n_nodes,) feature tested (anything at leaves).
            threshold: per tree (n_nodes,) float64 thresholds (``x <= t`` goes left);
                float32 input is taken as already rounded.
            value: per tree (n_nodes, D) or (n_nodes, D, 1) node values (leaves are read).
            n_features: F, number of input columns.
            leaf_dtype: torch.float32 or torch.float16 (or their names) for ``leaf_value``.
            block_depth: levels per block step k >= 1; None picks the smallest number
                of steps with k <= 6 and spreads the depth evenly.
            strategy: "auto", "matmul" or "walk" (see class docstring).
            matmul_max_rows: crossover of the "auto" strategy in rows B * T.
        """
        super().__init__()
        dtype = _check_leaf_dtype(leaf_dtype)
        for key, arg in (("strategy", strategy), ("n_features", n_features), ("matmul_max_rows", matmul_max_rows),
                         ("block_depth", block_depth)):
            _check(key, arg)
        trees = _as_trees(children_left, children_right, feature, threshold, value, int(n_features))
        layout = _build_layout(trees, block_depth, DEFAULT_MAX_BLOCK_DEPTH)
        self._set_buffers(layout, dtype, int(n_features))
        self._set_attributes(strategy, matmul_max_rows)

    def _set_buffers(self, layout: dict, dtype: torch.dtype, n_features: int) -> None:
        values = layout["leaf_value"]
        if dtype == torch.float16 and values.size and np.abs(values).max() > FLOAT16_MAX:
            raise ForestError(
                f"leaf_dtype=float16 cannot hold leaf values up to {np.abs(values).max():.3g} (max {FLOAT16_MAX})"
            )
        layout = dict(layout)
        n_trees = layout["root_row"].shape[0]
        layout["tree_weight"] = np.full((1, n_trees), 1.0 / n_trees, dtype=np.float32)
        layout["meta"] = np.array([n_features, values.shape[1], layout["block_depth"], layout["n_steps"],
                                   layout["max_depth"]], dtype=np.int64)
        for name in _BUFFERS[:-1]:
            self.register_buffer(name, torch.from_numpy(np.ascontiguousarray(layout[name])))
        self.register_buffer("leaf_value", torch.from_numpy(values).to(dtype))

    def _set_attributes(self, strategy: str, matmul_max_rows: int) -> None:
        """Plain int/str attributes (TorchScript constants of the forward) from the ``meta`` buffer."""
        _check("strategy", strategy)
        _check("matmul_max_rows", matmul_max_rows)
        meta = [int(v) for v in self.meta.tolist()]
        self.n_features, self.out_dim, self.block_depth, self.n_steps, self.max_depth_ = meta
        self.n_trees = int(self.root_row.shape[0])
        self.strategy = strategy
        self.mode = _STRATEGIES.index(strategy)
        self.matmul_max_rows = int(matmul_max_rows)

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_sklearn(
        cls,
        estimator: Any,
        *,
        leaf_dtype: Union[torch.dtype, str] = torch.float32,
        block_depth: Optional[int] = None,
        strategy: str = "auto",
        matmul_max_rows: int = DEFAULT_MATMUL_MAX_ROWS,
    ) -> "FlatForest":
        """Convert a fitted ``RandomForestRegressor``, ``ExtraTreesRegressor`` or single tree regressor.

        Args:
            estimator: fitted scikit-learn regressor (forest or ``DecisionTreeRegressor``/``ExtraTreeRegressor``).
            leaf_dtype, block_depth, strategy, matmul_max_rows: as in the constructor.

        Returns:
            FlatForest whose forward matches ``estimator.predict`` (shape (B, D), also for D = 1).
        """
        from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor
        from sklearn.tree import DecisionTreeRegressor

        # only estimators whose predict is the plain mean of their trees' leaf values
        if isinstance(estimator, (RandomForestRegressor, ExtraTreesRegressor)):
            members = list(getattr(estimator, "estimators_", []))
        elif isinstance(estimator, DecisionTreeRegressor):
            members = [estimator] if hasattr(estimator, "tree_") else []
        else:
            raise TypeError(f"expected a RandomForestRegressor, ExtraTreesRegressor or DecisionTreeRegressor, "
                            f"got {type(estimator).__name__}")
        if not members:
            raise TypeError(f"{type(estimator).__name__} is not fitted")
        ts = [m.tree_ for m in members]
        return cls(
            [t.children_left for t in ts],
            [t.children_right for t in ts],
            [t.feature for t in ts],
            [t.threshold for t in ts],
            [t.value for t in ts],
            int(estimator.n_features_in_),
            leaf_dtype=leaf_dtype,
            block_depth=block_depth,
            strategy=strategy,
            matmul_max_rows=matmul_max_rows,
        )

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Tensor], prefix: str = "", *, strategy: str = "auto",
                        matmul_max_rows: int = DEFAULT_MATMUL_MAX_ROWS) -> "FlatForest":
        """Rebuild a forest from ``state_dict()`` tensors (e.g. loaded with ``weights_only=True``).

        Args:
            state: mapping holding this forest's buffers under ``prefix``.
            prefix: key prefix, e.g. ``"stages.3.regressor."``.

        Returns:
            FlatForest with exactly those buffers (no re-fit, no conversion).
        """
        missing = [n for n in _BUFFERS if prefix + n not in state]
        if missing:
            raise ForestError(f"state dict lacks FlatForest buffers {missing} under prefix {prefix!r}")
        self = cls.__new__(cls)
        nn.Module.__init__(self)
        for n in _BUFFERS:
            self.register_buffer(n, state[prefix + n].detach().clone(memory_format=torch.contiguous_format))
        if self.leaf_value.dtype not in (torch.float32, torch.float16):
            raise ForestError(f"leaf_value dtype {self.leaf_value.dtype}: expected float32 or float16")
        if self.meta.numel() != 5:
            raise ForestError(f"meta buffer: expected 5 ints, got {self.meta.tolist()}")
        self._set_attributes(strategy, matmul_max_rows)
        s = 1 << self.block_depth
        shapes_ok = (
            tuple(self.score.shape) == (s, s)
            and self.blk_feature.shape == self.blk_threshold.shape == self.blk_exit.shape
            and self.blk_feature.shape[1:] == (s,)
            and tuple(self.root_feature.shape) == tuple(self.root_threshold.shape) == (self.n_trees, s)
            and self.node_count.shape[0] == self.n_trees == self.children_left.shape[0]
            and self.leaf_value.dim() == 2 and self.leaf_value.shape[1] == self.out_dim
            and tuple(self.tree_weight.shape) == (1, self.n_trees)
        )
        if not shapes_ok:
            raise ForestError(f"state dict under prefix {prefix!r}: FlatForest buffer shapes are inconsistent "
                              f"(block_depth={self.block_depth}, n_trees={self.n_trees}, out_dim={self.out_dim})")
        return self

    def checkpoint_meta(self) -> dict:
        """JSON-able keywords that ``from_state_dict`` needs besides the tensors."""
        return {"strategy": self.strategy, "matmul_max_rows": self.matmul_max_rows}

    # ------------------------------------------------------------------ evaluation

    def forward(self, x: Tensor) -> Tensor:
        """Average of the trees' leaf values, like ``predict``.

        Args:
            x: (B, F) float32 features (other float dtypes are cast to float32 first,
                as scikit-learn does). Must not contain NaN.

        Returns:
            (B, D) float32 predictions.
        """
        ids = self.leaf_ids(x)
        values = self.leaf_value.index_select(0, ids)
        if values.dtype != torch.float32:
            values = values.to(torch.float32)
        if x.size(0) == 1:
            # a (1, T) @ (T, D) product: one op, where a mean reduction costs several microseconds
            return torch.mm(self.tree_weight, values)
        return values.view(x.size(0), self.n_trees, self.out_dim).mean(1)

    @torch.jit.export
    @torch.jit.unused
    def scale_outputs_(self, scale: Tensor) -> "FlatForest":
        """Multiply every output column by ``scale`` (D,) in place (a fit on rescaled targets)."""
        with torch.no_grad():
            self.leaf_value.mul_(scale.to(self.leaf_value.dtype)[None, :])
        return self

    def leaf_ids(self, x: Tensor) -> Tensor:
        """Row of ``leaf_value`` reached in every tree.

        Args:
            x: (B, F) features.

        Returns:
            (B * T,) int leaf ids, sample-major (``view(B, T)`` gives per-tree ids).
        """
        if x.dim() != 2 or x.size(1) != self.n_features:
            raise ValueError("FlatForest input: expected (B, {}) features, got shape {}".format(
                self.n_features, x.shape))
        if x.dtype != torch.float32:
            x = x.to(torch.float32)
        b = x.size(0)
        if self.n_steps == 0:
            return self.root_row.repeat(b)
        use_matmul = self.mode == 1 or (self.mode == 0 and b * self.n_trees <= self.matmul_max_rows)
        if use_matmul:
            return block_leaf_ids_matmul(x, self.blk_feature, self.blk_threshold, self.blk_exit, self.root_row,
                                         self.root_feature, self.root_threshold, self.score, self.n_steps)
        return block_leaf_ids_walk(x, self.blk_feature, self.blk_threshold, self.blk_exit, self.root_row,
                                   self.block_depth, self.n_steps)

    @torch.jit.export
    def leaf_nodes(self, x: Tensor) -> Tensor:
        """Leaf node index in every tree, like scikit-learn's ``apply`` (``nn.Module.apply`` keeps its meaning).

        Args:
            x: (B, F) features.

        Returns:
            (B, T) int64 node indices (scikit-learn's numbering within each tree).
        """
        ids = self.leaf_ids(x)
        return self.leaf_node.index_select(0, ids).view(x.size(0), self.n_trees).long()

    @torch.jit.export
    def used_features(self) -> Tensor:
        """Sorted unique indices of the features some node tests: (n_used,) int64."""
        return torch.unique(self.feature[self.feature >= 0]).long()

    # ------------------------------------------------------------------ feature selection

    def remap_features(self, mapping: Union[Tensor, np.ndarray, Sequence[int]], n_features: Optional[int] = None
                       ) -> "FlatForest":
        """A forest reading features at new column indices.

        Args:
            mapping: (n_features,) new column of each old feature, -1 for a dropped one;
                every used feature must be kept.
            n_features: width of the new input (default ``max(mapping) + 1``).

        Returns:
            New FlatForest with ``new(x_new) == self(x_old)`` where ``x_new[:, mapping[j]] = x_old[:, j]``.
        """
        m = torch.as_tensor(mapping).long().cpu().numpy()
        if m.ndim != 1 or m.shape[0] != self.n_features:
            raise ForestError(f"mapping: expected shape ({self.n_features},), got {tuple(m.shape)}")
        used = self.used_features().cpu().numpy()
        dropped = used[m[used] < 0]
        if dropped.size:
            raise ForestError(f"mapping drops features the trees test: {dropped[:10].tolist()}")
        width = int(m.max()) + 1 if n_features is None else int(n_features)
        _check("n_features", width)
        if m.max() >= width:
            raise ForestError(f"mapping: new index {int(m.max())} >= n_features={width}")
        trees = self._trees_from_buffers()
        trees.feature = [np.where(f >= 0, m[np.maximum(f, 0)], -2) for f in trees.feature]
        new = self._rebuilt(trees, width)
        return new

    def select_features(self, features: Optional[Union[Tensor, np.ndarray, Sequence[int]]] = None) -> "FlatForest":
        """A forest reading only the given columns, in the given order.

        Args:
            features: (n_sel,) old column indices; default ``used_features()``. Must contain
                every used feature.

        Returns:
            New FlatForest with ``new(x[:, features]) == self(x)``.
        """
        sel = self.used_features() if features is None else torch.as_tensor(features).long().cpu()
        if sel.dim() != 1 or sel.numel() == 0:
            raise ForestError(f"features: expected a non-empty 1-D index list, got shape {tuple(sel.shape)}")
        if int(sel.min()) < 0 or int(sel.max()) >= self.n_features:
            raise ForestError(f"features: indices must lie in [0, {self.n_features}), got {sel.min()}..{sel.max()}")
        if torch.unique(sel).numel() != sel.numel():
            raise ForestError("features: indices must be unique")
        mapping = torch.full((self.n_features,), -1, dtype=torch.long)
        mapping[sel] = torch.arange(sel.numel())
        return self.remap_features(mapping, n_features=int(sel.numel()))

    def _rebuilt(self, trees: _Trees, n_features: int) -> "FlatForest":
        layout = _build_layout(trees, self.block_depth, DEFAULT_MAX_BLOCK_DEPTH)
        new = FlatForest.__new__(FlatForest)
        nn.Module.__init__(new)
        new._set_buffers(layout, self.leaf_value.dtype, n_features)
        new._set_attributes(self.strategy, self.matmul_max_rows)
        return new

    def _trees_from_buffers(self) -> _Trees:
        """Per-tree scikit-learn arrays (children -1 at leaves) recovered from the padded buffers."""
        out = _Trees([], [], [], [], [])
        values = self.leaf_value.float().cpu().numpy()
        for t in range(self.n_trees):
            n = int(self.node_count[t])
            leaf = self.node_leaf[t, :n].cpu().numpy()
            is_leaf = leaf >= 0
            out.left.append(np.where(is_leaf, -1, self.children_left[t, :n].cpu().numpy()).astype(np.int64))
            out.right.append(np.where(is_leaf, -1, self.children_right[t, :n].cpu().numpy()).astype(np.int64))
            out.feature.append(self.feature[t, :n].cpu().numpy().astype(np.int64))
            out.threshold.append(self.threshold[t, :n].cpu().numpy().astype(np.float32))
            v = np.zeros((n, self.out_dim), dtype=np.float32)
            v[is_leaf] = values[leaf[is_leaf]]
            out.value.append(v)
        return out

    def extra_repr(self) -> str:
        return (f"n_trees={self.n_trees}, n_features={self.n_features}, out_dim={self.out_dim}, "
                f"max_depth_={self.max_depth_}, block_depth={self.block_depth}, n_steps={self.n_steps}, "
                f"leaf_dtype={self.leaf_value.dtype}, strategy={self.strategy!r}")


# --------------------------------------------------------------------------- fitting


def fit_forest(
    X: Union[np.ndarray, Tensor],
    Y: Union[np.ndarray, Tensor],
    *,
    kind: str = "random",
    n_trees: int = 16,
    max_depth: Optional[int] = 15,
    max_features: Union[float, int, str, None] = 1.0,
    min_samples_leaf: Union[int, float] = 1,
    bootstrap: Optional[bool] = None,
    max_samples: Union[float, int, None] = None,
    n_jobs: Optional[int] = 1,
    seed: int = 0,
    leaf_dtype: Union[torch.dtype, str] = torch.float32,
    block_depth: Optional[int] = None,
    return_oob: bool = False,
) -> Union[FlatForest, Tuple[FlatForest, Tensor]]:
    """Fit scikit-learn's multi-output forest and convert it to a ``FlatForest``.

    A thin wrapper of scikit-learn: its defaults are scikit-learn's own (all features,
    leaves of one sample), so that it fits what the same call of the estimator fits.
    The cascade's learner is ``ForestLearner``, whose defaults are conf/learner/forest.yaml.
    The ranges of every argument are ``config.constraints.FOREST``.

    Args:
        X: (N, F) float32 features (finite).
        Y: (N, D) float32 targets (finite).
        kind: "random" (``RandomForestRegressor``) or "extra" (``ExtraTreesRegressor``).
        n_trees: number of trees >= 1.
        max_depth: maximum depth >= 1, or None for unbounded.
        max_features: features tried per split: fraction in (0, 1], count >= 1, "sqrt", "log2"
            or None (all).
        min_samples_leaf: minimum samples per leaf, int >= 1 or fraction in (0, 0.5].
        bootstrap: draw a bootstrap sample per tree; None = scikit-learn's default for the
            kind (True for "random", False for "extra").
        max_samples: bootstrap sample size, fraction in (0, 1] or count >= 1; None = N.
            Only with bootstrap.
        n_jobs: parallel tree fits (scikit-learn's n_jobs; the result does not depend on it).
        seed: random_state; the same seed gives identical buffers.
        leaf_dtype: torch.float32 or torch.float16 (or their names) for the leaf values.
        block_depth: see ``FlatForest``.
        return_oob: also return the out-of-bag predictions of the training rows
            (``oob_predictions``); needs bootstrap.

    Returns:
        The fitted FlatForest (``forward`` (B, F) -> (B, D)), and with ``return_oob``
        the (N, D) float32 out-of-bag predictions.
    """
    params = dict(kind=kind, n_trees=n_trees, max_depth=max_depth, max_features=max_features,
                  min_samples_leaf=min_samples_leaf, bootstrap=bootstrap, max_samples=max_samples, n_jobs=n_jobs,
                  seed=seed, block_depth=block_depth)
    check(FOREST, params, error=_error)
    forest_rules(params, error=_error)
    _check_leaf_dtype(leaf_dtype)
    mf, msl, ms = _native(max_features), _native(min_samples_leaf), _native(max_samples)
    use_bootstrap = (kind == "random") if bootstrap is None else bool(bootstrap)
    x = _as_matrix("X", X)
    y = _as_matrix("Y", Y)
    if x.shape[0] != y.shape[0]:
        raise ForestError(f"X and Y: expected the same number of rows, got {x.shape[0]} and {y.shape[0]}")
    if x.shape[0] < 1 or x.shape[1] < 1 or y.shape[1] < 1:
        raise ForestError(f"X (N, F) and Y (N, D) must be non-empty, got {x.shape} and {y.shape}")
    if isinstance(mf, int) and mf > x.shape[1]:
        raise ForestError(f"max_features={mf} exceeds the {x.shape[1]} columns of X")

    from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor

    cls = RandomForestRegressor if kind == "random" else ExtraTreesRegressor
    est = cls(
        n_estimators=int(n_trees),
        max_depth=None if max_depth is None else int(max_depth),
        max_features=mf,
        min_samples_leaf=msl,
        bootstrap=use_bootstrap,
        max_samples=ms,
        n_jobs=n_jobs,
        random_state=int(seed),
    )
    est.fit(x, y)
    flat = FlatForest.from_sklearn(est, leaf_dtype=leaf_dtype, block_depth=block_depth)
    if not return_oob:
        return flat
    if not use_bootstrap:
        raise ForestError(f"out-of-bag predictions need bootstrap=True (kind={kind!r}, bootstrap={bootstrap!r})")
    return flat, torch.from_numpy(oob_predictions(est, x)).float()


def oob_predictions(estimator: Any, X: np.ndarray) -> np.ndarray:
    """Each training row predicted by only the trees whose bootstrap sample left it out.

    This is what the forest does on frames it has not seen, so a cascade that moves its
    training poses with these predictions keeps them distributed like the test poses
    (in-sample predictions of deep trees are nearly exact and would not be). A row that
    every tree drew (probability ``0.632**n_trees``) gets the full forest's prediction.

    Args:
        estimator: a fitted bootstrap ``RandomForestRegressor`` / ``ExtraTreesRegressor``.
        X: (N, F) float32, the rows it was fitted on, in the same order.

    Returns:
        (N, D) float64.
    """
    n = X.shape[0]
    total = np.zeros((n, estimator.n_outputs_))
    count = np.zeros(n)
    for tree, inbag in zip(estimator.estimators_, estimator.estimators_samples_):
        out = np.ones(n, dtype=bool)
        out[inbag] = False
        total[out] += tree.predict(X[out]).reshape(-1, estimator.n_outputs_)
        count[out] += 1
    never = count == 0
    if never.any():
        total[never] = estimator.predict(X[never]).reshape(-1, estimator.n_outputs_)
        count[never] = 1
    return total / count[:, None]


def _default(name: str) -> Any:
    """A field whose default is `learner.<name>` of conf/learner/forest.yaml."""
    return field(default_factory=lambda: learner_defaults("forest")[name])


@dataclass
class ForestLearner:
    """Hydra-buildable learner (``_target_: cascade_torch.learners.forest.ForestLearner``).

    Fields are ``fit_forest``'s keywords; ``fit(X, Y)`` returns the StageRegressor.
    Every default is the value in conf/learner/forest.yaml (the paper's 16 trees of
    depth 15), so ``ForestLearner()`` is the learner of a plain ``python -m
    cascade_torch.train``; the ranges are ``config.constraints.FOREST``.
    """

    kind: str = _default("kind")
    n_trees: int = _default("n_trees")
    max_depth: Optional[int] = _default("max_depth")
    max_features: Union[float, int, str, None] = _default("max_features")
    min_samples_leaf: Union[int, float] = _default("min_samples_leaf")
    bootstrap: Optional[bool] = _default("bootstrap")
    max_samples: Union[float, int, None] = _default("max_samples")
    n_jobs: Optional[int] = _default("n_jobs")
    seed: int = _default("seed")
    leaf_dtype: str = _default("leaf_dtype")
    block_depth: Optional[int] = _default("block_depth")

    def __post_init__(self) -> None:
        # validate eagerly so a bad config fails when it is built, not after hours of data prep
        values = asdict(self)
        check(FOREST, values, error=_error)
        forest_rules(values, error=_error)

    def fit(self, X: Union[np.ndarray, Tensor], Y: Union[np.ndarray, Tensor], seed: Optional[int] = None
            ) -> FlatForest:
        """Fit on (N, F) features and (N, D) targets; ``seed`` overrides the configured seed (e.g. per stage)."""
        return self._fit(X, Y, seed, False)

    def fit_oob(self, X: Union[np.ndarray, Tensor], Y: Union[np.ndarray, Tensor], seed: Optional[int] = None
                ) -> Tuple[FlatForest, Tensor]:
        """Like ``fit``, plus the (N, D) out-of-bag predictions of the rows of X (see ``oob_predictions``)."""
        return self._fit(X, Y, seed, True)

    def _fit(self, X: Union[np.ndarray, Tensor], Y: Union[np.ndarray, Tensor], seed: Optional[int],
             return_oob: bool) -> Any:
        return fit_forest(
            X, Y, kind=self.kind, n_trees=self.n_trees, max_depth=self.max_depth, max_features=self.max_features,
            min_samples_leaf=self.min_samples_leaf, bootstrap=self.bootstrap, max_samples=self.max_samples,
            n_jobs=self.n_jobs, seed=self.seed if seed is None else seed, leaf_dtype=self.leaf_dtype,
            block_depth=self.block_depth, return_oob=return_oob,
        )


# --------------------------------------------------------------------------- validation


def _error(key: str, message: str) -> ForestError:
    return ForestError(f"{key}: {message}")


def _check(key: str, value: Any) -> Any:
    """`value` of FlatForest argument `key` if `config.constraints.FLAT_FOREST` accepts it, else ForestError."""
    return check_value(key, value, FLAT_FOREST[key], _error)


def _native(value: Any) -> Any:
    """A NumPy scalar as the Python int / float scikit-learn is documented with."""
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def _check_leaf_dtype(value: Any) -> torch.dtype:
    check_value("leaf_dtype", value, FOREST["leaf_dtype"], _error)
    return LEAF_DTYPES.get(value, value) if isinstance(value, str) else value


def _as_matrix(key: str, a: Union[np.ndarray, Tensor]) -> np.ndarray:
    if isinstance(a, Tensor):
        a = a.detach().cpu().numpy()
    a = np.asarray(a)
    if a.ndim != 2:
        raise ForestError(f"{key}: expected a 2-D (N, *) array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise ForestError(f"{key}: expected a numeric array, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ForestError(f"{key}: expected finite values, got {a[tuple(bad)]} at {tuple(int(i) for i in bad)}")
    return a


def _as_trees(left: Sequence[np.ndarray], right: Sequence[np.ndarray], feature: Sequence[np.ndarray],
              threshold: Sequence[np.ndarray], value: Sequence[np.ndarray], n_features: int) -> _Trees:
    """Validate per-tree arrays and normalise dtypes (thresholds rounded down to float32)."""
    n = len(left)
    if n == 0 or not (len(right) == len(feature) == len(threshold) == len(value) == n):
        raise ForestError(f"tree arrays: expected the same non-zero number of trees, got "
                          f"{[len(left), len(right), len(feature), len(threshold), len(value)]}")
    out = _Trees([], [], [], [], [])
    out_dim = None
    for t in range(n):
        l = np.asarray(left[t], dtype=np.int64)
        r = np.asarray(right[t], dtype=np.int64)
        f = np.asarray(feature[t], dtype=np.int64)
        th = np.asarray(threshold[t])
        v = np.asarray(value[t], dtype=np.float64)
        if v.ndim == 3 and v.shape[2] == 1:
            v = v[:, :, 0]
        nn_ = l.shape[0]
        if v.ndim != 2 or v.shape[0] != nn_ or not (r.shape == f.shape == th.shape == (nn_,)) or nn_ == 0:
            raise ForestError(f"tree {t}: inconsistent array shapes left {l.shape} right {r.shape} feature {f.shape} "
                              f"threshold {th.shape} value {v.shape}")
        if out_dim is None:
            out_dim = v.shape[1]
        elif v.shape[1] != out_dim:
            raise ForestError(f"tree {t}: {v.shape[1]} outputs, tree 0 has {out_dim}")
        leaf = l < 0
        if np.any((r < 0) != leaf):
            raise ForestError(f"tree {t}: children_left and children_right disagree on which nodes are leaves")
        inner = ~leaf
        if np.any(l[inner] >= nn_) or np.any(r[inner] >= nn_) or np.any(l[inner] <= np.nonzero(inner)[0]) \
                or np.any(r[inner] <= np.nonzero(inner)[0]):
            raise ForestError(f"tree {t}: children must be later nodes of the same tree (scikit-learn order)")
        if np.any(f[inner] < 0) or np.any(f[inner] >= n_features):
            raise ForestError(f"tree {t}: split features must lie in [0, {n_features})")
        th32 = th.astype(np.float32) if th.dtype == np.float32 else floor_to_float32(th)
        if np.any(np.isnan(th32[inner])):
            raise ForestError(f"tree {t}: NaN split threshold")
        if not np.isfinite(v[leaf]).all():
            raise ForestError(f"tree {t}: non-finite leaf values")
        out.left.append(l)
        out.right.append(r)
        out.feature.append(np.where(leaf, -2, f))
        out.threshold.append(th32)
        out.value.append(v)
    return out
