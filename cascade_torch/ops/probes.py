"""Pose-indexed depth probes (the paper's Eq. 6-7), as pure scriptable kernels.

A probe is an offset fixed in an anchor joint's frame. Under a pose the probes of
a feature set are one product of the anchors' stacked `[R | p]` rows with a sparse
coefficient matrix `A` (`probe_offsets`); each probe is then projected to its
nearest pixel, the depth there is read from a flattened image, and pairs of probe
depths are combined into feature values (`combine_probes`).

Two projections exist on purpose. The eager model projects camera-frame points
through the intrinsics (`project_probes`); the runtime folds the camera (and the
+0.5 of nearest-pixel rounding) into its joint transforms, so its probe rows are
already homogeneous pixel coordinates (`project_folded`). Everything after the
projection (gather, combination) is the same code for both.
"""

from typing import Tuple

import torch
from torch import Tensor

# BACKGROUND (100 m) spelled out: TorchScript cannot read module globals of the package.
_BACKGROUND = 100.0


def probe_offsets(slot: Tensor, offsets: Tensor, n_anchors: int) -> Tensor:
    """Coefficient matrix of `transform_probes`: probe p's homogeneous offset on its anchor.

    Args:
        slot: (P,) long anchor slot (0..n_anchors-1) of each probe.
        offsets: (P, 3) offsets in the anchor's frame, metres.
        n_anchors: U, the number of anchor slots.

    Returns:
        (4 U, P) float32 (offsets' float dtype); row `4 u + k` holds offset
        coordinate k (k < 3) or 1 (k = 3) of the probes anchored at slot u, 0 elsewhere.
    """
    off = offsets.float()
    n = slot.shape[0]
    A = torch.zeros(n_anchors, 4, n, dtype=off.dtype, device=off.device)
    cols = torch.arange(n, device=off.device)
    A[slot, 0, cols] = off[:, 0]
    A[slot, 1, cols] = off[:, 1]
    A[slot, 2, cols] = off[:, 2]
    A[slot, 3, cols] = 1.0
    return A.reshape(4 * n_anchors, n)


def probe_matrix(joint_a: Tensor, joint_b: Tensor, offset_a: Tensor, offset_b: Tensor) -> Tuple[Tensor, Tensor]:
    """The distinct anchor joints of F probe pairs and their `probe_offsets` matrix.

    Args:
        joint_a, joint_b: (F,) long anchor joint of each probe.
        offset_a, offset_b: (F, 3) offsets in the anchors' frames, metres.

    Returns:
        anchors: (U,) long distinct anchor joints, sorted.
        A: (4 U, 2 F) float32; columns 0..F-1 are the `a` probes, F..2F-1 the `b` probes.
    """
    joints = torch.cat([joint_a, joint_b])
    anchors = torch.unique(joints, sorted=True)
    slot = torch.searchsorted(anchors, joints)
    return anchors, probe_offsets(slot, torch.cat([offset_a, offset_b], 0), anchors.shape[0])


def anchor_rows(R: Tensor, p: Tensor, anchors: Tensor) -> Tensor:
    """The anchors' `[R | p]` rows, coordinate-major, as `transform_probes` takes them.

    Args:
        R: (B, J, 3, 3) joint world rotations. p: (B, J, 3) joint positions.
        anchors: (U,) long.

    Returns:
        (3 B, 4 U): row `c B + b`, column `4 u + k` is `R[b, anchors[u], c, k]` (k < 3)
        or `p[b, anchors[u], c]` (k = 3).
    """
    B = p.shape[0]
    M = torch.cat([R[:, anchors], p[:, anchors].unsqueeze(-1)], -1)  # (B, U, 3, 4)
    return M.permute(2, 0, 1, 3).reshape(3 * B, 4 * anchors.shape[0])


def transform_probes(M: Tensor, A: Tensor) -> Tensor:
    """Probe positions `p_i + R_i @ offset` of all probes, for every frame, in one matmul.

    Args:
        M: (3 B, 4 U) anchor rows (`anchor_rows`; the runtime's camera-premultiplied
            transforms give homogeneous pixel rows instead). A: (4 U, P) from `probe_offsets`.

    Returns:
        (3 B, P): row `c B + b` is coordinate c of frame b's probes (view it as (3, B, P)).
    """
    return torch.mm(M, A)


def probe_points(R: Tensor, p: Tensor, anchors: Tensor, A: Tensor) -> Tensor:
    """World probe positions `p_i + R_i @ offset` for all probes.

    Args:
        R: (B, J, 3, 3) joint world rotations. p: (B, J, 3) joint positions.
        anchors: (U,) long. A: (4 U, P) from `probe_matrix`.

    Returns:
        (3, B, P) probe coordinates x, y, z (coordinate first, so each is contiguous), metres.
    """
    return transform_probes(anchor_rows(R, p, anchors).to(A.dtype), A).view(3, p.shape[0], A.shape[1])


def project_probes(X: Tensor, intrinsics: Tensor, height: int, width: int) -> Tuple[Tensor, Tensor, Tensor]:
    """Nearest pixel of each camera-frame probe.

    Args:
        X: (3, B, P) points in the camera frame, metres.
        intrinsics: (4,) fx, fy, cx, cy.
        height, width: image size.

    Returns:
        u, v: (B, P) long pixel column / row (floor(x + 0.5), clamped into the image);
        inside: (B, P) bool, False for probes behind the camera or off the image.
    """
    x, y, z = X[0], X[1], X[2]
    front = z > 1e-6
    zs = torch.where(front, z, torch.ones_like(z))
    uf = torch.floor(intrinsics[0] * x / zs + intrinsics[2] + 0.5)
    vf = torch.floor(intrinsics[1] * y / zs + intrinsics[3] + 0.5)
    inside = front & (uf >= 0) & (uf <= width - 1) & (vf >= 0) & (vf <= height - 1)
    u = uf.clamp(0, width - 1).long()
    v = vf.clamp(0, height - 1).long()
    return u, v, inside


def folded_camera(fx: float, fy: float, cx: float, cy: float, shift: float) -> Tensor:
    """The camera matrix the runtime folds into its joint transforms (`project_folded`).

    `floor(u w / w)` of the product with a camera-frame point is its pixel column for
    `shift` 0.5 (nearest pixel) and its column in an image padded by one pixel for 1.5.

    Args:
        fx, fy, cx, cy: intrinsics in pixels.
        shift: added to the principal point, pixels.

    Returns:
        (4, 4) float64 `[[fx, 0, cx + shift, 0], [0, fy, cy + shift, 0], [0, 0, 1, 0], [0, 0, 0, 1]]`.
    """
    return torch.tensor([[fx, 0.0, cx + shift, 0.0], [0.0, fy, cy + shift, 0.0], [0.0, 0.0, 1.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)


def project_folded(uvw: Tensor, height: int, width: int) -> Tuple[Tensor, Tensor]:
    """Flat pixel index of probes given in camera-folded homogeneous pixel coordinates.

    The runtime premultiplies its transforms by `[[fx, 0, cx + 0.5], [0, fy, cy + 0.5],
    [0, 0, 1]]`, so `floor(u w / w)` is the nearest pixel column. Behind the camera
    w is clamped to 1e-6, so |u| is huge and the probe counts as off the image.

    Args:
        uvw: (3, B, P) rows u w, v w, w.
        height, width: image size.

    Returns:
        index: (B, P) long `v * width + u` (clamped into the image).
        inside: (B, P) bool, False off the image.
    """
    uv = torch.floor_(uvw[0:2] / uvw[2].clamp_min(1e-6))
    u, v = uv[0], uv[1]
    # scalar bounds: much faster than tensor bounds
    uc = u.clamp(0.0, width - 1.0)
    vc = v.clamp(0.0, height - 1.0)
    inside = (uc == u).logical_and_(vc == v)
    # the index is formed in float32, where it stays exact (below 2**24)
    return torch.add(uc, vc, alpha=width).long(), inside


def gather_depth(depth_flat: Tensor, index: Tensor, inside: Tensor, background: float = _BACKGROUND) -> Tensor:
    """Depth at flat pixel indices, one gather per frame row; `background` where not `inside`.

    Args:
        depth_flat: (B, H W) float32 metres (row-major images, one per row).
        index: (B, P) long flat pixel index `v * W + u` into each frame's own row.
        inside: (B, P) bool (or broadcastable to it).
        background: the value of probes off the image, metres.

    Returns:
        (B, P) float32 metres.
    """
    return torch.where(inside, depth_flat.gather(1, index), background)


def read_image(depth: Tensor, u: Tensor, v: Tensor, inside: Tensor) -> Tensor:
    """Depth at pixels of full images; `BACKGROUND` where `inside` is False.

    Args:
        depth: (B, H, W) float32 metres. u, v, inside: (B, P) from `project_probes`.

    Returns:
        (B, P) float32 metres.
    """
    B, H, W = depth.shape
    return gather_depth(depth.reshape(B, H * W), v * W + u, inside)


def relative_depth(d: Tensor, z: Tensor, clip: float) -> Tensor:
    """How far behind each probe the surface lies, clamped: `clamp(d - z, -clip, clip)`.

    Args:
        d: (..., P) depth read at each probe, metres. z: (..., P) the probe's own depth.
        clip: metres, > 0.

    Returns:
        (..., P) float32.
    """
    return (d - z).clamp(-clip, clip)


def combine_probes(d: Tensor, z: Tensor, mode: int, clip: float) -> Tensor:
    """Feature values from the depths read at the 2F probes.

    Args:
        d: (B, 2 F) depth read at each probe (a probes first).
        z: (B, 2 F) each probe's own depth (camera z).
        mode: 0 = Eq. 6, `d_a - d_b`; 1 = "relative", `c(d_a - z_a) - c(d_b - z_b)` with
            `c` clamping to [-clip, clip] (`relative_depth`): the value then says where
            the body lies relative to the current estimate, which generalised better
            to unseen clips (an extension of the paper).
        clip: metres, for mode 1.

    Returns:
        (B, F) float32.
    """
    F = d.shape[1] // 2
    if mode == 1:
        d = relative_depth(d, z, clip)
    return d[:, :F] - d[:, F:]


def features_from_image(
    depth: Tensor, R: Tensor, p: Tensor, anchors: Tensor, A: Tensor, intrinsics: Tensor,
    mode: int = 0, clip: float = 0.5,
) -> Tensor:
    """Eq. 6 for full images (or its relative variant, see `combine_probes`).

    Args:
        depth: (B, H, W) float32 metres. R: (B, J, 3, 3). p: (B, J, 3).
        anchors, A: from `probe_matrix`. intrinsics: (4,) fx, fy, cx, cy.
        mode, clip: see `combine_probes`.

    Returns:
        (B, F) float32.
    """
    X = probe_points(R, p, anchors, A)
    u, v, inside = project_probes(X, intrinsics, depth.shape[1], depth.shape[2])
    d = read_image(depth, u, v, inside)
    return combine_probes(d, X[2], mode, clip)
