"""Pure tensor forward kinematics and geometric Jacobians for tree skeletons.

These functions hold no state: the tree (parents, rotation slots, offsets) comes in
as tensors, so the same code serves the `Skeleton` module and training on 200 K poses
at once. The work is done *component-major*: a pose batch is held as `(..., B)` with
the batch last, so every rotation entry, coordinate and angle is one contiguous
vector of B values and each step of FK or the Jacobian is a handful of elementwise
ops over long vectors (no 3x3 matmuls of tiny matrices). World
transforms are composed one tree level at a time (all joints of a level at once),
and the batch is cut into chunks that stay in cache. The batch-major functions
(`forward_kinematics`, `joints_and_jacobian`) wrap this for callers. Everything is
scriptable with `torch.jit.script` and works in float32 and float64.
"""


from typing import List, Optional, Tuple

import torch
from torch import Tensor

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


def forward_kinematics(
    q: Tensor,
    offsets: Tensor,
    rot_dof: Tensor,
    rot_axis: Tensor,
    level_parents: List[Tensor],
    level_sizes: List[int],
    need_rotations: bool = True,
    axis_tables: Optional[List[Tensor]] = None,
    chunk: int = CHUNK,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Batch-major FK: world rotations and positions of every joint in level order.

    Args:
        q: (B, n_dof) joint coordinates; `q[:, 0:3]` is the root translation.
        offsets: (B, J, 3) or (1, J, 3) each joint's origin in its parent's frame.
        rot_dof, rot_axis, level_parents, level_sizes: see `forward_kinematics_cm`.
        need_rotations: also return R (else an empty tensor).
        axis_tables: `[col_a, col_b, twist_dof, twist_sign]` of `dof_axes_cm` to also
            return the world axes of the D rotational DOFs; None: no axes.
        chunk: poses per cache-sized chunk.

    Returns:
        R: (B, J, 3, 3) world rotations (or empty). p: (B, J, 3) world positions.
        a: (B, D, 3) DOF axes (or empty).
    """
    R_out, p_out, a_out = fk_outputs(q, rot_dof.shape[0], need_rotations, axis_tables)
    forward_kinematics_chunks(q, offsets, rot_dof, rot_axis, level_parents, level_sizes, R_out, p_out, a_out,
                              [] if axis_tables is None else axis_tables, 0, q.shape[0], chunk)
    return R_out, p_out, a_out


def fk_outputs(q: Tensor, J: int, need_rotations: bool, axis_tables: Optional[List[Tensor]]
               ) -> Tuple[Tensor, Tensor, Tensor]:
    """Uninitialised R (B or 0, J, 3, 3), p (B, J, 3) and a (B or 0, D, 3) that
    `forward_kinematics_chunks` fills."""
    B = q.shape[0]
    D = 0 if axis_tables is None else axis_tables[0].shape[0]
    R_out = torch.empty(B if need_rotations else 0, J, 3, 3, dtype=q.dtype, device=q.device)
    p_out = torch.empty(B, J, 3, dtype=q.dtype, device=q.device)
    a_out = torch.empty(B if D > 0 else 0, D, 3, dtype=q.dtype, device=q.device)
    return R_out, p_out, a_out


def forward_kinematics_chunks(
    q: Tensor,
    offsets: Tensor,
    rot_dof: Tensor,
    rot_axis: Tensor,
    level_parents: List[Tensor],
    level_sizes: List[int],
    R_out: Tensor,
    p_out: Tensor,
    a_out: Tensor,
    axis_tables: List[Tensor],
    start: int,
    stop: int,
    chunk: int = CHUNK,
) -> int:
    """Fill rows `start:stop` of the `fk_outputs` (an empty R or a skips it), chunk by
    chunk; returns the number of poses done."""
    per_pose = offsets.shape[0] != 1
    off_all = offsets.permute(2, 1, 0)  # (3, J, B or 1)
    for s in range(start, stop, chunk):
        e = min(stop, s + chunk)
        qz = _with_zero_row(q[s:e])
        off = off_all[:, :, s:e] if per_pose else off_all
        R, p = forward_kinematics_cm(qz, off, rot_dof, rot_axis, level_parents, level_sizes)
        p_out[s:e] = p.permute(2, 1, 0)
        if R_out.shape[0] > 0:
            R_out[s:e] = R.permute(3, 2, 0, 1)
        if a_out.shape[0] > 0:
            a = dof_axes_cm(axis_columns(R), qz, axis_tables[0], axis_tables[1], axis_tables[2], axis_tables[3])
            a_out[s:e] = a.permute(2, 1, 0)
    return stop - start


def jacobian_outputs(q: Tensor, J: int, pair_tables: List[Tensor], out: Optional[Tensor] = None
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
    B, n = q.shape[0], q.shape[1]
    pair_joint, cols, trans_cols = pair_tables[0], pair_tables[2], pair_tables[3]
    P = pair_joint.shape[0]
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
    q: Tensor,
    offsets: Tensor,
    rot_dof: Tensor,
    rot_axis: Tensor,
    level_parents: List[Tensor],
    level_sizes: List[int],
    axis_tables: List[Tensor],
    pair_tables: List[Tensor],
    source: Tensor,
    p_out: Tensor,
    jac: Tensor,
    start: int,
    stop: int,
    chunk: int = CHUNK,
) -> int:
    """Fill rows `start:stop` of `p_out` (B, J, 3) and `jac` (B, 3 J n) (see
    `joints_and_jacobian`), chunk by chunk; returns the number of poses done."""
    col_a, col_b, twist_dof, twist_sign, dof_joint = axis_tables
    pair_joint, pair_dof = pair_tables[0], pair_tables[1]
    origin = dof_joint.index_select(0, pair_dof)
    per_pose = offsets.shape[0] != 1
    off_all = offsets.permute(2, 1, 0)
    J, P, C = rot_dof.shape[0], pair_joint.shape[0], min(stop - start, chunk)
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
        R, p = forward_kinematics_cm(qz, off, rot_dof, rot_axis, level_parents, level_sizes,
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
    q: Tensor,
    offsets: Tensor,
    rot_dof: Tensor,
    rot_axis: Tensor,
    level_parents: List[Tensor],
    level_sizes: List[int],
    axis_tables: List[Tensor],
    pair_tables: List[Tensor],
    out: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """Joint positions and the analytic geometric Jacobian in one pass.

    `dp_j/dq_k = a_k x (p_j - o_k)` for a rotational DOF k that is an ancestor of
    joint j, the unit vector `e_k` for the root translation k < 3, 0 otherwise. Only
    the non-zero (joint, DOF) pairs, under a quarter of the entries, are computed
    (component-major); each chunk of output rows is then written once, in order, by
    one gather from those values and a 0 and a 1.

    Args:
        q, offsets, rot_dof, rot_axis, level_parents, level_sizes: see `forward_kinematics`.
        axis_tables: `[col_a, col_b, twist_dof, twist_sign, dof_joint]` for the D
            rotational DOFs 3.. n_dof-1 (see `dof_axes_cm`; `dof_joint` is the joint,
            in level order, whose origin the DOF turns about).
        pair_tables: `[pair_joint, pair_dof, cols, trans_cols]`: the (P,) level-order
            joint and rotational-DOF index (0-based among the D) of each non-zero pair,
            the (3 P,) flat output columns `(3 j + c) * n_dof + k` they fill,
            coordinate-major, and the (3 J,) columns of the root translation's ones.
        out: optional (B, 3 J, n_dof) buffer for the Jacobian (see `jacobian_outputs`).

    Returns:
        p: (B, J, 3) positions in level order. jac: (B, 3 J, n_dof) with rows in the
        joint order that `cols` encodes.
    """
    B, n, J = q.shape[0], q.shape[1], rot_dof.shape[0]
    source, p_out, jac = jacobian_outputs(q, J, pair_tables, out)
    jacobian_chunks(q, offsets, rot_dof, rot_axis, level_parents, level_sizes, axis_tables, pair_tables, source,
                    p_out, jac, 0, B)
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
