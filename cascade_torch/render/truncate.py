"""Partial views: the image border cutting through the person (`data.truncate`).

A person at a desk or close to the camera shows only the upper body, or is cut by an
image border. `truncate_views` turns whole-body renders into such views: with
probability `p` per frame the image keeps only a window of itself, everything outside
reads as no measurement (`BACKGROUND`, label 0), as pixels beyond a real sensor's edge
would. Half of the truncated frames lose the lower body (the window ends at a row drawn
uniformly between the projections of the chest and of the knees, so the pelvis row of
the tests lies inside the range); the other half lose a band at one random border (left,
right, top or bottom) covering 10-50 % of the person's projected joint extent. The joint
labels stay the whole body's, so a model learns where the hidden joints are.
"""

from typing import Sequence, Tuple

import torch
from torch import Tensor

from .. import BACKGROUND
from ..camera.pinhole import Camera

__all__ = ["truncate_views", "blank_below"]

# what the border band covers, as a fraction of the person's projected extent
_BAND = (0.1, 0.5)


def blank_below(depth: Tensor, labels: Tensor, rows: Tensor) -> Tuple[Tensor, Tensor]:
    """Everything from row `rows[b]` down (inclusive) reads as no measurement.

    Args:
        depth: (B, H, W) float32 metres. labels: (B, H, W) part labels.
        rows: (B,) long first blanked row per frame (>= H: nothing blanked, <= 0: all).

    Returns:
        depth, labels with `BACKGROUND` / 0 from the row on.
    """
    H = depth.shape[1]
    v = torch.arange(H, device=depth.device).view(1, H, 1)
    cut = v >= rows.view(-1, 1, 1)
    return torch.where(cut, torch.full_like(depth, BACKGROUND), depth), torch.where(cut, torch.zeros_like(labels),
                                                                                      labels)


def truncate_views(depth: Tensor, labels: Tensor, joints: Tensor, camera: Camera, p: float,
                   generator: torch.Generator, chest: int, knees: Sequence[int]) -> Tuple[Tensor, Tensor]:
    """Cut a random share `p` of the frames as described in the module docstring.

    Args:
        depth: (B, H, W) float32 metres. labels: (B, H, W) part labels.
        joints: (B, J, 3) metres, camera frame (the rendered poses' joints).
        camera: the render camera.
        p: probability that a frame is truncated, in [0, 1].
        generator: the only source of randomness (one fixed number of draws per frame).
        chest: joint index of the chest (the lower-body cut's highest row).
        knees: joint indices of the knees (its lowest row: their lower projection).

    Returns:
        depth, labels of the same shapes; frames not drawn are unchanged.
    """
    B, H, W = depth.shape
    j = joints.to(torch.float64)
    z = j[..., 2].clamp_min(1e-6)
    u = camera.fx * j[..., 0] / z + camera.cx  # (B, J)
    v = camera.fy * j[..., 1] / z + camera.cy
    # every draw is made for every frame, so a frame's cut does not depend on the others'
    r = torch.rand(B, 4, generator=generator, dtype=torch.float64)
    on = r[:, 0] < float(p)
    lower = r[:, 1] < 0.5
    v_top = v[:, chest]
    v_bot = v[:, list(knees)].amax(1)
    row_low = v_top + r[:, 2] * (v_bot - v_top)
    side = (r[:, 2] * 4).floor().clamp(max=3).long()  # 0 left, 1 right, 2 top, 3 bottom
    frac = _BAND[0] + (_BAND[1] - _BAND[0]) * r[:, 3]
    u_lo, u_hi, v_lo, v_hi = u.amin(1), u.amax(1), v.amin(1), v.amax(1)
    cut_l = torch.where(side == 0, u_lo + frac * (u_hi - u_lo), torch.full_like(u_lo, -1.0))
    cut_r = torch.where(side == 1, u_hi - frac * (u_hi - u_lo), torch.full_like(u_lo, float(W)))
    cut_t = torch.where(side == 2, v_lo + frac * (v_hi - v_lo), torch.full_like(u_lo, -1.0))
    cut_b = torch.where(side == 3, v_hi - frac * (v_hi - v_lo), torch.full_like(u_lo, float(H)))
    cut_b = torch.where(lower, row_low, cut_b)
    cut_l, cut_r, cut_t = (torch.where(lower, d, c) for c, d in
                           ((cut_l, torch.full_like(u_lo, -1.0)), (cut_r, torch.full_like(u_lo, float(W))),
                            (cut_t, torch.full_like(u_lo, -1.0))))
    uu = torch.arange(W, dtype=torch.float64).view(1, 1, W)
    vv = torch.arange(H, dtype=torch.float64).view(1, H, 1)
    keep = (uu > cut_l.view(B, 1, 1)) & (uu < cut_r.view(B, 1, 1)) & (vv > cut_t.view(B, 1, 1)) \
        & (vv < cut_b.view(B, 1, 1))
    keep = keep | ~on.view(B, 1, 1)
    return (torch.where(keep, depth, torch.full_like(depth, BACKGROUND)),
            torch.where(keep, labels, torch.zeros_like(labels)))
