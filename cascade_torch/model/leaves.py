"""Leaf values fitted in joint space on a forest's partition (Newton boosting leaves).

A forest fitted on a stage's angle target averages, in every leaf, the angle steps of
the frames that reach it. The loss is in joint space, though, and the same angle step
moves the joints of different frames differently (a shoulder step moves the hand of a
straight arm further than that of a bent one; a straight arm's twist moves nothing).
`joint_space_leaves` keeps the forest's partition and replaces each leaf's value by the
damped Gauss-Newton step that lowers the joint error of its frames together,

    delta_leaf = argmin sum_{i in leaf} w_i ||J(q_i + delta) - J*_i||^2   (+ damping),

starting from the forest's own value and re-linearising `n_iters` times (each tree is
refitted on the rows it drew, weighted by how often it drew them, so the out-of-bag
predictions keep their meaning). Bone lengths stay exact: the leaves are still angles.
"""

from typing import Optional

import torch
from torch import Tensor

from .objectives import Objective, damped_step

__all__ = ["joint_space_leaves", "partition_predictions"]


def joint_space_leaves(objective: Objective, state: Tensor, gt_joints: Tensor, bones: Tensor, dims: Tensor,
                       leaf: Tensor, inbag: Tensor, values: Tensor, n_iters: int, damping: float,
                       chunk: int = 8192) -> Tensor:
    """Refit every leaf's value in joint space.

    Args:
        objective: an angle objective (state = q); its skeleton gives FK and Jacobians.
        state: (N, 38) current poses of the training frames.
        gt_joints: (N, J, 3) the joints the stage aims at.
        bones: (n_bones,) or (N, n_bones).
        dims: (D,) the stage's DOF.
        leaf: (N, T) long leaf row (of `values`) each frame reaches in each tree.
        inbag: (N, T) how often each tree drew each frame (0: out of bag).
        values: (L, D) the forest's leaf values, the start.
        n_iters: Gauss-Newton re-linearisations (>= 1).
        damping: Levenberg-Marquardt factor of `objectives.damped_step`.
        chunk: frames per Jacobian batch.

    Returns:
        (L, D) float32 leaf values; a leaf no drawn frame reaches keeps its value.
    """
    sk = objective.skeleton
    N, T = leaf.shape
    D = dims.numel()
    out = values.double().clone()
    buf = torch.empty(min(chunk, N), 3 * len(sk.joint_names), state.shape[1], dtype=state.dtype)
    for _ in range(n_iters):
        for t in range(T):
            rows = torch.nonzero(inbag[:, t] > 0).flatten()
            ids = leaf[rows, t]
            H = torch.zeros(out.shape[0], D, D, dtype=torch.float64)
            g = torch.zeros(out.shape[0], D, dtype=torch.float64)
            before = torch.zeros(out.shape[0], dtype=torch.float64)
            for s in range(0, rows.numel(), chunk):
                r, li = rows[s: s + chunk], ids[s: s + chunk]
                w = inbag[r, t].double()
                b = bones if bones.dim() == 1 else bones[r]
                q = objective.apply(state[r], dims, out[li].to(state.dtype))
                J, jac = sk.joints_and_jacobian(q, b, buf[: r.numel()])
                res = (J - gt_joints[r]).reshape(r.numel(), -1).double()
                Js = jac[:, :, dims].double()
                # index_add_ adds the rows in index order: the same sums for any thread count
                H.index_add_(0, li, torch.einsum("nkd,nke->nde", Js, Js) * w[:, None, None])
                g.index_add_(0, li, torch.einsum("nkd,nk->nd", Js, res) * w[:, None])
                before.index_add_(0, li, (res * res).sum(1) * w)
            seen = torch.unique(ids)
            trial = out.clone()
            trial[seen] += damped_step(H[seen], g[seen], damping)
            # a Gauss-Newton step of a large rotation can overshoot: a leaf keeps its new
            # value only where it lowers the joint loss of its frames
            after = _leaf_loss(objective, state, gt_joints, bones, dims, rows, ids, inbag[:, t], trial, chunk)
            better = after < before
            out[better] = trial[better]
    return out.float()


def _leaf_loss(objective: Objective, state: Tensor, gt_joints: Tensor, bones: Tensor, dims: Tensor, rows: Tensor,
               ids: Tensor, weight: Tensor, values: Tensor, chunk: int) -> Tensor:
    """(L,) weighted sum of ||J(q_i + values[leaf_i]) - J*_i||^2 over each leaf's frames `rows`."""
    out = torch.zeros(values.shape[0], dtype=torch.float64)
    for s in range(0, rows.numel(), chunk):
        r, li = rows[s: s + chunk], ids[s: s + chunk]
        b = bones if bones.dim() == 1 else bones[r]
        q = objective.apply(state[r], dims, values[li].to(state.dtype))
        res = (objective.skeleton.joints(q, b) - gt_joints[r]).reshape(r.numel(), -1).double()
        out.index_add_(0, li, (res * res).sum(1) * weight[r].double())
    return out


def partition_predictions(values: Tensor, leaf: Tensor, inbag: Optional[Tensor] = None) -> Tensor:
    """Each frame's prediction by the trees that did not draw it (all trees without `inbag`).

    Args:
        values: (L, D) leaf values. leaf: (N, T) leaf rows. inbag: (N, T) draw counts or None.

    Returns:
        (N, D) float32: the mean over the frame's out-of-bag trees (over all trees for a
        frame every tree drew), as `learners.forest.oob_predictions` does.
    """
    N, T = leaf.shape
    per_tree = values.double()[leaf.reshape(-1)].view(N, T, -1)
    if inbag is None:
        return per_tree.mean(1).float()
    oob = (inbag == 0).double()
    count = oob.sum(1, keepdim=True)
    total = (per_tree * oob.unsqueeze(-1)).sum(1)
    full = per_tree.mean(1)
    return torch.where(count > 0, total / count.clamp_min(1.0), full).float()
