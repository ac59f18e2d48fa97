"""Rooms around the rendered person: a floor under the feet, walls and boxes behind and beside.

`data.build data.scene=room` puts every frame's person in a room of its own: the floor
plane under the feet (the camera is level, so the floor is the plane `y = floor_y` of the
camera frame, +y down), a back wall facing the camera, a side wall left and right and up
to three furniture-like boxes standing on the floor, all at random distances behind and
beside the person (never between the person and the camera). The scene is ray-cast
exactly through the pixel centres (`camera.pinhole.pixel_rays`; depth along z) and merged
with the person's depth by the nearest surface; the part labels stay the person's (0 on
the scene), and a scene surface beyond the camera's `far` reads as no measurement.
"""

from typing import Tuple

import torch
from torch import Tensor

from .. import BACKGROUND
from ..camera.pinhole import Camera, pixel_rays

__all__ = ["SCENES", "add_room", "room_depth"]

SCENES: Tuple[str, ...] = ("room",)
# room layout (metres): wall gaps behind / beside the person, box sizes, boxes per frame
_BACK_GAP = (0.6, 2.5)
_SIDE_GAP = (1.0, 2.5)
_BOX_SIZE = (0.3, 1.0)
_MAX_BOXES = 3


def _uniform(g: torch.Generator, n: int, lo: float, hi: float) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)


def room_depth(camera: Camera, root: Tensor, floor_y: Tensor, generator: torch.Generator) -> Tensor:
    """Depth of a random room around each person, without the person.

    Args:
        camera: the camera (intrinsics, image size, depth range).
        root: (B, 3) the person's root position, camera frame, metres.
        floor_y: (B,) the floor plane's y in the camera frame (the camera's height above it), metres.
        generator: the only source of randomness (walls, then boxes).

    Returns:
        (B, H, W) float32 metres, `BACKGROUND` where no scene surface lies within [near, far].
    """
    B = root.shape[0]
    rays = pixel_rays(camera.height, camera.width, camera.fx, camera.fy, camera.cx, camera.cy, torch.float64)
    rx, ry = rays[..., 0].unsqueeze(0), rays[..., 1].unsqueeze(0)  # (1, H, W); rz = 1, so t = depth
    root = root.to(torch.float64)
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    z_back = (root[:, 2] + _uniform(generator, B, *_BACK_GAP)).view(B, 1, 1)
    x_left = (root[:, 0] - _uniform(generator, B, *_SIDE_GAP)).view(B, 1, 1)
    x_right = (root[:, 0] + _uniform(generator, B, *_SIDE_GAP)).view(B, 1, 1)
    fy = floor_y.to(torch.float64).view(B, 1, 1)
    t = z_back.expand(B, camera.height, camera.width).clone()
    with torch.no_grad():
        t = torch.minimum(t, torch.where(ry > 1e-9, fy / ry.clamp_min(1e-9), inf))
        t = torch.minimum(t, torch.where(rx < -1e-9, x_left / rx.clamp_max(-1e-9), inf))
        t = torch.minimum(t, torch.where(rx > 1e-9, x_right / rx.clamp_min(1e-9), inf))
        n_box = torch.randint(0, _MAX_BOXES + 1, (B,), generator=generator)
        for k in range(_MAX_BOXES):
            size = torch.stack([_uniform(generator, B, *_BOX_SIZE) for _ in range(3)], 1)  # (B, 3) w, h, d
            behind = torch.rand(B, generator=generator) < 0.5
            # behind the person (anywhere across) or beside it (past the body's width)
            side = torch.where(torch.rand(B, generator=generator, dtype=torch.float64) < 0.5, -1.0, 1.0)
            x_behind = root[:, 0] + _uniform(generator, B, -1.5, 1.5)
            x_beside = root[:, 0] + side * (1.0 + 0.5 * size[:, 0] + _uniform(generator, B, 0.0, 0.8))
            xc = torch.where(behind, x_behind, x_beside)
            zc = torch.where(behind, root[:, 2] + 0.6 + 0.5 * size[:, 2] + _uniform(generator, B, 0.0, 1.0),
                             root[:, 2] + _uniform(generator, B, -0.3, 0.8))
            lo = torch.stack([xc - size[:, 0] / 2, floor_y.to(torch.float64) - size[:, 1], zc - size[:, 2] / 2], 1)
            hi = torch.stack([xc + size[:, 0] / 2, floor_y.to(torch.float64), zc + size[:, 2] / 2], 1)
            tb = _box_hits(rx, ry, lo, hi)
            t = torch.where((k < n_box).view(B, 1, 1), torch.minimum(t, tb), t)
    ok = (t >= camera.near) & (t <= camera.far)
    return torch.where(ok, t, torch.full_like(t, BACKGROUND)).to(torch.float32)


def _box_hits(rx: Tensor, ry: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Depth of the first hit of each pixel ray with axis-aligned boxes (slab method).

    Args:
        rx, ry: (1, H, W) ray directions (z component 1). lo, hi: (B, 3) box corners, metres.

    Returns:
        (B, H, W) float64 depth, inf where the ray misses (or the box is behind the camera).
    """
    B = lo.shape[0]
    t0 = torch.full((B,) + tuple(rx.shape[1:]), -float("inf"), dtype=torch.float64)
    t1 = torch.full_like(t0, float("inf"))
    for c, r in ((0, rx), (1, ry), (2, None)):
        a, b = lo[:, c].view(B, 1, 1), hi[:, c].view(B, 1, 1)
        if r is None:
            ta, tb = a.expand_as(t0), b.expand_as(t0)
        else:
            inv = 1.0 / torch.where(r.abs() < 1e-12, torch.full_like(r, 1e-12), r)
            ta, tb = a * inv, b * inv
        t0 = torch.maximum(t0, torch.minimum(ta, tb))
        t1 = torch.minimum(t1, torch.maximum(ta, tb))
    hit = (t1 >= t0) & (t0 > 0)
    return torch.where(hit, t0, torch.full_like(t0, float("inf")))


def add_room(depth: Tensor, labels: Tensor, room: Tensor) -> Tuple[Tensor, Tensor]:
    """Merge a person's render with a room's depth: the nearest surface, the person's labels.

    Args:
        depth: (B, H, W) float32 metres of the person, `BACKGROUND` elsewhere.
        labels: (B, H, W) part labels, 0 = background.
        room: (B, H, W) float32 from `room_depth`.

    Returns:
        depth (B, H, W) float32; labels (B, H, W), 0 wherever the room is nearer than the person.
    """
    nearer = room < depth
    return torch.where(nearer, room, depth), torch.where(nearer, torch.zeros_like(labels), labels)
