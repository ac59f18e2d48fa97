"""Forward kinematics of tree skeletons: one flattened tree, the kernels that evaluate it.

A skeleton is flattened ONCE (`flatten_tree`, at construction) into a
`KinematicTree`: index and constant tensors with the joints in *level order* (root,
its children, ...), so that every kernel below is a fixed sequence of gathers and
elementwise ops over those tables, like pytorch-kinematics' flattened chain. Two
evaluations read it, each shaped for its caller:

- the eager `Skeleton` (training, losses, metrics: up to 200 K poses at once, float32
  and float64, autograd): `forward_kinematics` and `joints_and_jacobian` work
  *component-major*, a pose batch held as `(..., B)` with the batch last, so every
  rotation entry, coordinate and angle is one contiguous vector of B values and each
  step of FK or the Jacobian is a handful of elementwise ops over long vectors (no
  3x3 matmuls of tiny matrices). World transforms are composed one tree level at a
  time (all joints of a level at once) and the batch is cut into chunks that stay in
  cache.
- the deployment runtime (a few frames, float32, where every op costs microseconds):
  `affine_chain` restricts the same tree to the joints a stage reads and folds its
  constants (bone offsets, a camera matrix on top) into an expanded chain of
  single-axis nodes whose local transforms come out of one matmul
  (`chain_inputs` -> `chain_frames_single` / `chain_frames_batched`), and whose
  world transforms follow by pointer doubling.

Builders (`flatten_tree`, `frame_dofs`, `affine_chain`) run once in Python; every
kernel is scriptable with `torch.jit.script`.
"""

import math
from typing import List, NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor


class KinematicTree(NamedTuple):
    """A skeleton flattened into the index and constant tensors every kernel reads.

    J joints, n_dof coordinates (DOF 0..2 translate the root in the world frame; every
    other DOF turns one Euler slot of one joint), n_bones bone parameters. "Level
    order" numbers the joints by (depth, joint index), so that a tree level is a
    contiguous block whose parents all sit in the previous block; "public" order is
    the skeleton's joint order. Built by `flatten_tree`; `Skeleton.flat_tree()`
    returns its own.

    Fields:
        parents: (J,) long public parent of each public joint, -1 at the root.
        rot_dof: (J, 3) long, level order: DOF index of each Euler slot (slot 0
            outermost), `n_dof` where the slot is unused (a zero angle).
        rot_axis: (J, 3) long, level order: each row a permutation of (0, 1, 2) = x, y, z.
        to_public: (J,) long: public joint j is level row `to_public[j]` (so
            `x_level.index_select(1, to_public)` is in public order).
        dof_joint: (n_dof,) long public joint each DOF belongs to (the root for 0..2).
        dof_joint_lv: (n_dof,) long the same joint's level row.
        dof_slot: (n_dof,) long Euler slot of each DOF (0 for the translation).
        ancestor: (J, n_dof) float32 1 where DOF k moves public joint j's origin (k
            turns a strict ancestor of j, or translates the root).
        prismatic: (n_dof,) bool, True for the root translation.
        offset_w: (n_bones, 3 J) float64 public: joint j's origin in its parent's frame,
            coordinate c, is `bones @ offset_w[:, 3 j + c]`.
        offset_w_lv: (n_bones, 3 J) float64, the same with the joints in level order.
        axis_col_a, axis_col_b: (D,) long, D = n_dof - 3 rotational DOFs: the world
            rotation columns that make up each DOF's world axis (see `dof_axes_cm`).
        axis_twist_dof: (D,) long DOF of the angle that mixes them (`n_dof`: none).
        axis_twist_sign: (D,) float32 its sign sigma.
        axis_joint: (D,) long level row of the joint each rotational DOF turns about.
        pair_joint: (P,) long level row and pair_dof: (P,) long rotational-DOF index
            (0-based among the D) of the P non-zero (joint, DOF) Jacobian pairs.
        pair_cols: (3 P,) long flat Jacobian column `(3 j + c) * n_dof + k` of every
            pair value, coordinate-major, j public.
        trans_cols: (3 J,) long flat Jacobian columns of the root translation's ones.
        level_parents: per level after the root, (n_l,) long index of each joint's
            parent within the previous level.
        level_sizes: joints per level, root level (size 1) first.
    """

    parents: Tensor
    rot_dof: Tensor
    rot_axis: Tensor
    to_public: Tensor
    dof_joint: Tensor
    dof_joint_lv: Tensor
    dof_slot: Tensor
    ancestor: Tensor
    prismatic: Tensor
    offset_w: Tensor
    offset_w_lv: Tensor
    axis_col_a: Tensor
    axis_col_b: Tensor
    axis_twist_dof: Tensor
    axis_twist_sign: Tensor
    axis_joint: Tensor
    pair_joint: Tensor
    pair_dof: Tensor
    pair_cols: Tensor
    trans_cols: Tensor
    level_parents: List[Tensor]
    level_sizes: List[int]


def flatten_tree(parents: List[int], rot_dof: Tensor, rot_axis: Tensor, offset_w: Tensor, n_dof: int
                 ) -> KinematicTree:
    """Flatten a skeleton given joint by joint into the tables of `KinematicTree`.

    Args:
        parents: J public parent indices, -1 for the one root.
        rot_dof: (J, 3) long, public order: DOF of each Euler slot (slot 0 outermost),
            n_dof where unused; DOF 0..2 (the root translation) appear in no slot.
        rot_axis: (J, 3) long, public order: each row a permutation of (0, 1, 2).
        offset_w: (n_bones, J, 3) float64: each joint's origin in its parent's frame
            is linear in the bones (the root's entry adds to the root translation).
        n_dof: number of coordinates.

    Returns:
        the `KinematicTree`.

    Raises:
        ValueError: a DOF 3..n_dof-1 in no slot or in two, or not exactly one root at joint 0.
    """
    n_joint = len(parents)
    used = rot_dof[rot_dof < n_dof]
    if sorted(used.tolist()) != list(range(3, n_dof)) or int(rot_dof.max()) > n_dof:
        raise ValueError("every rotational DOF 3..n_dof-1 must sit in exactly one Euler slot; unused slots hold n_dof")
    if [p for p in parents if p < 0] != [-1] or parents.index(-1) != 0:
        raise ValueError(f"joint 0 must be the one root (parent -1), got parents {parents}")
    dof_joint = torch.zeros(n_dof, dtype=torch.long)
    dof_slot = torch.zeros(n_dof, dtype=torch.long)
    for j in range(n_joint):
        for s in range(3):
            k = int(rot_dof[j, s])
            if k < n_dof:
                dof_joint[k], dof_slot[k] = j, s
    # DOF k moves joint j if k belongs to a strict ancestor of j; the root
    # translation moves every joint.
    ancestor = torch.zeros(n_joint, n_dof)
    for j in range(n_joint):
        a = parents[j]
        while a >= 0:
            ancestor[j, dof_joint == a] = 1.0
            a = parents[a]
    ancestor[:, 0:3] = 1.0
    prismatic = torch.zeros(n_dof, dtype=torch.bool)
    prismatic[0:3] = True
    depth = [0] * n_joint
    for j in range(n_joint):
        depth[j] = 0 if parents[j] < 0 else depth[parents[j]] + 1
    order = sorted(range(n_joint), key=lambda j: (depth[j], j))
    pos = {j: i for i, j in enumerate(order)}
    level_sizes = [depth.count(d) for d in range(max(depth) + 1)]
    starts = [sum(level_sizes[:d]) for d in range(len(level_sizes))]
    level_parents = [
        torch.tensor([pos[parents[j]] - starts[d - 1] for j in order if depth[j] == d], dtype=torch.long)
        for d in range(1, len(level_sizes))
    ]
    order_t = torch.tensor(order, dtype=torch.long)
    lv_of = torch.argsort(order_t)  # public joint -> level-order index
    # World axis of each rotational DOF (dof_axes_cm): column a, column b and the angle
    # that mixes them; columns are "c * J + j" (level order), then 3J + c for the world
    # axes (the root's parent).
    col_a, col_b, twist_dof, twist_sign, axis_joint = [], [], [], [], []
    for k in range(3, n_dof):
        jp, slot = int(dof_joint[k]), int(dof_slot[k])
        jl = int(lv_of[jp])
        ai, aj, ak = (int(x) for x in rot_axis[jp])
        par = parents[jp]
        if slot == 0:
            ca = ai * n_joint + int(lv_of[par]) if par >= 0 else 3 * n_joint + ai
            col_a.append(ca), col_b.append(ca), twist_dof.append(n_dof), twist_sign.append(0.0)
        elif slot == 1:
            col_a.append(aj * n_joint + jl), col_b.append(ai * n_joint + jl)
            twist_dof.append(int(rot_dof[jp, 2]))
            twist_sign.append(1.0 if (aj - ai) % 3 == 1 else -1.0)
        else:
            col_a.append(ak * n_joint + jl), col_b.append(ak * n_joint + jl)
            twist_dof.append(n_dof), twist_sign.append(0.0)
        axis_joint.append(jl)
    # Non-zero (joint, rotational DOF) pairs of the Jacobian and the columns they fill.
    pj, pd = (ancestor[:, 3:] > 0).nonzero(as_tuple=True)  # public joint, DOF - 3
    pair_cols = torch.cat([(3 * pj + c) * n_dof + pd + 3 for c in range(3)])
    trans_cols = (torch.arange(3 * n_joint) * n_dof + torch.arange(3).repeat(n_joint))
    n_bone = offset_w.shape[0]
    offset_w = offset_w.to(torch.float64)
    return KinematicTree(
        parents=torch.tensor(parents, dtype=torch.long),
        rot_dof=rot_dof[order_t],
        rot_axis=rot_axis[order_t],
        to_public=lv_of,
        dof_joint=dof_joint,
        dof_joint_lv=lv_of[dof_joint],
        dof_slot=dof_slot,
        ancestor=ancestor,
        prismatic=prismatic,
        offset_w=offset_w.reshape(n_bone, n_joint * 3),
        offset_w_lv=offset_w[:, order_t].reshape(n_bone, n_joint * 3),
        axis_col_a=torch.tensor(col_a, dtype=torch.long),
        axis_col_b=torch.tensor(col_b, dtype=torch.long),
        axis_twist_dof=torch.tensor(twist_dof, dtype=torch.long),
        axis_twist_sign=torch.tensor(twist_sign, dtype=torch.float32),
        axis_joint=torch.tensor(axis_joint, dtype=torch.long),
        pair_joint=lv_of[pj].clone(),
        pair_dof=pd.clone(),
        pair_cols=pair_cols,
        trans_cols=trans_cols,
        level_parents=level_parents,
        level_sizes=level_sizes,
    )


def frame_dofs(tree: KinematicTree, joints: Sequence[int]) -> List[int]:
    """The DOF whose values change the world frame (rotation or origin) of any of `joints`
    (public indices): their ancestors' DOF, the root translation and their own slots."""
    n_dof = tree.ancestor.shape[1]
    rot_dof = tree.rot_dof.index_select(0, tree.to_public)
    out = set()
    for j in joints:
        out |= set(torch.nonzero(tree.ancestor[int(j)] > 0).flatten().tolist())
        out |= {int(d) for d in rot_dof[int(j)].tolist() if int(d) < n_dof}
    return sorted(out)


# ------------------------------------------------------------ eager kernels (component-major)
# Poses per chunk: big enough that op overhead vanishes, small enough that a chunk's
# intermediates (a few MB; 11 MB of Jacobian rows) stay in cache. Measured best of
# 256-4096 with tools/bench_skeleton.py.
CHUNK = 1024


def _with_zero_row(q: Tensor) -> Tensor:
    """(B, n) batch-major coordinates -> (n + 1, B) component-major with a zero last row."""
    qz = torch.zeros(q.shape[1] + 1, q.shape[0], dtype=q.dtype, device=q.device)
    qz[:-1] = q.t()
    return qz


def local_rotations_cm(qz: Tensor, rot_dof: Tensor, rot_axis: Tensor) -> Tensor:
    """Each joint's rotation relative to its parent, from three Tait-Bryan slots.

    `R = R_i(q[d0]) @ R_j(q[d1]) @ R_k(q[d2])` with (i, j, k) = `rot_axis[joint]`, a
    permutation of (x, y, z); slot 0 is the outermost. Slots a joint does not use
    point at DOF index `n_dof`, a zero angle. Every joint is evaluated by the closed
    form of `Rx Ry Rz`: with P the permutation matrix e_x, e_y, e_z -> e_i, e_j, e_k
    and s its sign, `R_i(a) R_j(b) R_k(c) = P (Rx Ry Rz)(s a, s b, s c) P^T`, so all
    joints share a handful of elementwise ops and one row gather.

    Args:
        qz: (n_dof + 1, B) joint coordinates, component-major, with a zero last row.
        rot_dof: (J, 3) long DOF index per slot, `n_dof` where unused.
        rot_axis: (J, 3) long, each row a permutation of (0, 1, 2).

    Returns:
        (3, 3, J, B) local rotations, entry (r, c) of joint j at `[r, c, j]`.
    """
    J, B = rot_dof.shape[0], qz.shape[1]
    i, j = rot_axis[:, 0], rot_axis[:, 1]
    sign = torch.where((j - i) % 3 == 1, 1.0, -1.0).to(qz.dtype)  # (J,) +1 for cyclic orders
    ang = qz.index_select(0, rot_dof.reshape(-1)).view(J, 3, B) * sign[:, None, None]
    c, s = torch.cos(ang), torch.sin(ang)
    ca, cb, cc = c[:, 0], c[:, 1], c[:, 2]
    sa, sb, sc = s[:, 0], s[:, 1], s[:, 2]
    sasb, casb = sa * sb, ca * sb
    m = torch.stack([
        cb * cc, -cb * sc, sb,
        ca * sc + sasb * cc, ca * cc - sasb * sc, -sa * cb,
        sa * sc - casb * cc, sa * cc + casb * sc, ca * cb,
    ], 0)  # (9, J, B) = Rx Ry Rz, row major
    # local[P r, P s] = m[r, s]: source row of every (entry, joint) row of `local`
    inv = torch.argsort(rot_axis, dim=1)  # inv[joint, axis] = slot holding that axis
    src = (inv[:, :, None] * 3 + inv[:, None, :]).reshape(J, 9).t()  # (9, J)
    rows = src * J + torch.arange(J, device=qz.device)[None, :]
    return m.view(9 * J, B).index_select(0, rows.reshape(-1)).view(3, 3, J, B)


def forward_kinematics_cm(
    qz: Tensor,
    offsets: Tensor,
    rot_dof: Tensor,
    rot_axis: Tensor,
    level_parents: List[Tensor],
    level_sizes: List[int],
    R_buf: Optional[Tensor] = None,
    p_buf: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """World rotations and positions of every joint, component-major, in level order.

    Joints must be numbered level by level (root first, then its children, ...), so a
    level is a contiguous block whose parents all sit in the previous block; a level
    then costs two row gathers and six multiply-adds over (level size x B) vectors.
    The root is translated by `q[0:3]` in the world frame, then rotated.

    Args:
        qz: (n_dof + 1, B) joint coordinates with a zero last row; rows 0:3 are the
            root translation.
        offsets: (3, J, B) or (3, J, 1) each joint's origin in its parent's frame
            (the root's entry is added to the root translation).
        rot_dof, rot_axis: (J, 3) Euler slots in level order, see `local_rotations_cm`.
        level_parents: per level after the root, (n_l,) long index of each joint's
            parent within the previous level.
        level_sizes: number of joints per level, root level (size 1) first.
        R_buf, p_buf: optional (3, 3, J, B) and (3, J, B) tensors (views allowed) to
            write R and p into, so a chunked caller reuses cache-resident memory.

    Returns:
        R: (3, 3, J, B) world rotations. p: (3, J, B) world positions.
    """
    local = local_rotations_cm(qz, rot_dof, rot_axis)
    Rs: List[Tensor] = [local[:, :, 0:1]]
    ps: List[Tensor] = [offsets[:, 0:1] + qz[0:3, None]]
    start = level_sizes[0]
    for lv, par in enumerate(level_parents):
        end = start + level_sizes[lv + 1]
        Rp = Rs[-1].index_select(2, par)  # (3, 3, n, B)
        L = local[:, :, start:end]
        off = offsets[:, start:end]
        R = Rp[:, 0:1] * L[0:1]
        p = ps[-1].index_select(1, par) + Rp[:, 0] * off[0]
        for k in range(1, 3):
            R = torch.addcmul(R, Rp[:, k:k + 1], L[k:k + 1])
            p = torch.addcmul(p, Rp[:, k], off[k])
        Rs.append(R)
        ps.append(p)
        start = end
    if R_buf is None or p_buf is None:
        return torch.cat(Rs, 2), torch.cat(ps, 1)
    # the same copy as cat, into the caller's cache-resident buffers
    torch.cat(Rs, 2, out=R_buf)
    torch.cat(ps, 1, out=p_buf)
    return R_buf, p_buf


def axis_columns(R: Tensor) -> Tensor:
    """(3, 3, J, B) world rotations -> (3, 3 J + 3, B): column c of joint j at `c * J + j`,
    then the world axes x, y, z (the root's parent), as `dof_axes_cm` reads them."""
    J, B = R.shape[2], R.shape[3]
    eye = torch.eye(3, dtype=R.dtype, device=R.device)[:, :, None].expand(3, 3, B)
    return torch.cat([R.reshape(3, 3 * J, B), eye], 1)


def axis_workspace(J: int, B: int, dtype: torch.dtype, device: torch.device) -> Tuple[Tensor, Tensor]:
    """A (3, 3 J + 3, B) `axis_columns` buffer with the world axes filled in, and the
    (3, 3, J, B) view of it that `forward_kinematics_cm(R_buf=...)` writes R into, so
    the axes need no copy of R."""
    cols = torch.empty(3, 3 * J + 3, B, dtype=dtype, device=device)
    cols[:, 3 * J:] = torch.eye(3, dtype=dtype, device=device)[:, :, None]
    return cols, cols[:, : 3 * J].view(3, 3, J, B)


def dof_axes_cm(cols: Tensor, qz: Tensor, col_a: Tensor, col_b: Tensor, twist_dof: Tensor, twist_sign: Tensor
                ) -> Tensor:
    """World axis of every rotational DOF, read off the world rotations.

    For a joint `R_w = R_parent R_i(a) R_j(b) R_k(c)`: slot 0 turns about column i
    of `R_parent`, slot 2 about column k of `R_w`, and slot 1 about
    `R_parent R_i(a) e_j = cos(c) R_w e_j + sigma sin(c) R_w e_i` (sigma = +1 for a
    cyclic order). So every axis is `cos(t) col_a + sin(t) sigma col_b` with t = 0
    outside slot 1: two row gathers and a few multiply-adds, no matrix products.

    Args:
        cols: (3, 3 J + 3, B) world rotation columns, see `axis_columns`.
        qz: (n_dof + 1, B) joint coordinates with a zero last row.
        col_a, col_b: (D,) long column index into the (3 J + 3) columns "column c of
            joint j" = `c * J + j`, then the world axes x, y, z (the root's parent).
        twist_dof: (D,) long DOF index of the angle t (`n_dof` for zero).
        twist_sign: (D,) sigma.

    Returns:
        (3, D, B) unit axes.
    """
    t = qz.index_select(0, twist_dof)
    return (cols.index_select(1, col_a) * torch.cos(t)
            + cols.index_select(1, col_b) * (torch.sin(t) * twist_sign[:, None]))


def joint_offsets(offset_w: Tensor, bones: Tensor, dtype: torch.dtype) -> Tensor:
    """Each joint's origin in its parent's frame.

    Args:
        offset_w: (n_bones, 3 J) `KinematicTree.offset_w` (public) or `offset_w_lv`
            (level order).
        bones: (n_bones,) or (B, n_bones) metres.
        dtype: of the result (the product is taken in it).

    Returns:
        (B or 1, J, 3) in the joint order of `offset_w`.
    """
    b = bones.to(dtype).reshape(-1, bones.shape[-1])
    return (b @ offset_w.to(dtype)).reshape(b.shape[0], offset_w.shape[1] // 3, 3)


def _axis_tables(tree: KinematicTree, dtype: torch.dtype) -> List[Tensor]:
    return [tree.axis_col_a, tree.axis_col_b, tree.axis_twist_dof, tree.axis_twist_sign.to(dtype)]


def forward_kinematics(
    tree: KinematicTree,
    q: Tensor,
    offsets: Tensor,
    need_rotations: bool = True,
    need_axes: bool = False,
    chunk: int = CHUNK,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Batch-major FK: world rotations and positions of every joint in level order.

    Args:
        tree: the flattened skeleton.
        q: (B, n_dof) joint coordinates; `q[:, 0:3]` is the root translation.
        offsets: (B, J, 3) or (1, J, 3) each joint's origin in its parent's frame, level
            order (`joint_offsets(tree.offset_w_lv, ...)`).
        need_rotations: also return R (else an empty tensor).
        need_axes: also return the world axes of the D rotational DOFs (else empty).
        chunk: poses per cache-sized chunk.

    Returns:
        R: (B, J, 3, 3) world rotations (or empty). p: (B, J, 3) world positions.
        a: (B, D, 3) DOF axes (or empty). Joints in level order (`index_select(1,
        tree.to_public)` gives the public order).
    """
    R_out, p_out, a_out = fk_outputs(tree, q, need_rotations, need_axes)
    forward_kinematics_chunks(tree, q, offsets, R_out, p_out, a_out, 0, q.shape[0], chunk)
    return R_out, p_out, a_out


def fk_outputs(tree: KinematicTree, q: Tensor, need_rotations: bool, need_axes: bool
               ) -> Tuple[Tensor, Tensor, Tensor]:
    """Uninitialised R (B or 0, J, 3, 3), p (B, J, 3) and a (B or 0, D, 3) that
    `forward_kinematics_chunks` fills, for q (B, n_dof)."""
    B, J = q.shape[0], tree.rot_dof.shape[0]
    D = tree.axis_col_a.shape[0] if need_axes else 0
    R_out = torch.empty(B if need_rotations else 0, J, 3, 3, dtype=q.dtype, device=q.device)
    p_out = torch.empty(B, J, 3, dtype=q.dtype, device=q.device)
    a_out = torch.empty(B if D > 0 else 0, D, 3, dtype=q.dtype, device=q.device)
    return R_out, p_out, a_out


def forward_kinematics_chunks(
    tree: KinematicTree,
    q: Tensor,
    offsets: Tensor,
    R_out: Tensor,
    p_out: Tensor,
    a_out: Tensor,
    start: int,
    stop: int,
    chunk: int = CHUNK,
) -> int:
    """Fill rows `start:stop` of the `fk_outputs` (an empty R or a skips it), chunk by
    chunk; returns the number of poses done. q, offsets as in `forward_kinematics`."""
    per_pose = offsets.shape[0] != 1
    off_all = offsets.permute(2, 1, 0)  # (3, J, B or 1)
    axes = _axis_tables(tree, q.dtype)
    for s in range(start, stop, chunk):
        e = min(stop, s + chunk)
        qz = _with_zero_row(q[s:e])
        off = off_all[:, :, s:e] if per_pose else off_all
        R, p = forward_kinematics_cm(qz, off, tree.rot_dof, tree.rot_axis, tree.level_parents, tree.level_sizes)
        p_out[s:e] = p.permute(2, 1, 0)
        if R_out.shape[0] > 0:
            R_out[s:e] = R.permute(3, 2, 0, 1)
        if a_out.shape[0] > 0:
            a = dof_axes_cm(axis_columns(R), qz, axes[0], axes[1], axes[2], axes[3])
            a_out[s:e] = a.permute(2, 1, 0)
    return stop - start


def jacobian_outputs(tree: KinematicTree, q: Tensor, out: Optional[Tensor] = None
                     ) -> Tuple[Tensor, Tensor, Tensor]:
    """What `jacobian_chunks` fills and reads, for a batch q (B, n).

    Args:
        out: optional (B, 3 J, n) contiguous tensor of q's dtype to write the Jacobian
            into; every entry is overwritten. Reusing one across calls saves faulting in
            fresh pages, which costs as much as filling them.

    Returns:
        source: (3 J n,) long, for every flat output column of the Jacobian its row in
            the per-chunk source `[pair values (3 P); a row of 0; a row of 1]`.
        p_out: (B, J, 3), uninitialised, and jac: (B, 3 J n), `out` viewed flat or
            uninitialised.
    """
    B, n, J = q.shape[0], q.shape[1], tree.rot_dof.shape[0]
    cols, trans_cols = tree.pair_cols, tree.trans_cols
    P = tree.pair_joint.shape[0]
    source = torch.full((3 * J * n,), 3 * P, dtype=torch.long, device=cols.device)
    source[cols] = torch.arange(3 * P, device=cols.device)
    source[trans_cols] = 3 * P + 1
    p_out = torch.empty(B, J, 3, dtype=q.dtype, device=q.device)
    if out is None:
        jac = torch.empty(B, 3 * J * n, dtype=q.dtype, device=q.device)
    else:
        if list(out.shape) != [B, 3 * J, n] or out.dtype != q.dtype or not out.is_contiguous():
            raise ValueError("out must be a contiguous (B, 3J, n_dof) = " + str([B, 3 * J, n]) + " tensor of "
                             + str(q.dtype) + ", got " + str(list(out.shape)) + " " + str(out.dtype))
        jac = out.view(B, 3 * J * n)
    return source, p_out, jac


def jacobian_chunks(
    tree: KinematicTree,
    q: Tensor,
    offsets: Tensor,
    source: Tensor,
    p_out: Tensor,
    jac: Tensor,
    start: int,
    stop: int,
    chunk: int = CHUNK,
) -> int:
    """Fill rows `start:stop` of `p_out` (B, J, 3) and `jac` (B, 3 J n) (see
    `joints_and_jacobian`), chunk by chunk; returns the number of poses done."""
    col_a, col_b, twist_dof, twist_sign = _axis_tables(tree, q.dtype)
    pair_joint, pair_dof = tree.pair_joint, tree.pair_dof
    origin = tree.axis_joint.index_select(0, pair_dof)
    per_pose = offsets.shape[0] != 1
    off_all = offsets.permute(2, 1, 0)
    J, P, C = tree.rot_dof.shape[0], pair_joint.shape[0], min(stop - start, chunk)
    # cache-sized workspaces, reused by every chunk
    cols_buf, R_buf = axis_workspace(J, C, q.dtype, q.device)
    p_buf = torch.empty(3, J, C, dtype=q.dtype, device=q.device)
    vals = torch.empty(C, 3 * P + 2, dtype=q.dtype, device=q.device)  # pair values, then a 0 and a 1
    vals[:, 3 * P] = 0.0
    vals[:, 3 * P + 1] = 1.0
    for s in range(start, stop, chunk):
        e = min(stop, s + chunk)
        b = e - s
        qz = _with_zero_row(q[s:e])
        off = off_all[:, :, s:e] if per_pose else off_all
        R, p = forward_kinematics_cm(qz, off, tree.rot_dof, tree.rot_axis, tree.level_parents, tree.level_sizes,
                                     R_buf[..., :b], p_buf[..., :b])
        a = dof_axes_cm(cols_buf[..., :b], qz, col_a, col_b, twist_dof, twist_sign).index_select(1, pair_dof)
        d = p.index_select(1, pair_joint) - p.index_select(1, origin)  # (3, P, b)
        for c in range(3):  # (a x d)_c, written batch-major
            i, k = (c + 1) % 3, (c + 2) % 3
            x = a[i] * d[k]
            vals[:b, c * P:(c + 1) * P] = x.sub_(a[k] * d[i]).t()
        # one gather per output row writes every entry once, in order
        torch.index_select(vals[:b], 1, source, out=jac[s:e])
        p_out[s:e] = p.permute(2, 1, 0)
    return stop - start


def joints_and_jacobian(
    tree: KinematicTree,
    q: Tensor,
    offsets: Tensor,
    out: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """Joint positions and the analytic geometric Jacobian in one pass.

    `dp_j/dq_k = a_k x (p_j - o_k)` for a rotational DOF k that is an ancestor of
    joint j, the unit vector `e_k` for the root translation k < 3, 0 otherwise. Only
    the non-zero (joint, DOF) pairs, under a quarter of the entries, are computed
    (component-major); each chunk of output rows is then written once, in order, by
    one gather from those values and a 0 and a 1.

    Args:
        tree, q, offsets: see `forward_kinematics`.
        out: optional (B, 3 J, n_dof) buffer for the Jacobian (see `jacobian_outputs`).

    Returns:
        p: (B, J, 3) positions in level order. jac: (B, 3 J, n_dof), row `3 j + c`
        coordinate c of PUBLIC joint j.
    """
    B, n, J = q.shape[0], q.shape[1], tree.rot_dof.shape[0]
    source, p_out, jac = jacobian_outputs(tree, q, out)
    jacobian_chunks(tree, q, offsets, source, p_out, jac, 0, B)
    return p_out, jac.view(B, 3 * J, n)


def jacobian_transpose(
    p: Tensor,
    a: Tensor,
    o: Tensor,
    ancestor: Tensor,
    prismatic: Tensor,
    residual: Tensor,
) -> Tensor:
    """`J^T r` for joint-position residuals, without forming the Jacobian.

    `g_k = a_k . sum_j m_jk (p_j - o_k) x r_j` for revolute k, `a_k . sum_j m_jk r_j`
    for prismatic k. This is the pose gradient of the paper's Eq. 3 up to sign.

    Args:
        p: (B, J, 3) joint positions. a, o: (B, n_dof, 3).
        ancestor: (J, n_dof) float mask. prismatic: (n_dof,) bool.
        residual: (B, J, 3) per-joint vectors r_j.

    Returns:
        (B, n_dof).
    """
    m = ancestor.to(p.dtype)
    s1 = torch.einsum("jk,bjc->bkc", m, torch.cross(p, residual, dim=-1))
    s2 = torch.einsum("jk,bjc->bkc", m, residual)
    rev = (a * (s1 - torch.cross(o, s2, dim=-1))).sum(-1)
    pri = (a * s2).sum(-1)
    return torch.where(prismatic[None, :], pri, rev)


# ------------------------------------------------------------ runtime kernels (expanded chain)
class AffineChain(NamedTuple):
    """A `KinematicTree` restricted to some joints, as an expanded chain of n single-axis
    nodes with its constants folded in (built by `affine_chain`).

    Node 0 is a super-root (identity); with a root transform node 1 holds it and the
    body hangs below. Every used Euler slot of a joint is one node (a joint without DOF
    gets one fixed node); the first node of a joint carries its bone offset (and, for
    the root, the root translation). R = 2 n + n_dof + n_bones input rows
    `[sin(q[node_dof]), cos(q[node_dof]), q, bones]` (`chain_inputs`). A node's local
    transform is `am + inputs @ bigm` (Rodrigues: `R(t) = I + K^2 + sin t K - cos t K^2`).

    Fields (float64 constants; a runtime casts them once):
        node_dof: (n,) long DOF of each node's angle (0 for fixed nodes).
        am_row: (1, 16 n) constant part of the n local 4x4 transforms, row-major.
        bigm: (R, 16 n) linear part.
        am12: (12 n, 1) and bigm_t12: (12 n, R): the same for the top three rows of
            every transform, transposed (the batched layout).
        anc: (n_steps, n) long pointer-doubling ancestors: step k composes
            `T = T[anc[k]] @ T`.
        joint_node: (J,) long node holding public joint j's world frame, -1 where j is
            not in the chain.
        n_nodes, n_steps: n and the number of doubling steps.
    """

    node_dof: Tensor
    am_row: Tensor
    bigm: Tensor
    am12: Tensor
    bigm_t12: Tensor
    anc: Tensor
    joint_node: Tensor
    n_nodes: int
    n_steps: int


def _skew(axis: int) -> Tensor:
    """(3, 3) float64 cross-product matrix of the unit vector along `axis`."""
    K = torch.zeros(3, 3, dtype=torch.float64)
    i, j = (axis + 1) % 3, (axis + 2) % 3
    K[j, i] = 1.0
    K[i, j] = -1.0
    return K


def affine_chain(tree: KinematicTree, joints: Sequence[int], root_transform: Optional[Tensor] = None
                 ) -> AffineChain:
    """The expanded chain (`AffineChain`) that gives the world frames of `joints`.

    Args:
        tree: the flattened skeleton.
        joints: public joints wanted; their ancestors join the chain.
        root_transform: optional (4, 4) transform applied above the root (e.g. a camera
            matrix, so that world frames come out already projected).

    Returns:
        the chain, nodes in the tree's level order.
    """
    parents = tree.parents.tolist()
    n_joint = len(parents)
    rot_dof = tree.rot_dof.index_select(0, tree.to_public).tolist()
    rot_axis = tree.rot_axis.index_select(0, tree.to_public).tolist()
    n_dof = tree.ancestor.shape[1]
    offset_w = tree.offset_w.to(torch.float64)  # (n_bones, 3 J) public
    n_bones = offset_w.shape[0]
    need = set()
    for j in joints:
        a = int(j)
        while a >= 0 and a not in need:
            need.add(a)
            a = parents[a]
    level_order = torch.argsort(tree.to_public).tolist()  # level row -> public joint: parents first
    order = [j for j in level_order if j in need]
    node_joint, node_dof, node_axis, node_parent, node_first = [-1], [0], [-1], [0], [False]
    top = 0
    if root_transform is not None:
        node_joint.append(-1), node_dof.append(0), node_axis.append(-1), node_parent.append(0)
        node_first.append(False)
        top = 1
    joint_node = [-1] * n_joint
    for j in order:
        par_node = top if parents[j] < 0 else joint_node[parents[j]]
        slots = [(rot_dof[j][s], rot_axis[j][s]) for s in range(3) if rot_dof[j][s] < n_dof]
        if not slots:
            slots = [(-1, -1)]
        for s, (d, ax) in enumerate(slots):
            node_joint.append(j)
            node_dof.append(max(d, 0))
            node_axis.append(ax)
            node_parent.append(par_node)
            node_first.append(s == 0)
            par_node = len(node_joint) - 1
        joint_node[j] = par_node
    n = len(node_joint)
    am = torch.zeros(n, 4, 4, dtype=torch.float64)
    # rows: sin (n), cos (n), every q entry (n_dof; only the root translation is used), bones
    bigm = torch.zeros(2 * n + n_dof + n_bones, n, 4, 4, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    for i in range(n):
        am[i, 3, 3] = 1.0
        ax = node_axis[i]
        if ax < 0:
            am[i, :3, :3] = eye
        else:
            K = _skew(ax)
            K2 = K @ K
            am[i, :3, :3] = eye + K2
            bigm[i, i, :3, :3] = K
            bigm[n + i, i, :3, :3] = -K2
        j = node_joint[i]
        if j >= 0 and node_first[i]:
            for r in range(3):
                bigm[2 * n + n_dof:, i, r, 3] = offset_w[:, 3 * j + r]
            if parents[j] < 0:
                for r in range(3):
                    bigm[2 * n + r, i, r, 3] = 1.0
    if root_transform is not None:
        am[1] = root_transform.to(torch.float64)
    # pointer doubling: after k steps node i holds the product of its 2^k nearest path nodes
    node_depth = [0] * n
    for i in range(1, n):
        node_depth[i] = node_depth[node_parent[i]] + 1
    max_depth = max(node_depth)
    n_steps = int(math.ceil(math.log2(max_depth))) if max_depth > 1 else 0
    anc = []
    a = list(node_parent)
    for _ in range(n_steps):
        anc.append(list(a))
        a = [a[a[i]] for i in range(n)]
    n_rows = 2 * n + n_dof + n_bones
    return AffineChain(
        node_dof=torch.tensor(node_dof, dtype=torch.long),
        am_row=am.reshape(1, n * 16),
        bigm=bigm.reshape(n_rows, n * 16),
        am12=am[:, :3].reshape(n * 12, 1),
        bigm_t12=bigm[:, :, :3].reshape(n_rows, n * 12).t().contiguous(),
        anc=torch.tensor(anc, dtype=torch.long).reshape(n_steps, n),
        joint_node=torch.tensor(joint_node, dtype=torch.long),
        n_nodes=n,
        n_steps=n_steps,
    )


def chain_with_root(am_row: Tensor, am12: Tensor, root_transform: Tensor) -> Tuple[Tensor, Tensor]:
    """An `AffineChain`'s constant transforms with a new `root_transform` above the root.

    `affine_chain(..., root_transform)` keeps that transform as node 1's constant part
    (nothing else of the chain depends on it), so replacing node 1's entries equals
    building the chain again with the new transform (to the bit: both round the same
    float64 values to the dtype of `am_row`).

    Args:
        am_row: (1, 16 n) `AffineChain.am_row` of a chain built with a root transform.
        am12: (12 n, 1) `AffineChain.am12` of the same chain.
        root_transform: (4, 4) the new transform (e.g. `ops.probes.folded_camera`).

    Returns:
        am_row (1, 16 n), am12 (12 n, 1): new tensors, the inputs are not changed.
    """
    r = root_transform.to(am_row.dtype)
    a = am_row.clone()
    a[0, 16:32] = r.reshape(16)
    b = am12.clone()
    b[12:24, 0] = r[0:3].reshape(12)
    return a, b


def chain_inputs(q: Tensor, bones: Tensor, node_dof: Tensor) -> Tensor:
    """The rows an `AffineChain`'s local transforms are linear in.

    Args:
        q: (B, n_dof) joint coordinates. bones: (B, n_bones) metres.
        node_dof: (n,) `AffineChain.node_dof`.

    Returns:
        (B, 2 n + n_dof + n_bones): `[sin(q[node_dof]), cos(q[node_dof]), q, bones]`.
    """
    ang = q.index_select(1, node_dof)
    return torch.cat([torch.sin(ang), torch.cos(ang), q, bones], 1)


def chain_frames_single(z: Tensor, am_row: Tensor, bigm: Tensor, anc: List[Tensor], n_nodes: int) -> Tensor:
    """World transforms of an `AffineChain`'s nodes for one frame: a row-vector product
    for the local transforms (short, wide matmuls are the fast ones) and a bmm of n 4x4
    products per doubling step.

    Args:
        z: (1, R) from `chain_inputs`. am_row: (1, 16 n). bigm: (R, 16 n).
        anc: the n_steps rows of `AffineChain.anc`, each (n,) long. n_nodes: n.

    Returns:
        (n, 4, 4) world transforms.
    """
    T = torch.addmm(am_row, z, bigm).view(n_nodes, 4, 4)
    for a in anc:
        T = torch.bmm(T.index_select(0, a), T)
    return T


def chain_frames_batched(z: Tensor, am12: Tensor, bigm_t12: Tensor, anc: List[Tensor], n_nodes: int) -> Tensor:
    """World transforms of an `AffineChain`'s nodes, batch innermost: elementwise work
    vectorises over the batch and the products are broadcasts (`compose_affine`).

    Args:
        z: (B, R) from `chain_inputs`. am12: (12 n, 1). bigm_t12: (12 n, R).
        anc: the n_steps rows of `AffineChain.anc`, each (n,) long. n_nodes: n.

    Returns:
        (n, 3, 4, B) the top three rows of the world transforms.
    """
    T = torch.addmm(am12, bigm_t12, z.t()).view(n_nodes, 3, 4, z.shape[0])
    for a in anc:
        T = compose_affine(T.index_select(0, a), T)
    return T


def compose_affine(A: Tensor, C: Tensor) -> Tensor:
    """Products `A[i] @ C[i]` of affine transforms stored batch-innermost.

    Args:
        A, C: (n, 3, 4, B) the top three rows of 4x4 transforms whose last row is 0 0 0 1.

    Returns:
        (n, 3, 4, B): three broadcast multiply-adds (no 4x4x4 product is materialised).
    """
    out = A[:, :, 0:1] * C[:, 0:1]
    out.addcmul_(A[:, :, 1:2], C[:, 1:2]).addcmul_(A[:, :, 2:3], C[:, 2:3])
    out[:, :, 3].add_(A[:, :, 3])
    return out
