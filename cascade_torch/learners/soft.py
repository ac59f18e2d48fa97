"""Soft decision-tree ensembles: weak learners fitted on the stage's joint loss, deployed as hard forests.

``SoftTreeLearner`` fits an ensemble of ``n_trees`` complete soft trees of depth ``depth``
(heap order: node ``h`` has children ``2h + 1`` and ``2h + 2``). Node ``h`` of tree ``t``
sends a sample right with probability ``sigmoid((x[f] - threshold) / (tau * s_f))``
(``ops.trees.soft_leaf_weights``; ``s_f`` the feature's spread over the stage's rows),
a leaf's weight is the product along its path, the ensemble's output the mean over the
trees of the weighted leaf values. Split features stay fixed; thresholds and leaf values
are fitted by Adam on seeded minibatches while ``tau`` falls geometrically from
``tau_start`` to ``tau_end``; the last ``hard_steps`` steps fit only the leaves under hard
routing (``x <= threshold`` goes left, scikit-learn's rule), which is exactly the forest
that is deployed: ``fit`` and ``fit_stage`` return a ``FlatForest``, so checkpoints, the
runtime packer and the export need nothing new.

What is minimised:

- ``fit_stage(X, Y, seed, context)`` (``learners.protocol.StageLearner``, what the cascade
  calls): the stage's joint loss ``sum_i ||J(q_i + dq_i) - J*_i||^2`` through the
  skeleton's forward kinematics, ``dq_i[dofs] = output_scale * T(x_i)``. With
  ``fk_loss="gauss_newton"`` the kinematics are re-linearised at the ensemble's current
  predictions every ``relinearize_every`` steps (one exact FK + analytic Jacobian pass over
  all rows) and Adam steps on the per-frame quadratic model in between: its value and
  gradient equal the exact loss's at every re-linearisation, and a DOF the joints cannot
  see (a straight arm's twist) gets no gradient. ``fk_loss="exact"`` differentiates
  ``skeleton.joints`` itself at every step (slower: 10.4 against 6.2 s for a 2,000-row
  left-arm stage, the same loss).
- ``fit(X, Y, seed)``: the squared error to ``Y`` (a plain soft regression forest).

Warm start (``warm_start: true``): a scikit-learn forest of the same depth is fitted on
``Y`` first (``forest.fit_forest``); its splits and leaf values initialise the soft
trees (a leaf above the full depth becomes a node that always goes left). Without it,
features are drawn uniformly, thresholds are the feature's value at a random row, and
leaves start at zero.

Bagging (``bootstrap: true``; what ``state_update="oob"`` needs): every tree is fitted
alone, as a one-tree ensemble on the stage loss of its own output, over its own seeded
bootstrap sample of the rows (``max_samples`` of them, drawn with replacement): its warm
start, feature spreads, minibatches and re-linearisations see only those rows. The
ensemble is the mean of the trees, as in a random forest, so a row's out-of-bag
prediction (``fit_oob``, ``fit_stage_oob``) is the mean of the trees whose sample missed it
(all trees for a row every sample drew, as ``forest.oob_predictions`` does) and is honest:
no parameter that makes it was fitted on that row. The joint fit is not bagged this way on
purpose: its trees are fitted as a team on the loss of their mean, so a tree that never saw
row i still took its shape from trees that did, and the mean of a few team members is not
the team's prediction (each tree alone is, under bagging). The price: ``n_trees`` separate
re-linearisations over a bootstrap sample each, where the joint fit has one over all rows.

Determinism: the fit runs single-threaded (``torch.set_num_threads(1)`` inside, restored
after), every random draw comes from a generator seeded by ``seed``, and the number of
steps is fixed, so the same inputs give the same forest bits whatever the caller's thread
count.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from ..config.constraints import SOFT_TREES, check, soft_rules
from ..config.defaults import learner_defaults
from ..ops.trees import ForestError, TreeArrays, soft_leaf_weights, soft_path_matrix
from .forest import FlatForest, fit_forest
from .protocol import StageContext

__all__ = ["SoftTreeLearner", "SoftEnsemble", "heap_from_trees", "harden", "oob_mean", "Adam", "single_thread"]

ArrayLike = Union[np.ndarray, Tensor]


# --------------------------------------------------------------------------- the ensemble


@dataclass
class SoftEnsemble:
    """Complete soft trees of one depth, heap order (I = 2**depth - 1 nodes, L = 2**depth leaves).

    Attributes:
        feature: (T, I) long feature tested at each node.
        threshold: (T, I) float32 split thresholds; +inf where a node always goes left.
        leaf: (T, L, D) float32 leaf values.
    """

    feature: Tensor
    threshold: Tensor
    leaf: Tensor

    @property
    def depth(self) -> int:
        return int(round(math.log2(self.leaf.shape[1])))

    def active(self) -> Tensor:
        """(T, I) bool: nodes that really split (finite threshold)."""
        return torch.isfinite(self.threshold)


def heap_from_trees(trees: TreeArrays, depth: int) -> SoftEnsemble:
    """scikit-learn trees of depth <= ``depth`` as complete heap-ordered trees.

    A leaf reached above the full depth becomes a chain of always-left nodes (threshold
    +inf) over copies of its value, so hard routing of the result equals the input.

    Args:
        trees: per-tree arrays (``ops.trees.TreeArrays``), D outputs.
        depth: the complete trees' depth d >= 1.

    Returns:
        ``SoftEnsemble`` with T = ``trees.n_trees``.
    """
    T, I, L = trees.n_trees, 2 ** depth - 1, 2 ** depth
    D = int(trees.value[0].shape[1])
    feature = np.zeros((T, I), dtype=np.int64)
    threshold = np.full((T, I), np.inf, dtype=np.float32)
    leaf = np.zeros((T, L, D), dtype=np.float32)
    for t in range(T):
        left, right, f, th, v = trees.left[t], trees.right[t], trees.feature[t], trees.threshold[t], trees.value[t]
        stack: List[Tuple[int, int, int]] = [(0, 0, 0)]  # (sklearn node, heap node, level)
        while stack:
            n, h, level = stack.pop()
            if level == depth:
                if left[n] >= 0:
                    raise ForestError(f"tree {t} is deeper than depth={depth}")
                leaf[t, h - I] = v[n]
                continue
            if left[n] >= 0:
                feature[t, h], threshold[t, h] = f[n], th[n]
                stack += [(int(left[n]), 2 * h + 1, level + 1), (int(right[n]), 2 * h + 2, level + 1)]
            else:
                stack += [(n, 2 * h + 1, level + 1), (n, 2 * h + 2, level + 1)]
    return SoftEnsemble(torch.from_numpy(feature), torch.from_numpy(threshold), torch.from_numpy(leaf))


def harden(ens: SoftEnsemble) -> TreeArrays:
    """The ensemble at tau -> 0 as scikit-learn arrays (always-left nodes removed).

    Returns:
        ``TreeArrays`` whose hard routing (``x <= threshold`` left) gives exactly the
        leaves ``soft_leaf_weights(..., hard=True)`` picks.
    """
    feature, threshold, leaf = ens.feature.numpy(), ens.threshold.numpy(), ens.leaf.double().numpy()
    T, I = feature.shape
    out = TreeArrays([], [], [], [], [])
    for t in range(T):
        rows: List[List[Any]] = []  # [left, right, feature, threshold, value]

        def build(h: int) -> int:
            while h < I and not np.isfinite(threshold[t, h]):
                h = 2 * h + 1  # an always-left node is its left subtree
            me = len(rows)
            if h >= I:
                rows.append([-1, -1, -2, -2.0, leaf[t, h - I]])
                return me
            rows.append([0, 0, int(feature[t, h]), float(threshold[t, h]), np.zeros(leaf.shape[2])])
            rows[me][0] = build(2 * h + 1)
            rows[me][1] = build(2 * h + 2)
            return me

        build(0)
        out.left.append(np.array([r[0] for r in rows], dtype=np.int64))
        out.right.append(np.array([r[1] for r in rows], dtype=np.int64))
        out.feature.append(np.array([r[2] for r in rows], dtype=np.int64))
        out.threshold.append(np.array([r[3] for r in rows], dtype=np.float32))
        out.value.append(np.stack([r[4] for r in rows]).astype(np.float64))
    return out


# --------------------------------------------------------------------------- losses


class _Quadratic:
    """Per-row quadratic model ``l_i(p) = e^T H_i e + 2 g_i^T e + c_i + sum_k lam_ik p_k^2``, ``e = p - p0_i``.

    ``H`` None means the identity (the squared error to a target); ``lam`` (N, D) is an
    optional Levenberg-Marquardt penalty on the whole step. Means are over the rows of one
    minibatch.
    """

    def __init__(self, p0: Tensor, g: Tensor, c: Tensor, H: Optional[Tensor], lam: Optional[Tensor] = None) -> None:
        self.p0, self.g, self.c, self.H, self.lam = p0, g, c, H, lam
        self.err: Optional[Tensor] = None  # (N,) mean joint error per row, metres (joint losses)

    def error_cm(self) -> float:
        """Mean joint error over all rows and joints, cm (an exact sum)."""
        assert self.err is not None
        return math.fsum(self.err.double().tolist()) / max(1, self.err.numel()) * 100.0

    def __call__(self, rows: Tensor, p: Tensor) -> Tensor:
        e = p - self.p0[rows]
        quad = (e * e).sum(1) if self.H is None else (e.unsqueeze(1) @ self.H[rows] @ e.unsqueeze(2)).view(-1)
        loss = quad + 2.0 * (self.g[rows] * e).sum(1) + self.c[rows]
        if self.lam is not None:
            loss = loss + (self.lam[rows] * p * p).sum(1)
        return loss.mean()


def _squared_error_model(p0: Tensor, Y: Tensor) -> _Quadratic:
    r = p0 - Y
    return _Quadratic(p0, r, (r * r).sum(1), None)


def _fk_model(p0: Tensor, ctx: StageContext, jacobian: bool = True, damping: float = 0.0,
              chunk: int = 4096) -> _Quadratic:
    """Gauss-Newton model of the joint loss at outputs ``p0`` (N, D): exact FK and Jacobian there
    (``jacobian=False``: only the loss ``c`` and the per-row mean joint error ``err``).

    ``damping`` > 0 adds the Levenberg-Marquardt penalty of the objective's Gauss-Newton
    target on the step, ``damping (diag H_i + mean diag H_i) p^2``: a DOF the joints barely
    see (a foot's twist) is not moved far to fit noise of the training rows.
    """
    N, D = p0.shape
    scale = ctx.output_scale.to(torch.float32)
    H = torch.empty(N, D, D) if jacobian else None
    g = torch.zeros(N, D)
    c, err = torch.empty(N), torch.empty(N)
    for s in range(0, N, chunk):
        e = min(N, s + chunk)
        q = ctx.q[s:e].clone()
        q[:, ctx.dofs] += p0[s:e] * scale
        if jacobian:
            J, jac = ctx.kinematics.joints_and_jacobian(q, ctx.bones[s:e])
        else:
            J = ctx.kinematics.joints(q, ctx.bones[s:e])
        d = J - ctx.target_joints[s:e]
        r = d.reshape(e - s, -1)
        c[s:e] = (r * r).sum(1)
        err[s:e] = d.norm(dim=-1).mean(1)
        if jacobian:
            Js = jac[:, :, ctx.dofs] * scale  # (b, 3J, D): joints per unit of each output
            H[s:e] = Js.transpose(1, 2) @ Js
            g[s:e] = (Js.transpose(1, 2) @ r.unsqueeze(2)).squeeze(2)
    lam = None
    if jacobian and damping > 0:
        d = torch.diagonal(H, dim1=1, dim2=2)
        lam = damping * (d + d.mean(1, keepdim=True))
    model = _Quadratic(p0, g, c, H, lam)
    model.err = err
    return model


def _exact_fk_loss(ctx: StageContext) -> Callable[[Tensor, Tensor], Tensor]:
    """Mean joint loss of outputs p (B, D) for rows (B,), differentiated through ``kinematics.joints``."""
    scale = ctx.output_scale.to(torch.float32)

    def loss(rows: Tensor, p: Tensor) -> Tensor:
        q = ctx.q[rows].index_add(1, ctx.dofs, p * scale)
        d = ctx.kinematics.joints(q, ctx.bones[rows]) - ctx.target_joints[rows]
        return (d * d).sum((1, 2)).mean()

    return loss


class Adam:
    """Adam (Kingma & Ba) with bias correction on a few tensors; a parameter without a
    gradient this step is left alone. (torch.optim's Adam would import torch._dynamo, seconds
    of start-up per process, for what these few lines do.)"""

    def __init__(self, params: List[Tuple[Tensor, float]], betas: Tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params = params
        self.b1, self.b2, self.eps = betas[0], betas[1], eps
        self.state = [(torch.zeros_like(p), torch.zeros_like(p), [0]) for p, _ in params]

    @torch.no_grad()
    def step(self) -> None:
        for (p, lr), (m, v, n) in zip(self.params, self.state):
            if p.grad is None:
                continue
            n[0] += 1
            m.mul_(self.b1).add_(p.grad, alpha=1.0 - self.b1)
            v.mul_(self.b2).addcmul_(p.grad, p.grad, value=1.0 - self.b2)
            step = lr / (1.0 - self.b1 ** n[0])
            denom = (v / (1.0 - self.b2 ** n[0])).sqrt_().add_(self.eps)
            p.addcdiv_(m, denom, value=-step)


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """One intra-op thread while fitting: reductions then split the same way at any caller's count."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


# --------------------------------------------------------------------------- the learner


def _default(name: str) -> Any:
    """A field whose default is `learner.<name>` of conf/learner/soft.yaml."""
    return field(default_factory=lambda: learner_defaults("soft")[name])


def _error(key: str, message: str) -> ForestError:
    return ForestError(f"{key}: {message}")


@dataclass
class SoftTreeLearner:
    """Hydra-buildable soft-tree learner (``_target_: cascade_torch.learners.soft.SoftTreeLearner``).

    Every default is the value in conf/learner/soft.yaml; the ranges are
    ``config.constraints.SOFT_TREES``. See the module docstring for the model and the fit.

    Attributes:
        n_trees: trees T. depth: depth d of every (complete) tree.
        warm_start: initialise from a scikit-learn forest fitted on Y (``warm_kind``
            "random" or "extra", ``max_features``, ``min_samples_leaf``; ``n_jobs`` scikit-learn
            threads, which do not change the result).
        bootstrap: fit every tree alone on its own bootstrap sample of ``max_samples`` rows
            (a fraction in (0, 1], a count, or None for N), which gives out-of-bag predictions
            (module docstring, "Bagging"); False: the joint fit on all rows.
        fk_loss: "gauss_newton" (re-linearised every ``relinearize_every`` steps) or "exact".
        damping: Levenberg-Marquardt penalty on the step (``_fk_model``; gauss_newton only).
        steps: soft Adam steps; hard_steps: leaf-only steps under hard routing after them.
        batch_size: rows per minibatch (all rows when fewer).
        lr: Adam step of the leaves, in units of each output column's spread over the rows.
        lr_threshold: Adam step of the thresholds, in units of each feature's spread.
        tau_start, tau_end: routing temperature (in feature spreads), annealed geometrically.
        leaf_dtype, block_depth: of the returned ``FlatForest``.
        seed: fallback seed (the cascade passes one per stage).
        last_fit: the last fit's report: ``loss_curve`` (its loss, ``_optimise``; bagged: the
            mean over the trees, each over its own sample) at the steps ``loss_curve_steps``,
            ``seconds``, ``loss_first`` / ``loss_last``, the hardening figures in cm and, bagged,
            ``tree_error_cm`` (a tree alone on its sample), ``final_error_cm`` (the ensemble on
            all rows), ``oob_error_cm`` (its out-of-bag means, with them) and ``inbag`` ((N, T)
            int32 draw counts). The cascade logs its numbers as ``learner_*`` stage scalars.
    """

    n_trees: int = _default("n_trees")
    depth: int = _default("depth")
    warm_start: bool = _default("warm_start")
    warm_kind: str = _default("warm_kind")
    max_features: Union[float, int, str, None] = _default("max_features")
    min_samples_leaf: Union[int, float] = _default("min_samples_leaf")
    n_jobs: Optional[int] = _default("n_jobs")
    bootstrap: bool = _default("bootstrap")
    max_samples: Union[float, int, None] = _default("max_samples")
    fk_loss: str = _default("fk_loss")
    relinearize_every: int = _default("relinearize_every")
    damping: float = _default("damping")
    steps: int = _default("steps")
    hard_steps: int = _default("hard_steps")
    batch_size: int = _default("batch_size")
    lr: float = _default("lr")
    lr_threshold: float = _default("lr_threshold")
    tau_start: float = _default("tau_start")
    tau_end: float = _default("tau_end")
    leaf_dtype: str = _default("leaf_dtype")
    block_depth: Optional[int] = _default("block_depth")
    seed: int = _default("seed")

    def __post_init__(self) -> None:
        # validate eagerly so a bad config fails when it is built, not after the data prep
        check(SOFT_TREES, asdict(self), error=_error)
        soft_rules(asdict(self), error=_error)
        self.last_fit: Dict[str, Any] = {}

    # ------------------------------------------------------------------ protocol
    def fit(self, X: ArrayLike, Y: ArrayLike, seed: Optional[int] = None) -> FlatForest:
        """Soft trees on the squared error to (N, D) targets Y; returns the hardened forest."""
        return self._fit(X, Y, seed, None)[0]

    def fit_oob(self, X: ArrayLike, Y: ArrayLike, seed: Optional[int] = None) -> Tuple[FlatForest, Tensor]:
        """Like ``fit`` (``bootstrap`` must be on), plus the (N, D) float32 out-of-bag predictions of
        the rows of X: each the mean of the hardened trees whose bootstrap sample missed the row."""
        self._need_bootstrap()
        forest, oob = self._fit(X, Y, seed, None, oob=True)
        assert oob is not None
        return forest, oob

    def fit_stage(self, X: ArrayLike, Y: ArrayLike, seed: Optional[int], context: StageContext) -> FlatForest:
        """Soft trees on the stage's joint loss through forward kinematics (``StageContext``);
        Y (N, D) is the objective's target, used by the warm start. Returns the hardened forest."""
        self._check_context(X, Y, context)
        return self._fit(X, Y, seed, context)[0]

    def fit_stage_oob(self, X: ArrayLike, Y: ArrayLike, seed: Optional[int], context: StageContext
                      ) -> Tuple[FlatForest, Tensor]:
        """Like ``fit_stage`` (``bootstrap`` must be on), plus the (N, D) float32 out-of-bag predictions
        (``learners.protocol.StageOOBLearner``), in the units of Y like the forest's outputs."""
        self._need_bootstrap()
        self._check_context(X, Y, context)
        forest, oob = self._fit(X, Y, seed, context, oob=True)
        assert oob is not None
        return forest, oob

    def _need_bootstrap(self) -> None:
        if not self.bootstrap:
            raise _error("bootstrap", "out-of-bag predictions need every tree fitted on its own bootstrap sample: "
                                      "set bootstrap=true (learner.bootstrap=true), or use state_update=in_sample")

    @staticmethod
    def _check_context(X: ArrayLike, Y: ArrayLike, context: StageContext) -> None:
        n = _rows(X)
        for name in ("q", "bones", "target_joints"):
            got = tuple(getattr(context, name).shape)
            if got[0] != n:
                raise ForestError(f"context.{name}: expected {n} rows like X, got {got}")
        D = _as_float(Y, "Y").shape[1]
        if context.output_scale.shape != (D,) or context.dofs.shape != (D,):
            raise ForestError(f"context.dofs {tuple(context.dofs.shape)} and output_scale "
                              f"{tuple(context.output_scale.shape)}: expected one entry per column of Y")

    # ------------------------------------------------------------------ fitting
    def _fit(self, X: ArrayLike, Y: ArrayLike, seed: Optional[int], ctx: Optional[StageContext],
             oob: bool = False) -> Tuple[FlatForest, Optional[Tensor]]:
        """The fit behind every protocol method: the hardened forest, and with ``oob`` its (N, D)
        out-of-bag predictions (bagged fits only). Sets ``last_fit``."""
        x, y = _as_float(X, "X"), _as_float(Y, "Y")
        if x.shape[0] != y.shape[0] or x.shape[0] < 1:
            raise ForestError(f"X and Y: expected the same non-zero number of rows, got {x.shape[0]} and {y.shape[0]}")
        seed = int(self.seed if seed is None else seed)
        t0 = time.perf_counter()
        predictions: Optional[Tensor] = None
        with single_thread():
            if self.bootstrap:
                ens, inbag, curve, at, gap = self._fit_bagged(x, y, seed, ctx)
            else:
                ens = self._initial(x, y, seed, self.n_trees, bagged=False)
                curve, at, gap = self._optimise(ens, x, y, ctx, torch.Generator().manual_seed(seed))
            forest = FlatForest(*_tree_lists(harden(ens)), x.shape[1], leaf_dtype=self.leaf_dtype,
                                block_depth=self.block_depth)
            if self.bootstrap:
                with torch.no_grad():
                    per_tree = _per_tree(forest, x)
                    if ctx is not None:
                        # the ensemble on all rows, in-sample (its trees' own figures are over their bags)
                        gap["final_error_cm"] = _fk_model(per_tree.mean(1).float(), ctx, False).error_cm()
                    if oob:
                        predictions = oob_mean(per_tree, inbag)
                        if ctx is not None:
                            gap["oob_error_cm"] = _fk_model(predictions, ctx, False).error_cm()
        self.last_fit = {"loss_curve": curve, "loss_curve_steps": at, "seconds": time.perf_counter() - t0,
                         **_curve_summary(curve), **gap}
        if self.bootstrap:
            self.last_fit["inbag"] = inbag  # (N, T) int32: how often tree t's sample drew row i
        return forest, predictions

    def _fit_bagged(self, x: Tensor, y: Tensor, seed: int, ctx: Optional[StageContext]
                    ) -> Tuple[SoftEnsemble, Tensor, List[float], List[int], Dict[str, float]]:
        """Every tree alone on its own bootstrap sample (module docstring, "Bagging").

        Returns:
            the T trees, (N, T) int32 counts of how often tree t's sample drew row i, the
            mean over the trees of their loss curves (each over its own sample's rows; the
            trees re-linearise at the same steps), those steps, and the mean over the trees
            of their hardening figures (``tree_error_cm``: a tree alone on its sample).
        """
        N, T = x.shape[0], self.n_trees
        n = _bag_size(self.max_samples, N)
        g = torch.Generator().manual_seed(seed)
        # every sample and tree seed drawn first: tree t's rows do not depend on how the others fitted
        bags = torch.randint(0, N, (T, n), generator=g)
        seeds = torch.randint(0, 2 ** 31 - 1, (T,), generator=g).tolist()
        inbag = torch.zeros(N, T, dtype=torch.int32)
        trees: List[SoftEnsemble] = []
        curves: List[List[float]] = []
        gaps: List[Dict[str, float]] = []
        at: List[int] = []
        total = self.steps + self.hard_steps
        for t in range(T):
            bag = bags[t]
            inbag[:, t] = torch.bincount(bag, minlength=N).to(torch.int32)
            # the sample's distinct rows, and the sample as positions into them (repeats kept:
            # minibatches draw a row as often as the bootstrap did)
            rows, draw = torch.unique(bag, sorted=True, return_inverse=True)
            sub = None if ctx is None else _context_rows(ctx, rows, t * total, T * total)
            tree = self._initial(x[bag], y[bag], seeds[t], 1, bagged=True)
            curve, at, gap = self._optimise(tree, x[rows], y[rows], sub, torch.Generator().manual_seed(seeds[t]),
                                            draw)
            trees.append(tree)
            curves.append(curve)
            gaps.append(gap)
        ens = SoftEnsemble(torch.cat([e.feature for e in trees]), torch.cat([e.threshold for e in trees]),
                           torch.cat([e.leaf for e in trees]))
        mean_curve = [math.fsum(c[k] for c in curves) / T for k in range(len(at))]
        gap = {k: math.fsum(gp[k] for gp in gaps) / T for k in gaps[0]}
        if "final_error_cm" in gap:
            gap["tree_error_cm"] = gap.pop("final_error_cm")
        return ens, inbag, mean_curve, at, gap

    def _initial(self, x: Tensor, y: Tensor, seed: int, n_trees: int, bagged: bool) -> SoftEnsemble:
        """Starting trees from rows x, y (a bagged tree's: its bootstrap sample, repeats included,
        which the warm start then fits without drawing another)."""
        T, d, D = n_trees, self.depth, y.shape[1]
        if self.warm_start:
            hard = fit_forest(x, y, kind=self.warm_kind, n_trees=T, max_depth=d, max_features=self.max_features,
                              min_samples_leaf=self.min_samples_leaf, n_jobs=self.n_jobs, seed=seed,
                              bootstrap=False if bagged else None)
            return heap_from_trees(hard.runtime_tables().trees, d)
        g = torch.Generator().manual_seed(seed)
        I = 2 ** d - 1
        feature = torch.randint(0, x.shape[1], (T, I), generator=g)
        rows = torch.randint(0, x.shape[0], (T, I), generator=g)
        threshold = x[rows, feature].contiguous()
        return SoftEnsemble(feature, threshold, torch.zeros(T, 2 ** d, D))

    def _optimise(self, ens: SoftEnsemble, x: Tensor, y: Tensor, ctx: Optional[StageContext],
                  gen: torch.Generator, draw: Optional[Tensor] = None
                  ) -> Tuple[List[float], List[int], Dict[str, float]]:
        """Adam on thresholds and leaves (soft, annealed), then on leaves (hard); updates ``ens``.

        Args:
            draw: (M,) positions into the rows of x that minibatches are drawn from (a
                bootstrap sample, repeats included); None: every row once.

        Returns:
            the loss curve: the exact loss over all rows at every re-linearisation point and
            after the last step (for ``fit``: the squared error; for ``fk_loss="exact"``: the
            minibatch losses), the step of each of its points (0 .. steps + hard_steps), and the
            hardening figures (mean joint errors of the soft ensemble at ``tau_end``, of its
            hard routing before and after the hard steps) where a joint loss was fitted.
        """
        N = x.shape[0]
        M = N if draw is None else int(draw.numel())
        active = ens.active()
        base = torch.where(active, ens.threshold, torch.zeros(()))
        spread = x.std(0).clamp_min(1e-4)[ens.feature]  # (T, I)
        yscale = y.std(0).clamp_min(1e-6) if N > 1 else torch.ones(y.shape[1])
        t_par = torch.zeros_like(base, requires_grad=True)
        v_par = (ens.leaf / yscale).clone().requires_grad_(True)
        opt = Adam([(t_par, self.lr_threshold), (v_par, self.lr)])
        inf = torch.full((), math.inf)

        def thresholds() -> Tensor:
            return torch.where(active, base + spread * t_par, inf)

        paths = soft_path_matrix(ens.depth)
        T, L = ens.leaf.shape[0], ens.leaf.shape[1]

        def predict(rows: Optional[Tensor], width: Optional[Tensor]) -> Tensor:
            xb = x if rows is None else x[rows]
            w = soft_leaf_weights(xb, ens.feature, thresholds(), width, paths)
            # one (B, T L) @ (T L, D) product: the mean over trees of the weighted leaves
            return (w.reshape(xb.shape[0], T * L) @ (v_par * (yscale / T)).reshape(T * L, -1))

        total = self.steps + self.hard_steps
        B = min(self.batch_size, M)
        perm, pos = torch.randperm(M, generator=gen), 0
        model: Optional[Callable[[Tensor, Tensor], Tensor]] = None
        exact = ctx is not None and self.fk_loss == "exact"
        curve: List[float] = []
        at: List[int] = []
        report = ctx.progress if ctx is not None else None
        gap: Dict[str, float] = {}
        for step in range(total):
            soft = step < self.steps
            frac = step / max(1, self.steps - 1)
            tau = self.tau_start * (self.tau_end / self.tau_start) ** frac if soft else 0.0
            width = spread * tau if soft else None
            refresh = step == self.steps or step % self.relinearize_every == 0
            if step == self.steps and ctx is not None:
                with torch.no_grad():
                    gap["soft_error_cm"] = _fk_model(predict(None, spread * self.tau_end), ctx, False).error_cm()
            if exact:
                model = model or _exact_fk_loss(ctx)
            elif refresh or model is None:
                with torch.no_grad():
                    p0 = predict(None, width)
                model = _squared_error_model(p0, y) if ctx is None else _fk_model(p0, ctx, damping=self.damping)
                curve.append(math.fsum(model.c.double().tolist()) / N)
                at.append(step)
                if step == self.steps and ctx is not None:
                    gap["hardened_error_cm"] = model.error_cm()
                    gap["hardening_gap_cm"] = gap["hardened_error_cm"] - gap["soft_error_cm"]
                if report is not None:
                    report("fit soft trees", step, total)
            if pos + B > M:
                perm, pos = torch.randperm(M, generator=gen), 0
            rows = perm[pos:pos + B] if draw is None else draw[perm[pos:pos + B]]
            pos += B
            loss = model(rows, predict(rows, width))
            if exact:
                curve.append(float(loss.detach()))
                at.append(step)
            t_par.grad, v_par.grad = None, None
            loss.backward()
            opt.step()  # under hard routing the thresholds get no gradient and stay
        with torch.no_grad():
            ens.threshold = thresholds().detach().clone()
            ens.leaf = (v_par * yscale).detach().clone()
            p0 = predict(None, None)
            last = _squared_error_model(p0, y) if ctx is None else _fk_model(p0, ctx, False)
            if not exact:
                curve.append(math.fsum(last.c.double().tolist()) / N)
                at.append(total)
            if ctx is not None:
                gap["final_error_cm"] = last.error_cm()
        return curve, at, gap


# --------------------------------------------------------------------------- helpers


def _rows(a: ArrayLike) -> int:
    return int(a.shape[0])


def _bag_size(max_samples: Union[float, int, None], n: int) -> int:
    """Rows per bootstrap sample: a fraction of n (at least one), a count (at most n), or n."""
    if max_samples is None:
        return n
    if isinstance(max_samples, float):
        return max(1, int(round(max_samples * n)))
    if int(max_samples) > n:
        raise _error("max_samples", f"{max_samples} rows per bootstrap sample, but the stage has only {n}")
    return int(max_samples)


def _context_rows(ctx: StageContext, rows: Tensor, done: int, total: int) -> StageContext:
    """The context of ``rows`` only; its progress reports count on from ``done`` steps of ``total``."""
    report = ctx.progress
    progress = None if report is None else (lambda step, k, _n: report(step, done + k, total))
    return dataclasses.replace(ctx, q=ctx.q[rows].contiguous(), bones=ctx.bones[rows].contiguous(),
                               target_joints=ctx.target_joints[rows].contiguous(), progress=progress)


def _per_tree(forest: FlatForest, x: Tensor) -> Tensor:
    """(N, T, D) float64: every hardened tree's own output on the rows of x (its deployed leaf values)."""
    ids = forest.leaf_ids(x)
    return forest.leaf_value.double().index_select(0, ids).view(x.shape[0], forest.n_trees, -1)


def oob_mean(per_tree: Tensor, inbag: Tensor) -> Tensor:
    """Each row's mean over the trees whose bootstrap sample missed it.

    Args:
        per_tree: (N, T, D) float64 outputs of every tree. inbag: (N, T) draw counts.

    Returns:
        (N, D) float32; a row every sample drew gets the mean of all trees, in tree order, as
        ``forest.oob_predictions`` gives it.
    """
    out = (inbag == 0).double()
    count = out.sum(1, keepdim=True)
    total = (per_tree * out.unsqueeze(-1)).sum(1)
    return torch.where(count > 0, total / count.clamp_min(1.0), per_tree.mean(1)).float()


def _as_float(a: ArrayLike, key: str) -> Tensor:
    t = torch.as_tensor(a).detach().to(torch.float32)
    if t.dim() != 2:
        raise ForestError(f"{key}: expected a 2-D (N, *) array, got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ForestError(f"{key}: expected finite values")
    return t.contiguous()


def _tree_lists(trees: TreeArrays) -> Tuple[List[np.ndarray], ...]:
    return trees.left, trees.right, trees.feature, trees.threshold, trees.value


def _curve_summary(curve: List[float]) -> Dict[str, float]:
    """First and last loss of a fit (m^2 per row for the joint loss)."""
    if not curve:
        return {}
    return {"loss_first": curve[0], "loss_last": curve[-1]}
