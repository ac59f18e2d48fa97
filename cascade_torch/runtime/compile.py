"""The deployment runtime: a trained cascade re-packed so that one frame costs few operations.

`FastCascade.from_model(model)` turns a trained `CascadedPoseRegressor` into a module
that computes the same estimate (within float32 rounding) with far fewer TorchScript
operations, because at batch 1 on one thread every operation costs microseconds
whatever its size:

- stages that cannot influence each other (the four limbs of one round) run as one
  fused stage: one FK pass, one feature pass, one forest pass over all their trees;
- FK covers only the joints whose frames the stage's features need and their
  ancestors, with each Euler slot a node of an expanded chain whose local 4x4
  transforms come out of ONE matmul (`[sin, cos, root translation, bones] @ M`), and
  world transforms by pointer doubling (log2 of the chain length batched matmuls);
- only the features the trees actually test are computed, all probes of a stage by
  one matmul with the camera folded into the joint transforms (for large batches one
  per limb of a fused stage, over that limb's joints only: smaller intermediates);
- the trees of a stage are re-packed into the block tables of `ops.trees` (blocks of
  L levels, heap-ordered, 2^L - 1 tests, 2^L exits; the eager `FlatForest` uses the
  same tables and kernels): for small batches all tests of the current block of every
  tree are evaluated at once and the exit is found by one matmul against the block's
  path matrix plus an argmax (so depth 15 costs 3 block steps, not 15 gathers); for
  large batches the same tables are walked one level at a time (less work per frame);
- leaf values, step size beta and the tree average are folded into one
  (trees x outputs, 38) matrix, so a stage's update is a gather, a matmul and an add.

The module is scriptable (`torch.jit.script`), needs nothing from this package once
scripted, and accepts an optional initial pose (`q_init`, tracking mode).
"""

import warnings
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from ..model.inputs import check_camera, check_inputs  # input checks of forward (kept apart from the kernels' imports)
from .. import BACKGROUND
from ..learners.protocol import ForestTables, LinearTables, RuntimeTables
from ..model.init import pose_from_mode
from ..ops.foreground import foreground_points, grid_rays, mean_shift_cm, person_found
from ..ops.kinematics import (
    affine_chain,
    chain_frames_batched,
    chain_frames_single,
    chain_inputs,
    chain_with_root,
    frame_dofs,
)
from ..ops.probes import (
    combine_probes,
    folded_camera,
    gather_depth,
    probe_offsets,
    project_folded,
    relative_depth,
    transform_probes,
)
from ..ops.trees import ForestError, TreeArrays, TreeTables, block_leaf_ids, build_tree_tables, use_block_matmul

__all__ = ["FastCascade", "FastStage", "RuntimeBuildError", "forest_arrays", "block_tables", "fk_plan",
           "check_fk_plan", "stage_schedule"]

# Batches up to this size use the block-parallel forest evaluation; larger ones walk the
# blocks level by level (fewer element operations per frame).
DEFAULT_SMALL_BATCH = 8
# Largest automatic block depth of a fused stage's trees (depth 15: 3 steps of 5 levels).
RUNTIME_MAX_BLOCK_DEPTH = 5


class RuntimeBuildError(ValueError):
    """The model cannot be turned into a `FastCascade` (unsupported objective or regressor)."""


# ---------------------------------------------------------------------------- forests
def forest_arrays(regressor: nn.Module) -> ForestTables:
    """The trees of a forest stage regressor, from its declared `runtime_tables()`.

    Raises:
        RuntimeBuildError: the regressor does not declare forest tables.
    """
    tables = _runtime_tables(regressor)
    if not isinstance(tables, ForestTables):
        raise RuntimeBuildError(f"{type(regressor).__name__} is not a forest (its runtime_tables() is a "
                                f"{type(tables).__name__})")
    return tables


def _runtime_tables(regressor: nn.Module) -> RuntimeTables:
    """`regressor.runtime_tables()` (the stage regressor protocol), or RuntimeBuildError."""
    get = getattr(regressor, "runtime_tables", None)
    if not callable(get):
        raise RuntimeBuildError(f"{type(regressor).__name__} declares no runtime_tables(): the runtime packs "
                                f"stage regressors through learners.protocol.StageRegressor")
    tables = get()
    if not isinstance(tables, (ForestTables, LinearTables)):
        raise RuntimeBuildError(f"{type(regressor).__name__}.runtime_tables() returned a {type(tables).__name__}; "
                                f"expected ForestTables or LinearTables")
    if isinstance(tables, ForestTables) and len(tables.tree_weight) != tables.trees.n_trees:
        raise RuntimeBuildError(f"tree_weight has {len(tables.tree_weight)} entries for {tables.trees.n_trees} trees")
    return tables


def block_tables(trees: TreeArrays, block_depth: Optional[int] = None) -> TreeTables:
    """The tree tables of `ops.trees` for a (fused) stage's trees, with the runtime's block depth.

    Args:
        trees: per-tree arrays, features already remapped to the stage's columns.
        block_depth: levels per block k; None: the fewest steps with k <= 5 (a 32-slot
            block keeps the batch-1 path matrix small), depth spread evenly.

    Raises:
        RuntimeBuildError: the arrays are not trees, or too large for the block layout.
    """
    try:
        return build_tree_tables(trees, block_depth, RUNTIME_MAX_BLOCK_DEPTH)
    except ForestError as e:
        raise RuntimeBuildError(str(e)) from None


# ---------------------------------------------------------------------------- kinematics
def check_fk_plan(skeleton: nn.Module, plan: Dict[str, Any], joints: Sequence[int], tol: float = 1e-4,
                  root_transform: Optional[np.ndarray] = None) -> None:
    """Compare the plan's world frames with `skeleton.frames` on random poses and bodies.

    Both come from the skeleton's one `flat_tree()`; this guards the float32 constants
    and the node bookkeeping of `fk_plan`.

    Raises:
        RuntimeBuildError: if any frame differs by more than `tol`.
    """
    g = torch.Generator().manual_seed(0)
    B = 4
    q = (torch.rand(B, len(skeleton.dof_names), generator=g, dtype=torch.float64) - 0.5) * 2.0
    q[:, 0:3] = q[:, 0:3] + torch.tensor([0.0, 0.0, 2.5], dtype=torch.float64)
    bones = skeleton.default_bones().double() * (1.0 + 0.1 * torch.rand(B, len(skeleton.bone_names), generator=g,
                                                                          dtype=torch.float64))
    R, p = skeleton.frames(q, bones)
    z = chain_inputs(q, bones, plan["node_dof"])
    T = chain_frames_batched(z, plan["am_col12"].double(), plan["bigm_t12"].double(), list(plan["anc"]),
                             plan["n_nodes"])  # (n, 3, 4, B)
    M = torch.eye(4, dtype=torch.float64) if root_transform is None else torch.as_tensor(root_transform).double()
    scale = float(M.abs().max())
    for j in joints:
        nd = plan["joint_node"][int(j)]
        want = torch.cat([R[:, int(j)], p[:, int(j)].unsqueeze(-1)], -1)  # (B, 3, 4)
        want = (M[:3] @ torch.cat([want, torch.tensor([[[0.0, 0.0, 0.0, 1.0]]], dtype=torch.float64).expand(B, 1, 4)],
                                  1))
        err = float((T[nd].permute(2, 0, 1) - want).abs().max()) / scale
        if not err <= tol:
            raise RuntimeBuildError(f"fast FK disagrees with Skeleton.frames for joint {skeleton.joint_names[int(j)]!r} "
                                    f"by {err:.3g} (tolerance {tol})")


def fk_plan(skeleton: nn.Module, joints: Sequence[int], root_transform: Optional[np.ndarray] = None
            ) -> Dict[str, Any]:
    """The skeleton's `ops.kinematics.affine_chain` for `joints`, in the runtime's float32
    layouts.

    Args:
        skeleton: anything with `flat_tree()` (a `Skeleton`).
        joints: public joints whose world frames are wanted.
        root_transform: optional (4, 4) transform above the root (the camera matrix).

    Returns:
        dict: `node_dof` (n,) long, `am` (16 n,), `bigm` (2 n + n_dof + n_bones, 16 n) float32
        (`am_col`: the same as a column; `am_col12` (12 n, 1), `bigm_t12` (12 n, rows of bigm):
        the top three rows of every transform, transposed), `anc` (n_steps, n) long,
        `joint_node` {joint: node of its world frame}, `n_nodes`, `n_steps`.
    """
    ch = affine_chain(skeleton.flat_tree(), joints,
                      None if root_transform is None else torch.as_tensor(root_transform, dtype=torch.float64))
    am = ch.am_row.float()
    return {
        "node_dof": ch.node_dof,
        "am": am.reshape(-1),
        "bigm": ch.bigm.float(),
        "am_col": am.reshape(-1, 1),
        "am_col12": ch.am12.float(),
        "bigm_t12": ch.bigm_t12.float(),
        "anc": ch.anc,
        "joint_node": {j: nd for j, nd in enumerate(ch.joint_node.tolist()) if nd >= 0},
        "n_nodes": ch.n_nodes, "n_steps": ch.n_steps,
    }


# ---------------------------------------------------------------------------- schedule
def _stage_reads(skeleton: nn.Module, anchors: Sequence[int]) -> set:
    """DOF whose values change the world frames of `anchors`."""
    return set(frame_dofs(skeleton.flat_tree(), anchors))


def stage_schedule(skeleton: nn.Module, stages: Sequence[Tuple[set, set]]) -> List[List[int]]:
    """Group consecutive-in-effect stages that can run as one fused stage.

    Stage j must run after stage i < j when i writes a DOF that j reads (moves j's
    feature anchors) or also writes; otherwise their order does not matter. Each stage
    goes to the level after its latest dependency; stages of one level run together.

    Args:
        stages: per stage (reads, writes) DOF sets.

    Returns:
        lists of stage indices, one per level, in execution order.
    """
    level = []
    for j, (rj, wj) in enumerate(stages):
        lv = 0
        for i in range(j):
            ri, wi = stages[i]
            if wi & (rj | wj):
                lv = max(lv, level[i] + 1)
        level.append(lv)
    out: List[List[int]] = [[] for _ in range(max(level) + 1)] if level else []
    for j, lv in enumerate(level):
        out[lv].append(j)
    return out


# ---------------------------------------------------------------------------- modules
class FastStage(nn.Module):
    """One or more independent cascade stages evaluated as one fused step.

    `kind` 0: forests (block tables); 1: a linear regressor (`x.clamp(-10, 10) @ W + b`,
    the cascade's light stand-in learner). Buffers are filled by `FastCascade.from_model`.

    FK and probes run in a batch-innermost layout (transforms `(n_nodes, 4, 4, B)`,
    probes `(3, P, B)`), so that elementwise work vectorises over the batch and the
    4x4 products are plain broadcasts instead of many tiny matmuls. The camera matrix
    is the FK chain's top node, so world frames come out projected. One frame at a
    time (`B == 1`) reads a depth image padded by one background pixel, which makes
    the off-image test a clamp; larger batches mask instead (no image copy).
    """

    kind: int
    n_nodes: int
    height: int
    width: int
    n_trees: int
    n_out: int
    block_depth: int
    n_block_steps: int
    small_batch: int
    n_probes: int
    n_feat: int
    background: float
    anc: List[Tensor]
    feature_mode: int
    feature_clip: float
    group_rows: List[Tensor]
    group_A: List[Tensor]

    def __init__(self, kind: int, fk: Dict[str, Any], fk_pad: Dict[str, Any], probe_rows: Tensor, A: Tensor,
                 height: int, width: int, small_batch: int = DEFAULT_SMALL_BATCH, feature_mode: int = 0,
                 feature_clip: float = 0.5, groups: Optional[Sequence[Tuple[int, int]]] = None) -> None:
        super().__init__()
        self.kind = int(kind)
        # 0: Eq. 6 depth difference d_a - d_b; 1: "relative", clamp(d_a - z_a) - clamp(d_b - z_b)
        self.feature_mode = int(feature_mode)
        self.feature_clip = float(feature_clip)
        self.background = float(BACKGROUND)
        self.height, self.width = int(height), int(width)
        self.small_batch = int(small_batch)
        self.n_nodes = int(fk["n_nodes"])
        self.register_buffer("node_dof", fk["node_dof"])
        # batch 1: (n_nodes, 4, 4) transforms from a row-vector product; larger batches:
        # (n_nodes, 3, 4, B) affine rows from a column product
        self.register_buffer("am_row", fk["am_col"].reshape(1, -1).contiguous())
        self.register_buffer("am_pad_row", fk_pad["am_col"].reshape(1, -1).contiguous())
        self.register_buffer("bigm", fk["bigm"])
        self.register_buffer("am12", fk["am_col12"])
        self.register_buffer("bigm_t12", fk["bigm_t12"])
        self.anc = [a.clone() for a in fk["anc"]]
        # rows (r, a, c) of the flattened transforms: entry (r, c) of anchor a, in the
        # (n_nodes, 4, 4) layout of batch 1 and the (n_nodes, 3, 4) layout of batches
        rows16 = probe_rows.long()
        self.register_buffer("probe_rows_t", rows16.view(3, -1).contiguous())
        self.register_buffer("probe_rows", (torch.div(rows16, 16, rounding_mode="floor") * 12 + rows16 % 16).contiguous())
        P = int(A.shape[1])
        na4 = int(A.shape[0])
        self.n_probes = P
        self.n_feat = P // 2
        self.register_buffer("A", A.float().contiguous())
        # Large batches compute the features in groups (feature ranges `groups`, e.g. the
        # limbs of a fused stage), each from only the anchors it uses: the projection's
        # inner dimension and every intermediate shrink by the number of groups (the five
        # four-limb steps of a paper-sized model: features 0.35-0.48 -> 0.19 ms per frame at
        # 256 frames on one thread). One frame keeps the single pass (fewer operations).
        self.group_rows: List[Tensor] = []
        self.group_A: List[Tensor] = []
        U = P // 2
        if groups is not None and len(groups) > 1:
            na = na4 // 4
            for g0, g1 in groups:
                cols = torch.cat([torch.arange(g0, g1), torch.arange(U + g0, U + g1)])
                Ag = A.float()[:, cols]
                used = [a for a in range(na) if bool((Ag[4 * a + 3] != 0).any())]
                sel = torch.tensor([4 * a + c for a in used for c in range(4)], dtype=torch.long)
                self.group_A.append(Ag[sel].contiguous())
                self.group_rows.append(self.probe_rows.view(3, na4)[:, sel].reshape(-1).contiguous())
        for k in ("uv_lo1", "uv_hi1", "uv_hi_pad1", "lin_img", "lin_pad"):
            self.register_buffer(k, torch.zeros(0))
        self._set_bounds()
        self.register_buffer("diff_row", torch.tensor([[1.0, -1.0]]))
        # forest tables (kind 0) / linear weights (kind 1); empty where unused
        self.n_trees = 0
        self.n_out = 0
        self.block_depth = 1
        self.n_block_steps = 0
        for k, dt in (("blk_feature", torch.int32), ("blk_threshold", torch.float32), ("blk_exit", torch.int32),
                      ("root_row", torch.long), ("root_feature", torch.int32), ("root_threshold", torch.float32),
                      ("score", torch.float32), ("leaf_value", torch.float32), ("out_map", torch.float32),
                      ("lin_w_x", torch.float32), ("lin_b", torch.float32), ("lin_dofs", torch.long),
                      ("lin_beta", torch.float32)):
            self.register_buffer(k, torch.zeros(0, dtype=dt))

    @torch.jit.export
    def set_camera(self, fx: float, fy: float, cx: float, cy: float, height: int, width: int) -> None:
        """Fold another camera into the stage: the FK chains' camera node and the image bounds.

        At the camera the stage was built with, every tensor comes out with the same bits
        (`ops.kinematics.chain_with_root`).

        Args:
            fx, fy, cx, cy: intrinsics in pixels. height, width: image size in pixels.
        """
        self.am_row, self.am12 = chain_with_root(self.am_row, self.am12, folded_camera(fx, fy, cx, cy, 0.5))
        self.am_pad_row, _ = chain_with_root(self.am_pad_row, self.am12, folded_camera(fx, fy, cx, cy, 1.5))
        self.height, self.width = int(height), int(width)
        self._set_bounds()

    def _set_bounds(self) -> None:
        """The image-size constants of `probe` (off-image clamps, flat pixel index rows)."""
        H, W = float(self.height), float(self.width)
        self.uv_lo1 = torch.zeros(2, 1)
        self.uv_hi1 = torch.tensor([[W - 1.0], [H - 1.0]])
        self.uv_hi_pad1 = torch.tensor([[W + 1.0], [H + 1.0]])
        self.lin_img = torch.tensor([[1.0, W]])
        self.lin_pad = torch.tensor([[1.0, W + 2.0]])

    @torch.jit.unused
    def set_forest(self, tables: TreeTables, out_map: Tensor) -> None:
        """Install the tree tables (`ops.trees`) and the (trees * D, 38) output map."""
        self.n_trees = tables.n_trees
        self.block_depth = int(tables.block_depth)
        self.n_block_steps = int(tables.n_steps)
        self.n_out = int(tables.leaf_value.shape[1])
        for k, v in tables.block_tensors().items():
            setattr(self, k, v)
        self.leaf_value = torch.from_numpy(tables.leaf_value).float().contiguous()
        self.out_map = out_map.float().contiguous()

    @torch.jit.unused
    def set_linear(self, weight: Tensor, bias: Tensor, dofs: Tensor, beta: Tensor) -> None:
        self.lin_w_x = weight.float().contiguous()
        self.lin_b = bias.float().contiguous()
        self.lin_dofs = dofs.long().contiguous()
        self.lin_beta = beta.float().reshape(()).clone()

    def frames(self, q: Tensor, zb: Tensor, padded: bool) -> Tensor:
        """Camera-premultiplied world transforms of the stage's FK nodes.

        Returns:
            (n_nodes, 4, 4, 1) for one frame, (n_nodes, 3, 4, B) (affine rows) for more.
        """
        z = chain_inputs(q, zb, self.node_dof)
        if q.shape[0] == 1:
            T3 = chain_frames_single(z, self.am_pad_row if padded else self.am_row, self.bigm, self.anc, self.n_nodes)
            return T3.view(self.n_nodes, 4, 4, 1)
        return chain_frames_batched(z, self.am12, self.bigm_t12, self.anc, self.n_nodes)

    def probe(self, T: Tensor, depth_flat: Tensor, padded: bool) -> Tensor:
        """(B, U) depth differences of the used features (a transposed view), from T.

        Args:
            T: from `frames`. depth_flat: (B, H W) or, when `padded` (batch 1 only),
                (1, (H + 2)(W + 2)) with a background border.
        """
        B = T.shape[3]
        if B == 1:
            # (3, P) = rows u w, v w, w: a short, wide matmul (a tall, narrow one is ~5x slower);
            # with the image padded, the off-image test is a clamp, so this is not `project_folded`
            uvw1 = transform_probes(torch.take(T, self.probe_rows_t), self.A)
            uv1 = torch.floor(uvw1[0:2] / uvw1[2:3].clamp_min(1e-6))
            if padded:
                # a probe off the image (or behind the camera: huge |u|) lands on the border
                uv1 = torch.clamp(uv1, self.uv_lo1, self.uv_hi_pad1)
                d1 = torch.take(depth_flat, torch.mm(self.lin_pad, uv1).long())
            else:
                uvc1 = torch.clamp(uv1, self.uv_lo1, self.uv_hi1)
                inside1 = (uv1 == uvc1).all(0) & (uvw1[2] > 1e-6)
                d1 = gather_depth(depth_flat, torch.mm(self.lin_img, uvc1).long(), inside1, self.background)
            if self.feature_mode == 1:
                d1 = relative_depth(d1, uvw1[2:3], self.feature_clip)
            # combine_probes' difference as one matmul: one op instead of two slices and a sub
            return torch.mm(self.diff_row, d1.view(2, self.n_feat))
        if len(self.group_A) > 0 and B > self.small_batch:
            parts: List[Tensor] = []
            for rows, Ag in zip(self.group_rows, self.group_A):
                parts.append(self._probe_batch(T, depth_flat, rows, Ag))
            return torch.cat(parts, 1)
        return self._probe_batch(T, depth_flat, self.probe_rows, self.A)

    def _probe_batch(self, T: Tensor, depth_flat: Tensor, rows: Tensor, A: Tensor) -> Tensor:
        """`probe` for batches: the features of the probe columns of A (a probes, then b)."""
        B = T.shape[3]
        # (3 B, P) = M^T A: rows (coordinate, frame), so every frame's probes are contiguous and
        # read its own image consecutively
        na4 = A.shape[0]
        P = A.shape[1]
        Mt = T.view(self.n_nodes * 12, B).index_select(0, rows).view(3, na4, B).transpose(1, 2)
        uvw = transform_probes(Mt.reshape(3 * B, na4), A).view(3, B, P)
        index, inside = project_folded(uvw, self.height, self.width)
        # a gather per frame row needs no frame offsets
        d = gather_depth(depth_flat, index, inside, self.background)
        return combine_probes(d, uvw[2], self.feature_mode, self.feature_clip)

    def features(self, q: Tensor, zb: Tensor, depth: Tensor) -> Tensor:
        """(B, U) depth differences of the stage's used features under pose q; depth (B, H, W)."""
        B = q.shape[0]
        return self.probe(self.frames(q, zb, False), depth.reshape(B, -1), False)

    def leaves(self, X: Tensor) -> Tensor:
        """(B * T,) leaf id of every tree (sample-major) for features X (B, U).

        Batches up to `small_batch` test every node of a block at once, larger ones walk
        the blocks level by level (`ops.trees`; both give the same ids).
        """
        return block_leaf_ids(X, self.blk_feature, self.blk_threshold, self.blk_exit, self.root_row,
                              self.root_feature, self.root_threshold, self.score, self.block_depth,
                              self.n_block_steps,
                              use_block_matmul(X.shape[0] * self.n_trees, self.small_batch * self.n_trees))

    def update(self, q: Tensor, ids: Tensor) -> Tensor:
        """q + sum over trees of beta / T * leaf value, mapped onto the stage's DOF."""
        B = q.shape[0]
        vals = self.leaf_value.index_select(0, ids).view(B, self.n_trees * self.n_out)
        return torch.addmm(q, vals, self.out_map)

    def forward(self, q: Tensor, zb: Tensor, depth_flat: Tensor, padded: bool) -> Tensor:
        """One fused stage: q (B, 38) -> q (B, 38); `depth_flat`, `padded` as in `probe`."""
        X = self.probe(self.frames(q, zb, padded), depth_flat, padded)
        if self.kind == 1:
            step = torch.addmm(self.lin_b, X.clamp(-10.0, 10.0), self.lin_w_x)
            return q.index_add(1, self.lin_dofs, self.lin_beta * step)
        return self.update(q, self.leaves(X))


class FastCascade(nn.Module):
    """The whole estimator in few fused operations: init, fused stages, FK.

    `forward(depth, bones=None, q_init=None)` returns `q (B, 38)` and `joints (B, J, 3)`
    like `CascadedPoseRegressor.forward`; with `q_init` the mean-shift initialisation
    is skipped and the stages start from `q_init` (tracking mode; frames are then not
    masked by foreground).
    """

    height: int
    width: int
    near: float
    far: float
    person_min_points: int
    init_bandwidth: float
    init_iters: int
    init_stride: int
    init_points: int
    n_dof: int
    n_bones: int
    n_joints: int
    fk_nodes: int
    dof_names: List[str]
    joint_names: List[str]
    bone_names: List[str]
    background: float
    fk_anc: List[Tensor]
    __jit_ignored_attributes__ = ["meta"]

    def __init__(self) -> None:
        super().__init__()
        self.stages = nn.ModuleList()
        self.height = 0
        self.width = 0
        self.near = 0.5
        self.far = 4.5
        self.person_min_points = 1
        # placeholders of the TorchScript attributes: from_model copies the model's values
        self.init_bandwidth = 0.0
        self.init_iters = 0
        self.init_stride = 0
        self.init_points = 0
        self.n_dof = 38
        self.n_bones = 24
        self.n_joints = 24
        self.fk_nodes = 0
        self.fk_anc = []
        self.background = float(BACKGROUND)
        self.dof_names = []
        self.joint_names = []
        self.bone_names = []
        self.meta = {}

    # ------------------------------------------------------------------ building
    @classmethod
    @torch.jit.unused
    def from_model(cls, model: nn.Module, small_batch: int = DEFAULT_SMALL_BATCH, fuse: bool = True,
                   block_depth: Optional[int] = None, person_min_points: Optional[int] = None) -> "FastCascade":
        """Re-pack a trained `CascadedPoseRegressor` (gauss_newton, pose_gradient or euler objective).

        Args:
            model: the eager model.
            small_batch: batches up to this size use the block-parallel forest path.
            fuse: run independent stages (the limbs of one round) as one fused stage.
            block_depth: forest block depth L (auto if None).
            person_min_points: foreground grid pixels a frame needs to show a person
                (`person`); None: `person.min_points` of conf/runtime.yaml.

        Raises:
            RuntimeBuildError: joint_position models (their state is not q) or an unknown
            regressor type.
        """
        if model.objective == "joint_position":
            raise RuntimeBuildError("the joint_position objective's state is joint positions, not q; FastCascade "
                                    "supports gauss_newton, pose_gradient and euler models (export scripts the "
                                    "eager model for joint_position)")
        skel = model.skeleton
        self = cls()
        self.height, self.width = int(model.height), int(model.width)
        self.near = float(model.camera_dict.get("near", 0.5))
        self.far = float(model.camera_dict.get("far", 4.5))
        if person_min_points is None:
            from ..config.defaults import node_defaults

            person_min_points = int(node_defaults("person", "runtime")["min_points"])
        self.person_min_points = int(person_min_points)
        self.init_bandwidth = float(model.init_bandwidth)
        self.init_iters = int(model.init_iters)
        self.init_stride = int(model.init_stride)
        self.init_points = int(model.init_points)
        self.dof_names = list(skel.dof_names)
        self.joint_names = list(skel.joint_names)
        self.bone_names = list(skel.bone_names)
        self.n_dof, self.n_joints, self.n_bones = len(self.dof_names), len(self.joint_names), len(self.bone_names)
        self.register_buffer("intrinsics", model.intrinsics.detach().clone().float())
        self.register_buffer("init_rays", grid_rays(self.intrinsics, self.height, self.width, self.init_stride))
        self.register_buffer("default_bones", model.default_bones.detach().clone().float())
        self.register_buffer("a_pose", model.a_pose.detach().clone().float())
        self.register_buffer("root_offset", model.root_offset.detach().clone().float())
        self.register_buffer("default_root", model.default_root.detach().clone().float())
        fx, fy, cx, cy = [float(v) for v in model.intrinsics.tolist()]
        K4 = torch.tensor([[fx, 0.0, cx, 0.0], [0.0, fy, cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
        full = fk_plan(skel, list(range(self.n_joints)))
        check_fk_plan(skel, full, list(range(self.n_joints)))
        self.fk_nodes = full["n_nodes"]
        self.register_buffer("fk_node_dof", full["node_dof"])
        self.register_buffer("fk_am_row", full["am_col"].reshape(1, -1).contiguous())
        self.register_buffer("fk_bigm", full["bigm"])
        self.register_buffer("fk_am12", full["am_col12"])
        self.register_buffer("fk_bigm_t12", full["bigm_t12"])
        self.fk_anc = [a.clone() for a in full["anc"]]
        self.register_buffer("fk_joint_rows", torch.tensor([full["joint_node"][j] * 16 + r * 4 + 3
                                                            for j in range(self.n_joints) for r in range(3)]))
        self.register_buffer("fk_joint_rows12", torch.tensor([full["joint_node"][j] * 12 + r * 4 + 3
                                                              for j in range(self.n_joints) for r in range(3)]))

        stages = list(model.stages)
        info = []
        for st in stages:
            tables = _runtime_tables(st.regressor)
            if isinstance(tables, LinearTables):
                used = torch.arange(st.joint_a.shape[0])
                trees = None
            else:
                trees = tables
                used = torch.from_numpy(trees.trees.used_features())
            anchors = sorted(set(st.joint_a[used].tolist()) | set(st.joint_b[used].tolist()))
            reads = _stage_reads(skel, anchors)
            writes = set(st.dofs.tolist())
            mode = (int(st.feature_mode), float(st.feature_clip))
            info.append({"stage": st, "trees": trees, "tables": tables, "used": used, "anchors": anchors,
                         "reads": reads, "writes": writes, "linear": trees is None, "mode": mode})
        if fuse:
            levels = stage_schedule(skel, [(i["reads"], i["writes"]) for i in info])
            groups: List[List[int]] = []
            for lv in levels:
                lin = [j for j in lv if info[j]["linear"]]
                groups.extend([[j] for j in lin])
                # forests with the same feature definition share one fused stage
                modes: List[Tuple[int, float]] = []
                for j in lv:
                    if not info[j]["linear"] and info[j]["mode"] not in modes:
                        modes.append(info[j]["mode"])
                for md in modes:
                    groups.append([j for j in lv if not info[j]["linear"] and info[j]["mode"] == md])
        else:
            groups = [[j] for j in range(len(info))]
        self.meta = {"stage_groups": [[stages[j].group for j in g] for g in groups],
                     "fused_from": [g for g in groups]}
        for g in groups:
            self.stages.append(self._build_stage([info[j] for j in g], skel, K4, small_batch, block_depth,
                                                 model.feature_frame == "root"))
        return self

    @torch.jit.unused
    def _build_stage(self, parts: List[Dict[str, Any]], skel: nn.Module, K4: Tensor, small_batch: int,
                     block_depth: Optional[int], root_frame: bool = False) -> FastStage:
        anchors = sorted(set().union(*[set(p["anchors"]) for p in parts]))
        fx, fy, cx, cy = [float(v) for v in K4[:2, :3].reshape(-1)[[0, 4, 2, 5]].tolist()]

        def cam(shift: float) -> np.ndarray:
            # floor(u + shift) is the probe's pixel column (shift 0.5: nearest; 1.5: in the padded image)
            return folded_camera(fx, fy, cx, cy, shift).numpy()

        # feature_frame "root": the probes turn with the root's (camera-premultiplied)
        # rotation and start at their joint's position, so the plan needs the root too
        rj = list(skel.joint_names).index("root")
        want = sorted(set(anchors) | ({rj} if root_frame else set())) or [0]
        fk = fk_plan(skel, want, cam(0.5))
        fk_pad = fk_plan(skel, want, cam(1.5))
        check_fk_plan(skel, fk, want, root_transform=cam(0.5))
        jn = fk["joint_node"]
        anchor_slot = {a: i for i, a in enumerate(anchors)}
        cols_a, cols_b, off_a, off_b = [], [], [], []
        feat_base = []
        nf = 0
        for p in parts:
            st, used = p["stage"], p["used"]
            feat_base.append(nf)
            nf += int(used.numel())
            cols_a += [anchor_slot[int(j)] for j in st.joint_a[used].tolist()]
            cols_b += [anchor_slot[int(j)] for j in st.joint_b[used].tolist()]
            off_a.append(st.offset_a[used].float())
            off_b.append(st.offset_b[used].float())
        U = nf
        na = max(len(anchors), 1)
        # A[4 a + c, p]: homogeneous offset of probe p (a probes 0..U-1, then b probes) on anchor a
        if U:
            A = probe_offsets(torch.tensor(cols_a + cols_b, dtype=torch.long),
                              torch.cat(off_a + off_b), na).view(na, 4, 2 * U)
        else:
            A = torch.zeros(na, 4, 0)
        nodes = [jn[a] for a in anchors] if anchors else [0]
        probe_rows = torch.tensor([(jn[rj] if root_frame and c < 3 else nd) * 16 + r * 4 + c
                                   for r in range(3) for nd in nodes for c in range(4)])
        linear = parts[0]["linear"]
        mode, clip = parts[0]["mode"]
        # feature groups for large batches: the parts (their joints are disjoint; splitting a
        # part's features further was slower: 2,359 -> 2,666 us per frame for 1,600-feature
        # stages at 256 frames)
        groups = [(fb, fb + int(p["used"].numel())) for p, fb in zip(parts, feat_base)]
        stage = FastStage(1 if linear else 0, fk, fk_pad, probe_rows, A.reshape(4 * na, 2 * U), self.height,
                          self.width, small_batch, mode, clip, groups)
        if linear:
            st, lin = parts[0]["stage"], parts[0]["tables"]
            if float(lin.clip) != 10.0:
                raise RuntimeBuildError(f"linear stage regressors must clamp features to +-10, got clip={lin.clip}")
            stage.set_linear(lin.weight, lin.bias, st.dofs, st.beta)
            return stage
        trees_all = TreeArrays([], [], [], [], [])
        d_max = max(p["trees"].out_dim for p in parts)
        n_trees_all = sum(p["trees"].trees.n_trees for p in parts)
        out_map = torch.zeros(n_trees_all * d_max, self.n_dof, dtype=torch.float64)
        t_index = 0
        for p, fb in zip(parts, feat_base):
            st, ft = p["stage"], p["trees"]
            remap = np.zeros(int(st.joint_a.shape[0]), dtype=np.int64)
            remap[p["used"].numpy()] = np.arange(int(p["used"].numel())) + fb
            beta = float(st.beta)
            dofs = st.dofs.tolist()
            tr = ft.trees
            for i in range(tr.n_trees):
                left = tr.left[i]
                v = tr.value[i].astype(np.float32)
                if v.shape[1] < d_max:
                    v = np.concatenate([v, np.zeros((v.shape[0], d_max - v.shape[1]), np.float32)], 1)
                trees_all.left.append(left)
                trees_all.right.append(tr.right[i])
                trees_all.feature.append(np.where(left >= 0, remap[np.clip(tr.feature[i], 0, None)], -2))
                trees_all.threshold.append(tr.threshold[i].astype(np.float32))
                trees_all.value.append(v)
                for c, dof in enumerate(dofs):
                    out_map[t_index * d_max + c, dof] = beta * ft.tree_weight[i]
                t_index += 1
        tables = block_tables(trees_all, block_depth)
        # rows of leaf values are per leaf; the output map is per (tree, column): gather
        # leaf values in tree order (T, D) per sample.
        stage.set_forest(tables, out_map.float())
        return stage

    # ------------------------------------------------------------------ camera
    @torch.jit.export
    def set_camera(self, fx: float, fy: float, cx: float, cy: float, height: int, width: int,
                   near: float = 0.5, far: float = 4.5) -> None:
        """Run on frames of another camera: recompute every constant the camera is folded into.

        The features are metric (probe offsets in metres, projected through the camera), so a
        model trained at one camera estimates poses on another's frames. The intrinsics are
        rounded to float32 first, as `from_model` does: at the model's own camera every
        constant, and so every prediction, keeps its bits.

        Args:
            fx, fy, cx, cy: intrinsics in pixels (fx, fy > 0, finite).
            height, width: image size in pixels (> 0).
            near, far: the camera's valid depth range in metres, 0 < near < far < 50 (`person`).

        Raises:
            ValueError: naming the bad value.
        """
        check_camera(fx, fy, cx, cy, height, width, near, far)
        intr = torch.tensor([fx, fy, cx, cy], dtype=torch.float32)
        self.intrinsics = intr
        self.height, self.width = int(height), int(width)
        self.near, self.far = float(near), float(far)
        self.init_rays = grid_rays(intr, self.height, self.width, self.init_stride)
        v: List[float] = intr.tolist()
        for st in self.stages:
            st.set_camera(v[0], v[1], v[2], v[3], self.height, self.width)

    @torch.jit.export
    def camera(self) -> List[float]:
        """The camera the model runs at: [fx, fy, cx, cy, height, width, near, far]."""
        v: List[float] = self.intrinsics.tolist()
        return [v[0], v[1], v[2], v[3], float(self.height), float(self.width), self.near, self.far]

    @torch.jit.export
    def person(self, depth: Tensor) -> Tensor:
        """(B,) bool: whether each frame shows a person (`ops.foreground.person_found`).

        False for empty, all-background, NaN, inf and zero frames and for frames in other
        units; `forward` returns the unrefined initial pose there, which is not an estimate.
        """
        depth = self.fit_input(depth)
        pts4, cnt = foreground_points(depth, self.init_rays, self.init_stride, self.init_points)
        return person_found(pts4, cnt, self.person_min_points, self.near, self.far)

    # ------------------------------------------------------------------ inference
    @torch.jit.export
    def initial_pose(self, depth: Tensor) -> Tuple[Tensor, Tensor]:
        """Mean-shift A-pose q0 (B, 38) and valid (B,) bool (False: no foreground)."""
        pts4, cnt = foreground_points(depth, self.init_rays, self.init_stride, self.init_points)
        mode = mean_shift_cm(pts4, self.init_bandwidth, self.init_iters)
        return pose_from_mode(mode, cnt, self.a_pose, self.root_offset, self.default_root)

    @torch.jit.export
    def joints(self, q: Tensor, bones: Optional[Tensor] = None) -> Tensor:
        """Joint positions (B, J, 3) of poses q (B, 38) for `bones` (default body if None)."""
        B = q.shape[0]
        zb = self._bones(bones, B)
        z = chain_inputs(q, zb, self.fk_node_dof)
        if B == 1:
            T3 = chain_frames_single(z, self.fk_am_row, self.fk_bigm, self.fk_anc, self.fk_nodes)
            return torch.take(T3, self.fk_joint_rows.view(1, self.n_joints, 3))
        T = chain_frames_batched(z, self.fk_am12, self.fk_bigm_t12, self.fk_anc, self.fk_nodes)
        return T.view(self.fk_nodes * 12, B).index_select(0, self.fk_joint_rows12).t().reshape(B, self.n_joints, 3)

    def _bones(self, bones: Optional[Tensor], B: int) -> Tensor:
        b = self.default_bones if bones is None else bones.to(torch.float32)
        if b.dim() == 1:
            if b.shape[0] != self.n_bones:
                raise ValueError(f"bones must have shape ({self.n_bones},) or (B, {self.n_bones}), got {b.shape}")
            return b.unsqueeze(0).expand(B, self.n_bones)
        if b.dim() != 2 or b.shape[1] != self.n_bones or (b.shape[0] != B and b.shape[0] != 1):
            raise ValueError(f"bones must have shape ({self.n_bones},) or ({B}, {self.n_bones}), got {b.shape}")
        return b.expand(B, self.n_bones)

    @torch.jit.export
    def fit_input(self, depth: Tensor) -> Tensor:
        """Check depth (B, H, W) against the camera; float32.

        A frame exactly k times the camera's size in both directions (k >= 2, e.g. a
        Kinect-size frame for a half-resolution model) is reduced by the minimum over
        k x k blocks (the nearest surface; block centres match the camera's pixel
        centres), with a warning. Any other size raises ValueError.
        """
        if depth.dim() != 3:
            raise ValueError(f"depth must have shape (B, {self.height}, {self.width}) float32 metres, "
                             f"got {depth.shape}")
        H, W = depth.shape[1], depth.shape[2]
        if H != self.height or W != self.width:
            k = H // self.height
            if k >= 2 and H == k * self.height and W == k * self.width:
                warnings.warn(f"depth frames of {W}x{H} reduced by {k}x{k} block minimum to the model's camera "
                              f"{self.width}x{self.height}")
                depth = -torch.nn.functional.max_pool2d(-depth.to(torch.float32).unsqueeze(1), k).squeeze(1)
            else:
                raise ValueError(f"depth must have shape (B, {self.height}, {self.width}) float32 metres (or an "
                                 f"integer multiple of that size), got {depth.shape}")
        return depth.to(torch.float32)

    def forward(self, depth: Tensor, bones: Optional[Tensor] = None, q_init: Optional[Tensor] = None,
                first_stage: int = 0) -> Tuple[Tensor, Tensor]:
        """Estimate poses.

        Args:
            depth: (B, H, W) float32 metres, `BACKGROUND` (100) where nothing was measured.
            bones: (n_bones,) or (B, n_bones) metres; the model's default body if None.
            q_init: (B, 38) starting pose (tracking); mean-shift A-pose if None.
            first_stage: run the fused stages from this one on (0: all; see `meta`
                "stage_groups" for what each fused stage refines), e.g. to refine a
                tracked pose with the late stages only.

        Returns:
            q: (B, 38). joints: (B, J, 3) metres, camera frame.
        """
        check_inputs(depth, bones, q_init, self.n_bones, self.n_dof)
        depth = self.fit_input(depth)
        B = depth.shape[0]
        zb = self._bones(bones, B)
        if q_init is None:
            q0, valid = self.initial_pose(depth)
        else:
            if q_init.dim() != 2 or q_init.shape[0] != B or q_init.shape[1] != self.n_dof:
                raise ValueError(f"q_init must have shape ({B}, {self.n_dof}), got {q_init.shape}")
            q0 = q_init.to(torch.float32)
            valid = torch.ones(B, dtype=torch.bool)
        padded = B == 1
        if padded:
            depth_flat = torch.constant_pad_nd(depth, [1, 1, 1, 1], self.background).view(B, -1)
        else:
            depth_flat = depth.reshape(B, self.height * self.width)
        q = q0
        for i, st in enumerate(self.stages):
            if i >= first_stage:
                q = st(q, zb, depth_flat, padded)
        if q_init is None:
            q = torch.where(valid.view(B, 1), q, q0)
        return q, self.joints(q, zb)
