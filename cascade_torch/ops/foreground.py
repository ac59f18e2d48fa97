"""Foreground point clouds and their mean-shift mode, as pure scriptable kernels.

The cascade's initial pose (paper §4.3) and the body-part baseline both start from
the foreground of a depth image: which pixels hold a body (`is_foreground`), a
fixed-size, deterministic subsample of them in row-major order (`evenly_spaced_ranks`,
`select_foreground`, `foreground_points` for a strided grid), their back-projection
into the camera frame (`pixel_rays`, `grid_rays`), and the mode of the cloud by
Gaussian-kernel mean shift (`mean_shift`, `mean_shift_cm`). The eager model, the
compact-storage training path and the runtime call the same functions.
"""

from typing import Tuple

import torch
from torch import Tensor


def is_foreground(depth: Tensor, far: float = 50.0) -> Tensor:
    """Where a depth image holds a surface: `0 < depth < far`.

    Args:
        depth: any shape, metres; NaN counts as background.
        far: exclusive upper bound, metres; the default 50 m is half of `BACKGROUND`
            (a literal: TorchScript cannot read module globals).

    Returns:
        bool, the shape of `depth`.
    """
    return (depth > 0) & (depth < far)


def evenly_spaced_ranks(count: Tensor, n_points: int, repeat: bool = True) -> Tensor:
    """Ranks of `n_points` evenly spaced entries among each row's `count` foreground entries.

    `t = floor((i + 1/2) count / M)` for i < M, integer-exact. With fewer than M
    entries this repeats some (`repeat=True`), or takes each once in order, `t = i`
    (`repeat=False`; ranks from `count` on are then padding the caller masks).

    Args:
        count: (B,) long foreground entries per row.
        n_points: M >= 1.
        repeat: how to fill rows with fewer than M entries (see above).

    Returns:
        (B, M) long 0-based ranks.
    """
    i = torch.arange(n_points, dtype=torch.int64, device=count.device)
    t = ((2 * i + 1).unsqueeze(0) * count.unsqueeze(1)) // (2 * n_points)
    if not repeat:
        t = torch.where(count.unsqueeze(1) > n_points, t, i.unsqueeze(0))
    return t


def select_foreground(fg: Tensor, n_points: int, repeat: bool = True) -> Tuple[Tensor, Tensor]:
    """Positions of the evenly spaced foreground entries of each row (`evenly_spaced_ranks`).

    Args:
        fg: (B, L) bool, row-major foreground.
        n_points: M.
        repeat: see `evenly_spaced_ranks`.

    Returns:
        pos: (B, M) long positions in [0, L) (clamped: rows without foreground, and
            padding ranks, give L - 1);
        count: (B,) long number of foreground entries.
    """
    c = torch.cumsum(fg.to(torch.int64), 1)
    count = c[:, -1]
    t = evenly_spaced_ranks(count, n_points, repeat)
    pos = torch.searchsorted(c, t + 1)
    return pos.clamp(max=fg.shape[1] - 1), count


def pixel_rays(u: Tensor, v: Tensor, intrinsics: Tensor) -> Tuple[Tensor, Tensor]:
    """The factors that turn a pixel's depth z into its camera-frame x and y.

    `x = rx * z`, `y = ry * z` is the back-projection of pixel (u, v) at depth z
    (rounding exactly as `(u - cx) / fx * z`).

    Args:
        u, v: pixel column and row, float (any shape, broadcastable).
        intrinsics: (4,) fx, fy, cx, cy.

    Returns:
        rx, ry: `(u - cx) / fx`, `(v - cy) / fy`.
    """
    return (u - intrinsics[2]) / intrinsics[0], (v - intrinsics[3]) / intrinsics[1]


def grid_rays(intrinsics: Tensor, height: int, width: int, stride: int) -> Tensor:
    """`pixel_rays` of every pixel of the `stride`-spaced grid, row-major.

    Args:
        intrinsics: (4,) float32 fx, fy, cx, cy. height, width: the image. stride: grid spacing.

    Returns:
        (2, Hg * Wg), Hg = ceil(height / stride), Wg = ceil(width / stride): rows rx, ry.
    """
    Hg, Wg = (height + stride - 1) // stride, (width + stride - 1) // stride
    u = torch.arange(Wg, dtype=intrinsics.dtype, device=intrinsics.device) * stride
    v = torch.arange(Hg, dtype=intrinsics.dtype, device=intrinsics.device) * stride
    x, y = pixel_rays(u, v, intrinsics)
    return torch.stack([x.unsqueeze(0).expand(Hg, Wg), y.unsqueeze(1).expand(Hg, Wg)]).reshape(2, Hg * Wg)


def foreground_points(depth: Tensor, rays: Tensor, stride: int, n_points: int) -> Tuple[Tensor, Tensor]:
    """The evenly spaced foreground points of a strided pixel grid, back-projected.

    The foreground grid pixels of each frame (`is_foreground`, row-major) are thinned
    to `n_points` evenly spaced ones (`evenly_spaced_ranks`, repeats when fewer). The
    t-th foreground grid pixel of a frame is row `start + t` of the foreground's
    (frame, row, col) list, so the subsample needs one pass over the grid instead of
    a cumulative sum, a copy and a binary search per point (`select_foreground`).

    Args:
        depth: (B, H, W) float32 metres, `BACKGROUND` (or <= 0, or NaN) where empty.
        rays: (2, Hg Wg) from `grid_rays` for this image size and stride.
        stride: grid spacing in pixels.
        n_points: M points per frame.

    Returns:
        points: (B, 4, M) coordinate-major rows x, y, z, 1 (the layout `mean_shift_cm`
            takes), camera-frame metres, zeros (and ones) for frames without foreground.
        count: (B,) long foreground grid pixels per frame.
    """
    B, H, W = depth.shape[0], depth.shape[1], depth.shape[2]
    Hg, Wg = (H + stride - 1) // stride, (W + stride - 1) // stride
    G = Hg * Wg
    dev = depth.device
    # nonzero costs per element scanned and a person covers a few per cent of the grid:
    # find the runs of the grid rows that hold a candidate (minimum < 50 m, or NaN, which
    # `>=` fails), then test only their grid pixels with `is_foreground`
    L = 0
    if B * H * W >= 131072:
        for run in (32, 16, 8):
            if L == 0 and W % run == 0 and run % stride == 0:
                L = run
    if L > 0:
        # runs of L image pixels of the grid rows, read in place: a compact copy of a large
        # grid (a fresh output, written to memory) costs more than the rest of this
        # function (this way: one 512 x 424 frame 292 -> 266 us, 128 of them 349 -> 224 us
        # per frame, 128 frames of 256 x 212 90 -> 77 us per frame); the off-grid pixels
        # of a run only add candidates. A small image stays in cache, and there the copy
        # needs fewer operations.
        nl = W // L
        runs = torch.nonzero(torch.logical_not(depth[:, ::stride].unflatten(2, (nl, L)).amin(3) >= 50.0)
                             .view(-1)).squeeze(1)  # flat (frame, row, run)
        frame = torch.div(runs, Hg * nl, rounding_mode="floor")
        rem = runs - frame * (Hg * nl)  # row * nl + run
        row = torch.div(rem, nl, rounding_mode="floor")
        col = rem - row * nl
        k = L // stride  # grid pixels per run, a power of two (L is, and stride divides it)
        shift = 0
        while (1 << shift) < k:
            shift += 1
        # the runs' pixels, copied whole (a row copy per run, not an index per pixel)
        px = depth.reshape(-1, L).index_select(0, (frame * H + row * stride) * nl + col)[:, ::stride]
        px = px.contiguous().view(-1)  # (run, grid pixel), flat
        hit = torch.nonzero(is_foreground(px)).squeeze(1)
        zc = px.index_select(0, hit)
        cand = (frame * G + row * Wg + col * k).index_select(0, torch.bitwise_right_shift(hit, shift)) \
            + torch.bitwise_and(hit, k - 1)
    else:
        # a compact copy of the grid, scanned in runs of 8 grid pixels (the tail past the
        # last full run is always a candidate)
        flat = depth[:, ::stride, ::stride].contiguous().view(-1)
        n = flat.shape[0]
        n8 = n - n % 8
        runs = torch.nonzero(torch.logical_not(flat[:n8].view(-1, 8).amin(1) >= 50.0)).squeeze(1)
        cidx = torch.add(torch.arange(8, dtype=torch.int64, device=dev), runs.unsqueeze(1), alpha=8).view(-1)
        if n8 < n:
            cidx = torch.cat([cidx, torch.arange(n8, n, dtype=torch.int64, device=dev)])
        vals = torch.take(flat, cidx)
        keep = torch.nonzero(is_foreground(vals)).squeeze(1)
        cand = cidx.index_select(0, keep)
        zc = vals.index_select(0, keep)
    # cand: flat (frame, row, col) grid index of the foreground, sorted; zc: its depth
    # a sentinel past the last frame keeps the list non-empty without a branch on its
    # (data-dependent) length, so that torch.export can trace this function
    cand = torch.cat([cand, torch.full((1,), B * G, dtype=torch.int64, device=dev)])
    zc = torch.cat([zc, torch.zeros(1, dtype=depth.dtype, device=dev)])
    N = cand.shape[0]
    # one binary search per frame boundary
    bounds = torch.searchsorted(cand, torch.arange(B + 1, dtype=torch.int64, device=dev) * G)
    count = bounds[1:] - bounds[:-1]
    ones = torch.ones(B, 1, n_points, dtype=depth.dtype, device=dev)
    t = evenly_spaced_ranks(count, n_points)
    sel = (bounds[:-1].unsqueeze(1) + t).clamp(max=N - 1).view(-1)
    pos = cand.index_select(0, sel).view(B, 1, n_points)
    z = torch.where((count > 0).view(B, 1, 1), zc.index_select(0, sel).view(B, 1, n_points),
                    torch.zeros(1, dtype=depth.dtype))
    # grid pixel within its frame (a frame without foreground reads its neighbour's: z = 0
    # there); table lookups instead of integer division
    local = (pos - (torch.arange(B, dtype=torch.int64, device=dev) * G).view(B, 1, 1)).clamp(0, G - 1)
    x = torch.take(rays[0], local) * z
    y = torch.take(rays[1], local) * z
    return torch.cat([x, y, z, ones], 1), count


def mean_shift(points: Tensor, bandwidth: float = 0.15, iters: int = 10) -> Tensor:
    """Mode of each point cloud by Gaussian-kernel mean shift, started at the median.

    Ten iterations at the default bandwidth do not reach the mode (the shift is still
    millimetres per step), so the start matters: starting at the median of a 128-point
    subsample instead took the quick experiment (seed 3) from 7.4 to 8.1 cm.

    Args:
        points: (B, M, 3) metres.
        bandwidth: kernel standard deviation h, metres.
        iters: fixed number of iterations (each costs O(M)).

    Returns:
        (B, 3) modes, metres.
    """
    pt = points.transpose(1, 2)
    return mean_shift_cm(torch.cat([pt, torch.ones_like(pt[:, :1])], 1), bandwidth, iters)


def mean_shift_cm(pt4: Tensor, bandwidth: float = 0.15, iters: int = 10) -> Tensor:
    """`mean_shift` of coordinate-major homogeneous points, the layout `foreground_points` returns.

    Args:
        pt4: (B, 4, M) rows x, y, z, 1, metres.
        bandwidth: kernel standard deviation h, metres.
        iters: fixed number of iterations.

    Returns:
        (B, 3) modes, metres.
    """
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


def person_found(points: Tensor, count: Tensor, min_points: int, near: float, far: float) -> Tensor:
    """Whether each frame shows a person: enough foreground, at a depth the camera measures.

    Empty, all-background, NaN, inf and zero frames have no foreground (`is_foreground`);
    frames in other units (centimetres, millimetres read as metres) have none either or
    their surfaces lie outside [near, far].

    Args:
        points: (B, 4, M) from `foreground_points` (rows x, y, z, 1).
        count: (B,) long foreground grid pixels per frame.
        min_points: fewer foreground grid pixels count as no person.
        near, far: the camera's depth range, metres; the median foreground depth must lie in it.

    Returns:
        (B,) bool.
    """
    z = points[:, 2]
    med = z.median(dim=1).values
    finite = torch.isfinite(points[:, 0:3]).all(2).all(1)
    return (count >= min_points) & (med >= near) & (med <= far) & finite
