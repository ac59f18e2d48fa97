"""Initial pose of the cascade (paper §4.3): an A-pose placed at the body by mean shift.

Every training and test frame starts from the same A-pose facing the camera (root
rotation 0); only the root position differs. It is the mode of the frame's
foreground point cloud found by mean shift (Comaniciu & Meer 2002, Gaussian
kernel), started at the coordinate-wise median, then moved from the visible
surface of the torso (where the mode lands) to the pelvis by a fixed offset: by
default `(0, height_offset, depth_offset)` (down and away from the camera), or the
mean `q*_root - mode` over a training set (`fit_root_offset`), which is what
`CascadeFitter` stores in the model.

The point cloud is a fixed-size, deterministic subsample: the foreground pixels
of a `stride`-spaced pixel grid, in row-major order, thinned to `n_points` evenly
spaced ones (repeats if fewer). The selection depends only on which grid pixels
are foreground, so the full-image path (`foreground_points`, scriptable) and the
compact-storage path (`foreground_points_compact`, training) give identical
points. A frame without foreground gets the root at `default_root` and
`valid = False`; no NaN, no exception.
"""

from typing import Optional, Tuple

import torch
from torch import Tensor

from .features import CompactDepth, DepthSource, _intrinsics
from ..skeleton.definition import Skeleton

DEFAULT_ROOT = (0.0, 0.0, 2.5)


def is_foreground(depth: Tensor) -> Tensor:
    """0 < depth < BACKGROUND / 2 (50 m) as bool; NaN is background."""
    return (depth > 0) & (depth < 50.0)  # a literal: TorchScript cannot read module globals


def _select(fg: Tensor, n_points: int) -> Tuple[Tensor, Tensor]:
    """Evenly spaced foreground entries of each row.

    Args:
        fg: (B, L) bool, row-major grid foreground.
        n_points: M.

    Returns:
        pos: (B, M) long positions in [0, L) (0 where a row has no foreground);
        count: (B,) long number of foreground entries.
    """
    c = torch.cumsum(fg.to(torch.int64), 1)
    count = c[:, -1]
    i = torch.arange(n_points, dtype=torch.int64, device=fg.device)
    # the t-th foreground entry (0-based) for t = floor((i + 1/2) n / M), integer-exact
    t = ((2 * i + 1).unsqueeze(0) * count.unsqueeze(1)) // (2 * n_points)
    pos = torch.searchsorted(c, t + 1)
    return pos.clamp(max=fg.shape[1] - 1), count


def foreground_points(depth: Tensor, intrinsics: Tensor, stride: int = 4,
                      n_points: int = 256) -> Tuple[Tensor, Tensor]:
    """Subsampled foreground point cloud of full depth images.

    Args:
        depth: (B, H, W) float32 metres, `BACKGROUND` (or <= 0, or NaN) where empty.
        intrinsics: (4,) fx, fy, cx, cy.
        stride: grid spacing in pixels.
        n_points: M points per frame.

    Returns:
        points: (B, M, 3) camera-frame metres (zeros for empty frames).
        count: (B,) long foreground grid pixels per frame.
    """
    g = depth[:, ::stride, ::stride]
    B, Hg, Wg = g.shape[0], g.shape[1], g.shape[2]
    flat = g.reshape(B, Hg * Wg)
    fg = is_foreground(flat)
    pos, count = _select(fg, n_points)
    z = torch.gather(flat, 1, pos)
    u = (pos % Wg).to(depth.dtype) * stride
    v = torch.div(pos, Wg, rounding_mode="floor").to(depth.dtype) * stride
    ok = (count > 0).unsqueeze(1)
    z = torch.where(ok, z, torch.zeros_like(z))
    x = (u - intrinsics[2]) / intrinsics[0] * z
    y = (v - intrinsics[3]) / intrinsics[1] * z
    return torch.stack([x, y, z], -1), count


def foreground_points_compact(src: CompactDepth, intrinsics: Tensor, stride: int = 4,
                              n_points: int = 256, chunk: int = 4096) -> Tuple[Tensor, Tensor]:
    """`foreground_points` for compact storage, reading only the grid pixels in each crop.

    Grid pixels outside a frame's crop are background, so walking the crop's grid
    pixels row by row visits the foreground in the same order as the full grid.
    The crops' grid pixels of a chunk of frames are laid out back to back (no
    padding to the largest crop); one cumulative sum over them serves every frame.

    Returns:
        points: (B, M, 3) float32; count: (B,) long. Identical to `foreground_points`
        on the decompressed images.
    """
    B = len(src)
    pts = torch.zeros(B, n_points, 3)
    cnt = torch.zeros(B, dtype=torch.int64)
    s = stride
    i = torch.arange(n_points, dtype=torch.int64)
    for a in range(0, B, chunk):
        sub = src.select(torch.arange(a, min(B, a + chunk)))
        b = len(sub)
        bb = sub.bboxes[sub.indices]  # (b, 4) x0, y0, w, h
        c0 = torch.div(bb[:, 0] + s - 1, s, rounding_mode="floor")
        r0 = torch.div(bb[:, 1] + s - 1, s, rounding_mode="floor")
        nc = (torch.div(bb[:, 0] + bb[:, 2] - 1, s, rounding_mode="floor") - c0 + 1).clamp(min=0)
        nr = (torch.div(bb[:, 1] + bb[:, 3] - 1, s, rounding_mode="floor") - r0 + 1).clamp(min=0)
        n = nr * nc
        nc = nc * (n > 0) + (n == 0)  # avoid dividing by 0 below (those frames have no pixels)
        frame = torch.repeat_interleave(torch.arange(b), n)  # (T,)
        start = torch.cumsum(n, 0) - n
        local = torch.arange(frame.shape[0]) - start[frame]
        u = (c0[frame] + local % nc[frame]) * s
        v = (r0[frame] + torch.div(local, nc[frame], rounding_mode="floor")) * s
        idx = sub.offsets[sub.indices][frame] + (v - bb[frame, 1]) * bb[frame, 2] + (u - bb[frame, 0])
        d = sub.read_flat(idx)  # (T,) metres, BACKGROUND where no reading
        fg = is_foreground(d)
        cs = torch.cumsum(fg.to(torch.int64), 0)
        cs0 = torch.cat([torch.zeros(1, dtype=torch.int64), cs])
        base = cs0[start]
        count = cs0[start + n] - base
        t = ((2 * i + 1).unsqueeze(0) * count.unsqueeze(1)) // (2 * n_points)
        pos = torch.searchsorted(cs, base.unsqueeze(1) + t + 1).clamp(max=max(frame.shape[0] - 1, 0))
        ok = (count > 0).unsqueeze(1)
        if frame.shape[0] == 0:
            continue
        z = torch.where(ok, d[pos], torch.zeros(1))
        uu, vv = u[pos].to(torch.float32), v[pos].to(torch.float32)
        x = (uu - intrinsics[2]) / intrinsics[0] * z
        y = (vv - intrinsics[3]) / intrinsics[1] * z
        pts[a: a + b] = torch.stack([x, y, z], -1)
        cnt[a: a + b] = count
    return pts, cnt


def mean_shift(points: Tensor, bandwidth: float = 0.15, iters: int = 10) -> Tensor:
    """Mode of each point cloud by Gaussian-kernel mean shift, started at the median.

    Ten iterations at the default bandwidth do not reach the mode (the shift is still
    millimetres per step), so the start matters: starting at the median of a 128-point
    subsample instead took the quick experiment (seed 3) from 7.4 to 8.1 cm.

    Args:
        points: (B, M, 3).
        bandwidth: kernel standard deviation h, metres.
        iters: fixed number of iterations (each costs O(M)).

    Returns:
        (B, 3) modes.
    """
    pt = points.transpose(1, 2)
    return mean_shift_cm(torch.cat([pt, torch.ones_like(pt[:, :1])], 1), bandwidth, iters)


def mean_shift_cm(pt4: Tensor, bandwidth: float = 0.15, iters: int = 10) -> Tensor:
    """`mean_shift` of coordinate-major homogeneous points pt4 (B, 4, M) (rows x, y, z, 1)."""
    m0 = torch.median(pt4[:, :3], dim=2).values  # (B, 3)
    # centred, so the expanded distance below loses few digits; the row of ones makes one
    # matmul give the kernel-weighted sum and the total weight
    pt4 = pt4 - torch.cat([m0, torch.zeros_like(m0[:, :1])], 1).unsqueeze(2)
    pc = pt4[:, :3]  # row-contiguous, as the products below want
    inv = -0.5 / (bandwidth * bandwidth)
    pp = (pc * pc).sum(1) * inv  # (B, M)
    if pt4.shape[0] <= 8:
        # few frames: operations, not elements, cost; the logit inv |p - m|^2 is one
        # product of the row [m, 1, |m|^2] with the rows [-2 inv p, inv |p|^2, inv], and
        # the weighted sums one product with the points (their last entry is the weight)
        B = pt4.shape[0]
        P5 = torch.cat([pc * (-2.0 * inv), pp.unsqueeze(1), torch.full_like(pp, inv).unsqueeze(1)], 1)
        ptT = pt4.transpose(1, 2).contiguous()  # (B, M, 4)
        one = torch.ones(B, 1, 1, dtype=pt4.dtype, device=pt4.device)
        m3 = torch.zeros(B, 1, 3, dtype=pt4.dtype, device=pt4.device)
        for _ in range(iters):
            mh = torch.cat([m3, one, (m3 * m3).sum(2, keepdim=True)], 2)
            s3 = torch.bmm(torch.exp(torch.bmm(mh, P5)), ptT)  # (B, 1, 4)
            w3 = s3[:, :, 3:]
            m3 = torch.where(w3 > 0, s3[:, :, :3] / w3, m3)
        return m0 + m3.squeeze(1)
    m = torch.zeros_like(m0)  # (B, 3), relative to m0
    for _ in range(iters):
        # inv |p - m|^2 = inv |p|^2 - 2 inv m.p + inv |m|^2 (<= 0, so exp cannot overflow);
        # a batched matmul of B (1 x 3) rows costs more than these broadcasts
        ma = m * (-2.0 * inv)
        mm = (m * m).sum(1, keepdim=True) * inv
        logit = torch.addcmul(pp, pc[:, 0], ma[:, 0:1])
        logit = logit.addcmul_(pc[:, 1], ma[:, 1:2]).addcmul_(pc[:, 2], ma[:, 2:3]).add_(mm)
        s = torch.matmul(pt4, torch.exp(logit).unsqueeze(2)).squeeze(2)  # (B, 4)
        w = s[:, 3:]
        m = torch.where(w > 0, s[:, :3] / w.clamp_min(1e-30), m)
    return m0 + m


def pose_from_mode(mode: Tensor, count: Tensor, a_pose: Tensor, root_offset: Tensor,
                   default_root: Tensor) -> Tuple[Tensor, Tensor]:
    """A-pose q0 with the root at `mode + root_offset`; `default_root` for empty frames.

    Args:
        mode: (B, 3). count: (B,). a_pose: (38,). root_offset, default_root: (3,).

    Returns:
        q0: (B, 38); valid: (B,) bool.
    """
    valid = count > 0
    root = torch.where(valid.unsqueeze(1), mode + root_offset.to(mode.dtype), default_root.to(mode.dtype))
    q0 = a_pose.to(mode.dtype).unsqueeze(0).repeat(mode.shape[0], 1)
    q0[:, 0:3] = root
    return q0, valid


def initial_pose(
    depth: DepthSource,
    camera,
    skeleton: Skeleton,
    bandwidth: float = 0.15,
    iters: int = 10,
    depth_offset: float = 0.1,
    height_offset: float = 0.14,
    root_offset: Optional[Tensor] = None,
    stride: int = 4,
    n_points: int = 256,
) -> Tuple[Tensor, Tensor]:
    """The paper's initial pose q0 for a batch of depth frames.

    Args:
        depth: (B, H, W) float32 metres, or a `CompactDepth` of B frames.
        camera: `Camera` (fx, fy, cx, cy, width, height).
        skeleton: gives the A-pose.
        bandwidth: mean-shift kernel width, metres.
        iters: mean-shift iterations.
        depth_offset: push from the visible surface to the body centre along +z, metres.
        height_offset: shift from the mode (around the torso) down to the pelvis, +y, metres.
        root_offset: (3,) replaces `(0, height_offset, depth_offset)` when given
            (e.g. `fit_root_offset` over training data).
        stride, n_points: point-cloud subsampling (see module docstring).

    Returns:
        q0: (B, 38) float32 A-pose, root rotation 0, root at the corrected mode.
        valid: (B,) bool, False for frames with no foreground (root at 2.5 m ahead).
    """
    if bandwidth <= 0:
        raise ValueError(f"bandwidth must be > 0 metres, got {bandwidth}")
    if iters < 0 or stride < 1 or n_points < 1:
        raise ValueError(f"iters >= 0, stride >= 1, n_points >= 1 expected, got {iters}, {stride}, {n_points}")
    mode, count = root_mode(depth, camera, bandwidth, iters, stride, n_points)
    off = torch.tensor([0.0, height_offset, depth_offset]) if root_offset is None else root_offset.float()
    return pose_from_mode(mode, count, skeleton.a_pose(), off, torch.tensor(DEFAULT_ROOT))


def root_mode(depth: DepthSource, camera, bandwidth: float = 0.15, iters: int = 10, stride: int = 4,
              n_points: int = 256, chunk: int = 2048) -> Tuple[Tensor, Tensor]:
    """Mean-shift mode (B, 3) and foreground count (B,) of each frame (chunked)."""
    intr, H, W = _intrinsics(camera)
    if isinstance(depth, Tensor):
        if depth.dim() != 3 or tuple(depth.shape[1:]) != (H, W):
            raise ValueError(f"depth must have shape (B, {H}, {W}) for this camera, got {tuple(depth.shape)}")
        B = depth.shape[0]
        modes, counts = [], []
        for a in range(0, B, chunk):
            pts, cnt = foreground_points(depth[a: a + chunk].float(), intr, stride, n_points)
            modes.append(mean_shift(pts, bandwidth, iters))
            counts.append(cnt)
        if B == 0:
            return torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64)
        return torch.cat(modes), torch.cat(counts)
    if (depth.height, depth.width) != (H, W):
        raise ValueError(f"compact depth is {(depth.height, depth.width)}, camera expects {(H, W)}")
    pts, cnt = foreground_points_compact(depth, intr, stride, n_points, chunk)
    modes = torch.cat([mean_shift(pts[a: a + chunk], bandwidth, iters) for a in range(0, len(depth), chunk)]) \
        if len(depth) else torch.zeros(0, 3)
    return modes, cnt


def fit_root_offset(mode: Tensor, count: Tensor, q_star: Tensor) -> Tensor:
    """Mean `q*_root - mode` over frames with foreground: (3,) float32 metres."""
    ok = count > 0
    if not bool(ok.any()):
        return torch.zeros(3)
    return (q_star[ok, 0:3].double() - mode[ok].double()).mean(0).float()
