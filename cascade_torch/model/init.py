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
`valid = False`; no NaN, no exception. The kernels (foreground test, selection,
back-projection, mean shift) are `ops.foreground`'s, shared with the runtime and
the body-part baseline.
"""

from typing import Optional, Tuple, Union

import torch
from torch import Tensor

from ..data.compact import CompactDepth, DepthSource, SpilledDepth
from ..ops.foreground import evenly_spaced_ranks, grid_rays, is_foreground, mean_shift, mean_shift_cm, pixel_rays
from ..ops.foreground import foreground_points as grid_foreground_points
from ..skeleton.definition import Skeleton
from .features import _intrinsics

DEFAULT_ROOT = (0.0, 0.0, 2.5)


def foreground_points(depth: Tensor, intrinsics: Tensor, stride: int = 4,
                      n_points: int = 256) -> Tuple[Tensor, Tensor]:
    """Subsampled foreground point cloud of full depth images (`ops.foreground.foreground_points`).

    Args:
        depth: (B, H, W) float32 metres, `BACKGROUND` (or <= 0, or NaN) where empty.
        intrinsics: (4,) float32 fx, fy, cx, cy.
        stride: grid spacing in pixels.
        n_points: M points per frame.

    Returns:
        points: (B, M, 3) camera-frame metres (zeros for empty frames).
        count: (B,) long foreground grid pixels per frame.
    """
    rays = grid_rays(intrinsics, depth.shape[1], depth.shape[2], stride)
    pts4, count = grid_foreground_points(depth, rays, stride, n_points)
    return pts4[:, :3].transpose(1, 2), count


POINTS_CHUNK = 512
"""Frames per pass of `foreground_points_compact` inside `root_mode` (bounds its temporaries)."""


def foreground_points_compact(src: Union[CompactDepth, SpilledDepth], intrinsics: Tensor, stride: int = 4,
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
    for a in range(0, B, chunk):
        sub = src.select(torch.arange(a, min(B, a + chunk))).loaded()  # read from a file if spilled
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
        t = evenly_spaced_ranks(count, n_points)
        pos = torch.searchsorted(cs, base.unsqueeze(1) + t + 1).clamp(max=max(frame.shape[0] - 1, 0))
        ok = (count > 0).unsqueeze(1)
        if frame.shape[0] == 0:
            continue
        z = torch.where(ok, d[pos], torch.zeros(1))
        uu, vv = u[pos].to(torch.float32), v[pos].to(torch.float32)
        rx, ry = pixel_rays(uu, vv, intrinsics)
        pts[a: a + b] = torch.stack([rx * z, ry * z, z], -1)
        cnt[a: a + b] = count
    return pts, cnt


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
        rays = grid_rays(intr, H, W, stride)
        for a in range(0, B, chunk):
            pts4, cnt = grid_foreground_points(depth[a: a + chunk].float(), rays, stride, n_points)
            modes.append(mean_shift_cm(pts4, bandwidth, iters))
            counts.append(cnt)
        if B == 0:
            return torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64)
        return torch.cat(modes), torch.cat(counts)
    if (depth.height, depth.width) != (H, W):
        raise ValueError(f"compact depth is {(depth.height, depth.width)}, camera expects {(H, W)}")
    # Points and mean shift chunk by chunk: the points of every frame at once would take
    # 12 KB a frame (1024 points), 1.9 GB for 159 K frames. The decoder's temporaries (about
    # 400 KB a frame for its int64 pixel indices) are bounded by a smaller chunk of its own;
    # it works pixel by pixel, so its chunk does not change a bit, and the mean shift sees
    # the same `chunk`-frame batches as before.
    if len(depth) == 0:
        return torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64)
    modes, counts = [], []
    for a in range(0, len(depth), chunk):
        sub = depth.select(torch.arange(a, min(len(depth), a + chunk)))
        pts, cnt = foreground_points_compact(sub, intr, stride, n_points, min(chunk, POINTS_CHUNK))
        modes.append(mean_shift(pts, bandwidth, iters))
        counts.append(cnt)
    return torch.cat(modes), torch.cat(counts)


def fit_root_offset(mode: Tensor, count: Tensor, q_star: Tensor) -> Tensor:
    """Mean `q*_root - mode` over frames with foreground: (3,) float32 metres."""
    ok = count > 0
    if not bool(ok.any()):
        return torch.zeros(3)
    return (q_star[ok, 0:3].double() - mode[ok].double()).mean(0).float()
