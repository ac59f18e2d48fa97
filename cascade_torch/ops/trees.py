"""Decision-tree tables and their traversals: one layout for the eager forest and the runtime.

A fitted forest (scikit-learn's per-tree arrays: ``children_left``/``children_right``
with -1 at leaves, ``feature``, ``threshold``, ``value``) is turned by
``build_tree_tables`` into one ``TreeTables`` record that holds two views of the same
trees:

- the *node tables*: scikit-learn's arrays padded to ``(n_trees, max_nodes)``, leaves
  and padding pointing to themselves, walked one tree level per step by
  ``node_walk_leaf_nodes`` (the plain gather walk: simplest, one step per level);
- the *block tables*: every tree cut into complete subtrees ("blocks") of ``k``
  levels, so a forest of depth ``D`` is traversed in ``ceil(D / k)`` steps for all
  trees and samples at once. Each block row holds ``S = 2**k`` slots: slot 0 is an
  always-true test (threshold +inf, the offset row of the path-score matrix), slots
  ``1..S-1`` the block's nodes in 1-based heap order (children of ``h``: ``2h``,
  ``2h + 1``), and ``blk_exit`` the next row for each of the ``S`` exits. Leaves met
  before the last step own an absorbing row (every exit points back to it), so every
  path takes exactly ``n_steps`` steps with no clamping, and their row id is their
  leaf id.

Two strategies traverse the block tables and give the same leaf ids:
``block_leaf_ids_matmul`` tests every node of the current block at once and finds
the exit with one small matmul and an argmax (fewest TorchScript ops: small batches,
where every op costs microseconds whatever its size), ``block_leaf_ids_walk`` descends
one level at a time (least work per sample: large batches). ``use_block_matmul`` picks
one by the number of (sample, tree) rows, like hummingbird's choice by batch and depth;
``block_leaf_ids`` dispatches.

A sample goes left at a node when ``x <= threshold`` (scikit-learn's rule; NaN goes
right). Thresholds are float32 rounded down from scikit-learn's float64 by
``floor_to_float32``, which makes the float32 comparison exact.
"""

from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "ForestError",
    "TreeArrays",
    "TreeTables",
    "DEFAULT_MAX_BLOCK_DEPTH",
    "DEFAULT_MATMUL_MAX_ROWS",
    "floor_to_float32",
    "tree_depths",
    "path_score_matrix",
    "build_tree_tables",
    "use_block_matmul",
    "block_leaf_ids_matmul",
    "block_leaf_ids_walk",
    "block_leaf_ids",
    "node_walk_leaf_nodes",
    "soft_path_matrix",
    "soft_leaf_weights",
]

# Largest block depth chosen automatically: a block of k levels costs a
# (rows, 2**k) @ (2**k, 2**k) matmul per step, cheap up to k = 6 at batch 1.
DEFAULT_MAX_BLOCK_DEPTH = 6
# Rows (batch * n_trees) up to which testing all nodes of a block beats the level
# walk; measured with tools/bench_forest.py.
DEFAULT_MATMUL_MAX_ROWS = 256


class ForestError(ValueError):
    """A forest argument or input is invalid; the message names the key, the value and what was expected."""


# --------------------------------------------------------------------------- tables (numpy, build time)


def floor_to_float32(threshold: np.ndarray) -> np.ndarray:
    """Round float64 thresholds down to the largest float32 not above them.

    scikit-learn compares a float32 feature value ``x`` with a float64 threshold
    ``t``; for float32 ``x``, ``x <= t`` holds exactly when ``x <= floor32(t)``, so
    the comparison can be done in float32 without error.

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


def tree_depths(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Depth of every node of one tree (root 0), level by level.

    Args:
        left, right: (n,) int children, -1 at leaves.

    Returns:
        (n,) int64 depths; a node not reachable from the root gets 0 (it is laid out
        as a tree of its own and never visited).

    Raises:
        ForestError: a node is reached twice (the arrays are not a tree).
    """
    n = left.shape[0]
    depth = np.zeros(n, dtype=np.int64)
    seen = np.zeros(n, dtype=bool)
    frontier = np.zeros(1, dtype=np.int64)
    d = 0
    while frontier.size:
        if seen[frontier].any() or np.unique(frontier).size != frontier.size:
            raise ForestError("tree arrays are not a tree: a node is reached twice")
        seen[frontier] = True
        depth[frontier] = d
        inner = frontier[left[frontier] >= 0]
        frontier = np.concatenate([left[inner], right[inner]])
        d += 1
    return depth


def path_score_matrix(k: int) -> np.ndarray:
    """(2**k, 2**k) float32 matrix that turns a block's test bits into per-exit path scores.

    With ``bit = (x <= t)`` (1 = go left) in slots 1..2**k-1 and 1 in slot 0,
    ``bits @ M`` counts, for every exit, the nodes on its path whose test agrees
    with the path: exactly ``k`` for the exit reached, at most ``k - 1`` for any
    other, so ``argmax`` picks the exit. Exit e is heap position ``2**k + e``.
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
class TreeArrays:
    """scikit-learn's arrays of every tree, one entry per tree.

    Attributes:
        left, right: (n_nodes,) int64 children, -1 at leaves; children come after
            their parent, root 0.
        feature: (n_nodes,) int64 feature tested, -2 at leaves.
        threshold: (n_nodes,) float32 thresholds (``x <= t`` goes left), already
            rounded down (``floor_to_float32``).
        value: (n_nodes, D) float64 or float32 node values (leaf rows are read).
    """

    left: List[np.ndarray]
    right: List[np.ndarray]
    feature: List[np.ndarray]
    threshold: List[np.ndarray]
    value: List[np.ndarray]

    @property
    def n_trees(self) -> int:
        return len(self.left)

    def used_features(self) -> np.ndarray:
        """Sorted unique features tested by some internal node: (n_used,) int64."""
        parts = [f[l >= 0] for f, l in zip(self.feature, self.left)]
        return np.unique(np.concatenate(parts + [np.zeros(0, dtype=np.int64)]).astype(np.int64))


@dataclass
class TreeTables:
    """The node and block tables of a forest (numpy arrays; names are FlatForest's buffer names).

    Node tables, ``(T, M)`` with M the largest node count: ``children_left``,
    ``children_right`` (int32, leaves and padding point to themselves), ``feature``
    (int32, -2 at leaves), ``threshold`` (float32, -2 at leaves), ``node_count`` (T,)
    int32, ``node_leaf`` (T, M) int32 leaf id of a leaf node, -1 elsewhere.
    Block tables: ``blk_feature`` (R, S) int32, ``blk_threshold`` (R, S) float32
    (+inf in slot 0 and padding), ``blk_exit`` (R, S) int32, ``root_row`` (T,) int64,
    ``root_feature``/``root_threshold`` (T, S) = the root rows, ``score`` (S, S)
    float32 (``path_score_matrix``). Leaves: ``leaf_value`` (n_leaves, D) float64,
    ``leaf_node`` (n_leaves,) int32 node index of each leaf id, ``leaf_tree``
    (n_leaves,) int64 tree of each leaf id. ``block_depth`` k (S = 2**k), ``n_steps``
    block steps per path (0: every tree is a single leaf), ``max_depth``.
    """

    children_left: np.ndarray
    children_right: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    node_count: np.ndarray
    node_leaf: np.ndarray
    leaf_value: np.ndarray
    leaf_node: np.ndarray
    leaf_tree: np.ndarray
    blk_feature: np.ndarray
    blk_threshold: np.ndarray
    blk_exit: np.ndarray
    root_row: np.ndarray
    root_feature: np.ndarray
    root_threshold: np.ndarray
    score: np.ndarray
    block_depth: int
    n_steps: int
    max_depth: int

    @property
    def n_trees(self) -> int:
        return int(self.root_row.shape[0])

    def block_tensors(self) -> Dict[str, Tensor]:
        """The block tables as contiguous tensors (what the traversal kernels read)."""
        names = ("blk_feature", "blk_threshold", "blk_exit", "root_row", "root_feature", "root_threshold", "score")
        return {n: torch.from_numpy(np.ascontiguousarray(getattr(self, n))) for n in names}


def _block_shape(max_depth: int, block_depth: Optional[int], max_block_depth: int) -> tuple:
    """(k, n_steps): the fewest steps with k <= max_block_depth, depth spread evenly; or k given."""
    if max_depth == 0:
        return 1, 0
    if block_depth is None:
        n_steps = -(-max_depth // max_block_depth)
        return -(-max_depth // n_steps), n_steps
    k = int(block_depth)
    if k < 1:
        raise ForestError(f"block_depth: expected an int >= 1, got {block_depth!r}")
    return k, -(-max_depth // k)


def build_tree_tables(trees: TreeArrays, block_depth: Optional[int] = None,
                      max_block_depth: int = DEFAULT_MAX_BLOCK_DEPTH) -> TreeTables:
    """Turn per-tree scikit-learn arrays into the padded node tables plus the block tables.

    Leaf ids: every leaf gets a row of ``leaf_value``. Leaves reached before the last
    step must survive the remaining steps, so they also get an absorbing block row
    (all exits point back to itself); these come first so that their row id equals
    their leaf id. Real blocks follow, tree by tree.

    Args:
        trees: validated arrays (``TreeArrays``).
        block_depth: levels per block k >= 1; None picks the fewest steps with
            ``k <= max_block_depth`` and spreads the depth evenly over them.
        max_block_depth: the automatic choice's largest k.

    Returns:
        The ``TreeTables``.

    Raises:
        ForestError: the block layout would need slot ids of 2**31 or more, or the
        arrays are not trees.
    """
    n_trees = trees.n_trees
    depths = [tree_depths(l, r) for l, r in zip(trees.left, trees.right)]
    max_depth = int(max(int(d.max()) for d in depths))
    k, n_steps = _block_shape(max_depth, block_depth, max_block_depth)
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
    leaf_tree = np.zeros(n_leaves, dtype=np.int64)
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
        leaf_tree[lid[leaves]] = t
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

    return TreeTables(
        children_left=pad_left,
        children_right=pad_right,
        feature=pad_feature,
        threshold=pad_threshold,
        node_count=np.array([l.shape[0] for l in trees.left], dtype=np.int32),
        node_leaf=node_leaf,
        leaf_value=leaf_value,
        leaf_node=leaf_node,
        leaf_tree=leaf_tree,
        blk_feature=blk_feature,
        blk_threshold=blk_threshold,
        blk_exit=blk_exit,
        root_row=root_row,
        root_feature=blk_feature[root_row] if n_steps else np.zeros((n_trees, s), dtype=np.int32),
        root_threshold=blk_threshold[root_row] if n_steps else np.full((n_trees, s), np.inf, dtype=np.float32),
        score=path_score_matrix(k),
        block_depth=k,
        n_steps=n_steps,
        max_depth=max_depth,
    )


def trees_from_node_tables(children_left: Tensor, children_right: Tensor, feature: Tensor, threshold: Tensor,
                           node_count: Tensor, node_leaf: Tensor, leaf_value: Tensor) -> TreeArrays:
    """Per-tree scikit-learn arrays recovered from the padded node tables (inverse of the padding).

    Args:
        children_left, children_right, feature, threshold, node_leaf: (T, M) node tables.
        node_count: (T,) nodes per tree.
        leaf_value: (n_leaves, D) leaf values (any float dtype; read as float32).

    Returns:
        ``TreeArrays`` with float32 values (leaf rows meaningful, 0 elsewhere).
    """
    out = TreeArrays([], [], [], [], [])
    values = leaf_value.float().cpu().numpy()
    for t in range(int(node_count.shape[0])):
        n = int(node_count[t])
        leaf = node_leaf[t, :n].cpu().numpy()
        is_leaf = leaf >= 0
        out.left.append(np.where(is_leaf, -1, children_left[t, :n].cpu().numpy()).astype(np.int64))
        out.right.append(np.where(is_leaf, -1, children_right[t, :n].cpu().numpy()).astype(np.int64))
        out.feature.append(feature[t, :n].cpu().numpy().astype(np.int64))
        out.threshold.append(threshold[t, :n].cpu().numpy().astype(np.float32))
        v = np.zeros((n, values.shape[1]), dtype=np.float32)
        v[is_leaf] = values[leaf[is_leaf]]
        out.value.append(v)
    return out


# --------------------------------------------------------------------------- traversal (TorchScript)


@torch.jit.script
def use_block_matmul(rows: int, max_rows: int) -> bool:
    """Whether ``block_leaf_ids_matmul`` (rather than the level walk) serves ``rows`` = batch * n_trees.

    Testing all ``2**k - 1`` nodes of a block costs ``2**k`` times the comparisons
    of one level but ``k`` times fewer ops; at a few rows the op count dominates.

    Args:
        rows: B * T (sample, tree) pairs of the call.
        max_rows: crossover, e.g. ``DEFAULT_MATMUL_MAX_ROWS``; the runtime passes
            ``small_batch * T`` (a batch-size crossover).
    """
    return rows <= max_rows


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
        blk_feature: (R, S) int32 feature tested in each block slot (S = 2**k).
        blk_threshold: (R, S) float32 thresholds (+inf in padding and slot 0).
        blk_exit: (R, S) int32 next row (or leaf id after the last step) per exit.
        root_row: (T,) int64 first row of every tree.
        root_feature: (T, S) int32, ``blk_feature[root_row]`` (saves two lookups).
        root_threshold: (T, S) float32, ``blk_threshold[root_row]``.
        score: (S, S) float32 path-score matrix of ``path_score_matrix``.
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
    # the root rows are the same for every sample: read the features straight from their columns
    torch.le(x.index_select(1, root_feature.view(-1)).view(b, t, s), root_threshold, out=bits.view(b, t, s))
    ex = torch.mm(bits, score).argmax(1).view(b, t)
    row = torch.take(exits, torch.add(ex, root_row, alpha=s)).view(b * t)
    for _ in range(n_steps - 1):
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

    Args:
        x: (B, F) float32 features.
        blk_feature, blk_threshold, blk_exit, root_row: as ``block_leaf_ids_matmul``.
        block_depth: k, levels per block (S = 2**k slots per row).
        n_steps: number of block steps, >= 1.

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


@torch.jit.script
def block_leaf_ids(
    x: Tensor,
    blk_feature: Tensor,
    blk_threshold: Tensor,
    blk_exit: Tensor,
    root_row: Tensor,
    root_feature: Tensor,
    root_threshold: Tensor,
    score: Tensor,
    block_depth: int,
    n_steps: int,
    use_matmul: bool,
) -> Tensor:
    """Leaf ids of every (sample, tree) by one of the two block strategies (same result).

    Args:
        x: (B, F) float32 features.
        blk_feature ... score: the block tables (see ``block_leaf_ids_matmul``).
        block_depth: k. n_steps: block steps per path (0: every tree is one leaf).
        use_matmul: ``block_leaf_ids_matmul`` if True (see ``use_block_matmul``),
            else ``block_leaf_ids_walk``.

    Returns:
        (B * T,) leaf ids, sample-major (``view(B, T)`` gives per-tree ids).
    """
    if n_steps == 0:
        return root_row.repeat(x.size(0))
    if use_matmul:
        return block_leaf_ids_matmul(x, blk_feature, blk_threshold, blk_exit, root_row, root_feature,
                                     root_threshold, score, n_steps)
    return block_leaf_ids_walk(x, blk_feature, blk_threshold, blk_exit, root_row, block_depth, n_steps)


@torch.jit.script
def node_walk_leaf_nodes(
    x: Tensor,
    children_left: Tensor,
    children_right: Tensor,
    feature: Tensor,
    threshold: Tensor,
    max_depth: int,
) -> Tensor:
    """Leaf node of every tree by the plain gather walk over the node tables, one level per step.

    The reference strategy (``max_depth`` steps of a few gathers): what the block
    strategies must agree with, and a fallback needing no block tables.

    Args:
        x: (B, F) float32 features.
        children_left, children_right: (T, M) int children, leaves and padding pointing to themselves.
        feature: (T, M) int feature tested, negative at leaves.
        threshold: (T, M) float32 thresholds (``x <= t`` goes left).
        max_depth: depth of the deepest leaf (steps to take).

    Returns:
        (B, T) int64 node index (within its tree) of the leaf reached.
    """
    b = x.size(0)
    t = children_left.size(0)
    m = children_left.size(1)
    left = children_left.long().view(-1)
    right = children_right.long().view(-1)
    feat = feature.long().clamp(min=0).view(-1)
    thr = threshold.view(-1)
    offset = (torch.arange(t, device=x.device) * m).view(1, t)
    node = offset.expand(b, t).contiguous()  # flat node index: tree * M + local
    for _ in range(max_depth):
        go_left = x.gather(1, feat.index_select(0, node.view(-1)).view(b, t)) <= thr.index_select(
            0, node.view(-1)).view(b, t)
        node = torch.where(go_left, left.index_select(0, node.view(-1)).view(b, t),
                           right.index_select(0, node.view(-1)).view(b, t)) + offset
    return node - offset


# --------------------------------------------------------------------------- soft routing

# |(x - t) / w| beyond which a soft split counts as decided: keeps 0 * inf out of the path
# matmul where a node always goes left (t = +inf); sigmoid(-60) ~ 1e-26.
SOFT_LOGIT_CLIP = 60.0


def soft_path_matrix(depth: int) -> Tensor:
    """(2**d, d) long: for every leaf of a complete tree of depth d, the decision taken at
    each of its ancestors, as an index into ``[left of node 0..I-1, right of node 0..I-1]``
    (I = 2**d - 1; heap order: children of ``h`` are ``2h + 1``, ``2h + 2``; leaf ``k`` is
    node ``I + k``)."""
    I, L = 2 ** depth - 1, 2 ** depth
    m = torch.zeros(L, depth, dtype=torch.long)
    for k in range(L):
        h, level = I + k, depth - 1
        while h > 0:
            parent = (h - 1) // 2
            m[k, level] = parent if h == 2 * parent + 1 else I + parent
            h, level = parent, level - 1
    return m


def soft_leaf_weights(x: Tensor, feature: Tensor, threshold: Tensor, width: Optional[Tensor],
                      paths: Tensor, clip: float = SOFT_LOGIT_CLIP) -> Tensor:
    """Leaf weights of complete soft trees of depth d (heap order, see ``soft_path_matrix``).

    Node ``h`` sends a sample right with probability ``sigmoid(z)``, ``z = (x[f_h] - t_h) /
    w_h``; a leaf's weight is the product of the probabilities along its path, summed in
    log space (``-log sigmoid(z) = softplus(-z)``, ``-log(1 - sigmoid(z)) = softplus(-z) +
    z``) with one gather of the d decisions per leaf, so every row sums to 1 per tree. With
    ``width`` None the routing is hard, scikit-learn's rule (``x <= t`` goes left, NaN
    right): a one-hot weight at the leaf a hard traversal reaches.

    Args:
        x: (B, F) float32 features.
        feature: (T, I) long feature of each node, I = 2**d - 1.
        threshold: (T, I) float32 (+inf: the node always sends left).
        width: (T, I) float32 > 0 routing widths, or None for hard routing.
        paths: (2**d, d) ``soft_path_matrix(d)``.
        clip: bound of ``|z|`` (``SOFT_LOGIT_CLIP``).

    Returns:
        (B, T, 2**d) float32 leaf weights (leaf k is node I + k).
    """
    B = x.shape[0]
    T, I = feature.shape
    L, depth = paths.shape
    xs = x.index_select(1, feature.reshape(-1)).view(B, T, I)
    if width is None:
        leaf = torch.zeros(B, T, 1, dtype=torch.long, device=x.device)
        go = ~(xs <= threshold)
        for _ in range(depth):
            leaf = 2 * leaf + 1 + go.gather(2, leaf).long()
        return torch.zeros(B, T, L, dtype=x.dtype, device=x.device).scatter_(2, leaf - I, 1.0)
    z = ((xs - threshold) / width).clamp(-clip, clip)
    right = torch.nn.functional.softplus(-z)
    nlog = torch.cat((right + z, right), 2).view(B * T, 2 * I)
    return torch.exp(-nlog.index_select(1, paths.reshape(-1)).view(B * T, L, depth).sum(2)).view(B, T, L)
