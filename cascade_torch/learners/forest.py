"""Hard random forests, the paper's weak learner: fitted by scikit-learn, evaluated as flat tensors.

``fit_forest`` fits scikit-learn's multi-output ``RandomForestRegressor`` or
``ExtraTreesRegressor`` and converts it with ``FlatForest.from_sklearn`` into an
``nn.Module`` that scripts with ``torch.jit.script`` and reproduces ``predict``.
The module holds the tree tables of ``ops.trees`` (the same tables and traversal
kernels the runtime packs its fused stages into): scikit-learn's tree arrays,
padded to ``(n_trees, max_nodes)`` with leaves pointing to themselves, and a
derived *block layout* that the hot path uses: every tree is cut into complete
subtrees ("blocks") of ``k`` levels, so a forest of depth ``D`` is traversed in
``ceil(D / k)`` fixed steps for all trees and samples at once. For a small batch
a step tests all ``2**k - 1`` nodes of the current block and resolves the path
with one tiny matmul and an argmax (few TorchScript ops, which is what costs
time at batch 1); for a large batch the same tables are walked one level at a
time (least work per sample). Thresholds are rounded down to the largest float32 not above scikit-learn's
float64 threshold, which makes ``x <= t`` in float32 identical to
scikit-learn's float64 comparison of a float32 input.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor, nn

from ..config.constraints import FLAT_FOREST, FOREST, check, check_value, forest_rules
from ..config.defaults import learner_defaults
from ..ops.trees import (
    DEFAULT_MATMUL_MAX_ROWS,
    DEFAULT_MAX_BLOCK_DEPTH,
    ForestError,
    TreeArrays,
    TreeTables,
    block_leaf_ids,
    block_leaf_ids_matmul,
    block_leaf_ids_walk,
    build_tree_tables,
    floor_to_float32,
    trees_from_node_tables,
    use_block_matmul,
)
from .protocol import ForestTables, register_stage_regressor

__all__ = [
    "ForestError",
    "FlatForest",
    "ForestLearner",
    "fit_forest",
    "oob_predictions",
    "inbag_counts",
    "floor_to_float32",
    "block_leaf_ids_matmul",
    "block_leaf_ids_walk",
]

LEAF_DTYPES = {"float32": torch.float32, "float16": torch.float16}
FLOAT16_MAX = 65504.0


_BUFFERS = ("children_left", "children_right", "feature", "threshold", "node_count", "node_leaf", "leaf_node",
            "blk_feature", "blk_threshold", "blk_exit", "root_row", "root_feature", "root_threshold", "score",
            "tree_weight", "meta", "leaf_value")
_STRATEGIES: Tuple[str, ...] = FLAT_FOREST["strategy"][0].choices  # type: ignore[union-attr]

# the tables and kernels live in ops.trees (shared with the runtime); old private names kept


# --------------------------------------------------------------------------- the module


@register_stage_regressor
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
    block_depth, n_steps, max_depth). The tables are ``ops.trees.TreeTables``; the
    forward runs the kernels of ``ops.trees``. As a stage regressor
    (``learners.protocol``) it hands the runtime its trees through
    ``runtime_tables()``.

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
        self._set_buffers(build_tree_tables(trees, block_depth, DEFAULT_MAX_BLOCK_DEPTH), dtype, int(n_features))
        self._set_attributes(strategy, matmul_max_rows)

    def _set_buffers(self, tables: TreeTables, dtype: torch.dtype, n_features: int) -> None:
        values = tables.leaf_value
        if dtype == torch.float16 and values.size and np.abs(values).max() > FLOAT16_MAX:
            raise ForestError(
                f"leaf_dtype=float16 cannot hold leaf values up to {np.abs(values).max():.3g} (max {FLOAT16_MAX})"
            )
        layout = {name: getattr(tables, name) for name in _BUFFERS[:-3]}
        layout["tree_weight"] = np.full((1, tables.n_trees), 1.0 / tables.n_trees, dtype=np.float32)
        layout["meta"] = np.array([n_features, values.shape[1], tables.block_depth, tables.n_steps,
                                   tables.max_depth], dtype=np.int64)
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

    @classmethod
    def from_checkpoint(cls, tensors: Mapping[str, Tensor], meta: Mapping[str, Any]) -> "FlatForest":
        """Rebuild from a checkpoint's ``state_dict()`` tensors and ``checkpoint_meta()`` (see ``learners.protocol``)."""
        return cls.from_state_dict(tensors, **dict(meta))

    def checkpoint_meta(self) -> dict:
        """JSON-able keywords that ``from_state_dict`` needs besides the tensors."""
        return {"strategy": self.strategy, "matmul_max_rows": self.matmul_max_rows}

    @torch.jit.unused
    def runtime_tables(self) -> ForestTables:
        """The trees for the runtime: per-tree arrays, leaf values as float32, each tree weighted 1 / T."""
        weight = tuple(float(w) for w in self.tree_weight.double().reshape(-1).tolist())
        return ForestTables(self._trees_from_buffers(), weight, self.n_features)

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

    @torch.jit.unused
    def set_leaf_values_(self, values: Tensor) -> "FlatForest":
        """Replace every leaf's value in place (leaves refitted on the forest's partition).

        Args:
            values: (n_leaves, D) in the rows of ``leaf_ids``.
        """
        if tuple(values.shape) != tuple(self.leaf_value.shape):
            raise ValueError(f"leaf values: expected shape {tuple(self.leaf_value.shape)}, got {tuple(values.shape)}")
        with torch.no_grad():
            self.leaf_value.copy_(values.to(self.leaf_value.dtype))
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
        use_matmul = self.mode == 1 or (self.mode == 0 and use_block_matmul(x.size(0) * self.n_trees,
                                                                              self.matmul_max_rows))
        return block_leaf_ids(x, self.blk_feature, self.blk_threshold, self.blk_exit, self.root_row,
                              self.root_feature, self.root_threshold, self.score, self.block_depth, self.n_steps,
                              use_matmul)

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

    def _rebuilt(self, trees: TreeArrays, n_features: int) -> "FlatForest":
        tables = build_tree_tables(trees, self.block_depth, DEFAULT_MAX_BLOCK_DEPTH)
        new = FlatForest.__new__(FlatForest)
        nn.Module.__init__(new)
        new._set_buffers(tables, self.leaf_value.dtype, n_features)
        new._set_attributes(self.strategy, self.matmul_max_rows)
        return new

    def _trees_from_buffers(self) -> TreeArrays:
        """Per-tree scikit-learn arrays (children -1 at leaves) recovered from the padded buffers."""
        return trees_from_node_tables(self.children_left, self.children_right, self.feature, self.threshold,
                                      self.node_count, self.node_leaf, self.leaf_value)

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
    return_inbag: bool = False,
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
        return_inbag: instead, return how often each tree drew each row (``inbag_counts``):
            the partition's sample weights, for leaves refitted on it.

    Returns:
        The fitted FlatForest (``forward`` (B, F) -> (B, D)), and with ``return_oob``
        the (N, D) float32 out-of-bag predictions, with ``return_inbag`` the (N, T)
        int32 in-bag counts.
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
    if return_inbag:
        return flat, torch.from_numpy(inbag_counts(est, x.shape[0]))
    if not return_oob:
        return flat
    if not use_bootstrap:
        raise ForestError(f"out-of-bag predictions need bootstrap=True (kind={kind!r}, bootstrap={bootstrap!r})")
    return flat, torch.from_numpy(oob_predictions(est, x)).float()


def inbag_counts(estimator: Any, n: int) -> np.ndarray:
    """How often each tree's bootstrap drew each of the n training rows (1 everywhere without bootstrap).

    Returns:
        (n, T) int32: the sample weights scikit-learn fitted each tree with.
    """
    T = len(estimator.estimators_)
    if not estimator.bootstrap:
        return np.ones((n, T), dtype=np.int32)
    out = np.zeros((n, T), dtype=np.int32)
    for t, idx in enumerate(estimator.estimators_samples_):
        out[:, t] = np.bincount(idx, minlength=n)
    return out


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
        # the trees' mean in tree order: the estimator's own predict adds its trees up in
        # whatever order its threads finish, which changes the last bits with n_jobs
        xs = X[never]
        full = np.zeros((xs.shape[0], estimator.n_outputs_))
        for tree in estimator.estimators_:
            full += tree.predict(xs).reshape(-1, estimator.n_outputs_)
        total[never] = full / len(estimator.estimators_)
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

    def fit_partition(self, X: Union[np.ndarray, Tensor], Y: Union[np.ndarray, Tensor], seed: Optional[int] = None
                      ) -> Tuple[FlatForest, Tensor]:
        """Like ``fit``, plus the (N, T) int32 in-bag counts of each tree (``inbag_counts``)."""
        return self._fit(X, Y, seed, False, True)

    def _fit(self, X: Union[np.ndarray, Tensor], Y: Union[np.ndarray, Tensor], seed: Optional[int],
             return_oob: bool, return_inbag: bool = False) -> Any:
        return fit_forest(
            X, Y, kind=self.kind, n_trees=self.n_trees, max_depth=self.max_depth, max_features=self.max_features,
            min_samples_leaf=self.min_samples_leaf, bootstrap=self.bootstrap, max_samples=self.max_samples,
            n_jobs=self.n_jobs, seed=self.seed if seed is None else seed, leaf_dtype=self.leaf_dtype,
            block_depth=self.block_depth, return_oob=return_oob, return_inbag=return_inbag,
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
              threshold: Sequence[np.ndarray], value: Sequence[np.ndarray], n_features: int) -> TreeArrays:
    """Validate per-tree arrays and normalise dtypes (thresholds rounded down to float32)."""
    n = len(left)
    if n == 0 or not (len(right) == len(feature) == len(threshold) == len(value) == n):
        raise ForestError(f"tree arrays: expected the same non-zero number of trees, got "
                          f"{[len(left), len(right), len(feature), len(threshold), len(value)]}")
    out = TreeArrays([], [], [], [], [])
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
