"""The depth camera: a pinhole model with the Kinect v2 depth intrinsics by default.

Everything downstream (renderer, features, mean-shift initialisation, evaluation)
maps between camera-frame points and pixels through this module, so the
convention lives in one place: OpenCV axes (x right, y down, z forward), pixel
`(u, v)` = (column, row) with integer coordinates at pixel centres, and depth =
the z coordinate in metres (not the distance along the ray). The pure functions
(`project_points`, `backproject_depth`, `pixel_rays`) script with TorchScript;
`Camera` wraps them with validated intrinsics, builds from keyword arguments
(Hydra: `_target_: cascade_torch.camera.pinhole.Camera`) and round-trips through a dict.
"""

import math
from typing import Any, Dict, Mapping, Tuple

import torch
from torch import Tensor, nn

from .. import BACKGROUND

__all__ = [
    "CameraConfigError",
    "Camera",
    "project_points",
    "backproject_depth",
    "pixel_rays",
]


class CameraConfigError(ValueError):
    """Impossible camera intrinsics; the message names the key and its value."""


def project_points(points: Tensor, fx: float, fy: float, cx: float, cy: float) -> Tuple[Tensor, Tensor]:
    """Pinhole projection of camera-frame points.

    Args:
        points: (..., 3) metres, camera frame.
        fx, fy, cx, cy: intrinsics in pixels.

    Returns:
        uv: (..., 2) pixel coordinates (u = column, v = row; integers at pixel centres).
        z: (...,) depth in metres. Points with z <= 0 get non-finite or mirrored uv; callers
        that can see such points must mask them with `z > 0`.
    """
    z = points[..., 2]
    inv = 1.0 / z
    u = points[..., 0] * inv * fx + cx
    v = points[..., 1] * inv * fy + cy
    return torch.stack([u, v], -1), z


def pixel_rays(height: int, width: int, fx: float, fy: float, cx: float, cy: float,
               dtype: torch.dtype = torch.float32, device: torch.device = torch.device("cpu")) -> Tensor:
    """Ray directions through the pixel centres, scaled to z = 1.

    Args:
        height, width: image size in pixels.
        fx, fy, cx, cy: intrinsics in pixels.

    Returns:
        (H, W, 3): `((u - cx) / fx, (v - cy) / fy, 1)`; `depth * ray` is the 3D point.
    """
    u = (torch.arange(width, dtype=torch.float64, device=device) - cx) / fx
    v = (torch.arange(height, dtype=torch.float64, device=device) - cy) / fy
    rays = torch.stack(
        [u.view(1, width).expand(height, width), v.view(height, 1).expand(height, width),
         torch.ones(height, width, dtype=torch.float64, device=device)], -1)
    return rays.to(dtype)


def backproject_depth(depth: Tensor, fx: float, fy: float, cx: float, cy: float,
                      near: float, far: float) -> Tuple[Tensor, Tensor]:
    """Camera-frame points from a depth image.

    Args:
        depth: (B, H, W) metres; `BACKGROUND` (or anything outside [near, far], or NaN)
            marks a pixel without a measurement.
        fx, fy, cx, cy: intrinsics in pixels. near, far: valid depth range, metres.

    Returns:
        points: (B, H, W, 3) metres, in the dtype of `depth`; exactly 0 where `mask` is False
            (zeros rather than NaN so that masked sums and matmuls stay finite).
        mask: (B, H, W) bool, True where the pixel holds a valid depth.
    """
    B, H, W = depth.shape[0], depth.shape[1], depth.shape[2]
    mask = (depth >= near) & (depth <= far)  # NaN compares False
    z = torch.where(mask, depth, torch.zeros_like(depth))
    u = (torch.arange(W, dtype=depth.dtype, device=depth.device) - cx) / fx
    v = (torch.arange(H, dtype=depth.dtype, device=depth.device) - cy) / fy
    x = z * u.view(1, 1, W)
    y = z * v.view(1, H, 1)
    return torch.stack([x, y, z], -1), mask


def _finite(name: str, value: Any) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise CameraConfigError(f"camera {name} must be a number, got {value!r}") from None
    if not math.isfinite(f):
        raise CameraConfigError(f"camera {name} must be finite, got {value!r}")
    return f


class Camera(nn.Module):
    """Pinhole depth camera.

    Args:
        width, height: image size in pixels (> 0).
        fx, fy: focal lengths in pixels (> 0).
        cx, cy: principal point in pixels; must lie within the image widened by half its
            size on each side (`-width/2 <= cx <= 1.5 width`), which catches swapped or
            normalised intrinsics while allowing off-centre crops.
        near, far: valid depth range in metres, `0 < near < far` (Kinect v2: 0.5-4.5 m).

    Raises:
        CameraConfigError (a ValueError) naming the offending key and value.

    The intrinsics are plain float/int attributes, so `torch.jit.script(camera)` works and
    `project`/`backproject` are exported methods of the scripted module.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float
    far: float

    def __init__(self, width: int = 512, height: int = 424, fx: float = 365.5, fy: float = 365.5,
                 cx: float = 255.5, cy: float = 211.5, near: float = 0.5, far: float = 4.5) -> None:
        super().__init__()
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or int(value) <= 0:
                raise CameraConfigError(f"camera {name} must be a positive integer number of pixels, got {value!r}")
        w, h = int(width), int(height)
        fx_, fy_ = _finite("fx", fx), _finite("fy", fy)
        for name, value in (("fx", fx_), ("fy", fy_)):
            if value <= 0.0:
                raise CameraConfigError(f"camera {name} (focal length in pixels) must be > 0, got {value!r}")
        cx_, cy_ = _finite("cx", cx), _finite("cy", cy)
        if not -0.5 * w <= cx_ <= 1.5 * w:
            raise CameraConfigError(
                f"camera cx={cx_!r} lies far outside the image of width {w}; expected -{0.5 * w} <= cx <= {1.5 * w}")
        if not -0.5 * h <= cy_ <= 1.5 * h:
            raise CameraConfigError(
                f"camera cy={cy_!r} lies far outside the image of height {h}; expected -{0.5 * h} <= cy <= {1.5 * h}")
        near_, far_ = _finite("near", near), _finite("far", far)
        if near_ <= 0.0:
            raise CameraConfigError(f"camera near must be > 0 metres, got {near_!r}")
        if far_ <= near_:
            raise CameraConfigError(f"camera far must be > near={near_!r}, got far={far_!r}")
        if far_ >= BACKGROUND:
            raise CameraConfigError(f"camera far must be < BACKGROUND={BACKGROUND}, got {far_!r}")
        self.width, self.height = w, h
        self.fx, self.fy, self.cx, self.cy = fx_, fy_, cx_, cy_
        self.near, self.far = near_, far_

    # ---------------------------------------------------------------- constructors
    @classmethod
    def kinect_v2(cls) -> "Camera":
        """Kinect v2 depth camera: 512 x 424, fx = fy = 365.5, cx = 255.5, cy = 211.5, 0.5-4.5 m."""
        return cls(512, 424, 365.5, 365.5, 255.5, 211.5, 0.5, 4.5)

    @torch.jit.unused
    def to_dict(self) -> Dict[str, float]:
        """Intrinsics as a plain dict (JSON/YAML friendly); `Camera.from_dict` inverts it."""
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "near": self.near, "far": self.far}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Camera":
        """Inverse of `to_dict`; unknown keys raise CameraConfigError, missing keys take defaults."""
        known = {"width", "height", "fx", "fy", "cx", "cy", "near", "far"}
        extra = sorted(set(d) - known - {"_target_"})
        if extra:
            raise CameraConfigError(f"unknown camera keys {extra}; expected a subset of {sorted(known)}")
        return cls(**{k: d[k] for k in known if k in d})

    @torch.jit.unused
    def __eq__(self, other: object) -> bool:
        return isinstance(other, Camera) and self.to_dict() == other.to_dict()

    @torch.jit.unused
    def __hash__(self) -> int:
        return hash(tuple(self.to_dict().items()))

    def extra_repr(self) -> str:
        return (f"width={self.width}, height={self.height}, fx={self.fx}, fy={self.fy}, "
                f"cx={self.cx}, cy={self.cy}, near={self.near}, far={self.far}")

    # ---------------------------------------------------------------- geometry
    @torch.jit.export
    def project(self, points: Tensor) -> Tuple[Tensor, Tensor]:
        """Project camera-frame points.

        Args:
            points: (B, N, 3) (any leading shape) metres.

        Returns:
            uv: (B, N, 2) pixels (u = column, v = row). z: (B, N) depth in metres.
        """
        return project_points(points, self.fx, self.fy, self.cx, self.cy)

    @torch.jit.export
    def backproject(self, depth: Tensor) -> Tuple[Tensor, Tensor]:
        """Points from a depth image.

        Args:
            depth: (B, H, W) metres, `BACKGROUND` where nothing was measured.

        Returns:
            points: (B, H, W, 3) metres, 0 at invalid pixels. mask: (B, H, W) bool, True where
            `near <= depth <= far`.
        """
        if depth.dim() != 3 or depth.shape[1] != self.height or depth.shape[2] != self.width:
            raise ValueError(
                f"depth must have shape (B, {self.height}, {self.width}), got {list(depth.shape)}")
        return backproject_depth(depth, self.fx, self.fy, self.cx, self.cy, self.near, self.far)

    @torch.jit.export
    def rays(self) -> Tensor:
        """Per-pixel ray directions scaled to z = 1: (H, W, 3) float32."""
        return pixel_rays(self.height, self.width, self.fx, self.fy, self.cx, self.cy)

    def forward(self, points: Tensor) -> Tuple[Tensor, Tensor]:
        """Same as `project`."""
        return self.project(points)
