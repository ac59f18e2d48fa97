"""Checks of what a caller hands the estimator, shared by the eager model and the exported runtime.

They run first in `CascadedPoseRegressor.forward_with_valid` and `FastCascade.forward`
(both TorchScript), so that a NaN body or starting pose is refused with a message that
names the input instead of surfacing later as an out-of-range probe index.
"""
from typing import Optional

import torch
from torch import Tensor


def check_inputs(depth: Tensor, bones: Optional[Tensor], q_init: Optional[Tensor], n_bones: int,
                 n_dof: int) -> None:
    """Raise ValueError naming the first bad input: depth, bones or q_init.

    Args:
        depth: (B, H, W) floating-point metres (the image size is checked by the caller,
            which knows its camera).
        bones: None, (n_bones,) or (B, n_bones) finite lengths in metres.
        q_init: None or (B, n_dof) finite starting pose.
        n_bones, n_dof: the model's sizes.
    """
    if depth.dim() != 3:
        raise ValueError(f"depth must have shape (B, H, W) (float32 metres), got {depth.dim()} dimensions")
    if not depth.is_floating_point():
        raise ValueError("depth must be a floating-point tensor of metres (float32), got an integer tensor "
                         "(raw millimetres? divide by 1000 and set 0 to 100.0)")
    B = depth.shape[0]
    if bones is not None:
        if bones.dim() == 1:
            ok = bones.shape[0] == n_bones
        else:
            ok = bones.dim() == 2 and bones.shape[1] == n_bones and (bones.shape[0] == B or bones.shape[0] == 1)
        if not ok:
            raise ValueError(f"bones must have shape ({n_bones},) or ({B}, {n_bones}), got {bones.shape}")
        if bones.numel() > 0 and not bool(torch.isfinite(bones).all()):
            raise ValueError("bones must be finite (bone lengths in metres), got NaN or inf values")
    if q_init is not None:
        if q_init.dim() != 2 or q_init.shape[0] != B or q_init.shape[1] != n_dof:
            raise ValueError(f"q_init must have shape ({B}, {n_dof}), got {q_init.shape}")
        if q_init.numel() > 0 and not bool(torch.isfinite(q_init).all()):
            raise ValueError("q_init must be finite (starting pose: metres and radians), got NaN or inf values")


def check_camera(fx: float, fy: float, cx: float, cy: float, height: int, width: int, near: float,
                 far: float) -> None:
    """Raise ValueError naming the first impossible camera value (`set_camera` of both estimators).

    Args:
        fx, fy: focal lengths in pixels, finite and > 0.
        cx, cy: principal point in pixels, finite, within the image widened by half its size
            on each side (as `camera.pinhole.Camera` requires).
        height, width: image size in pixels, > 0.
        near, far: valid depth range in metres, 0 < near < far < 50 (half of BACKGROUND).
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"camera height and width must be > 0 pixels, got height={height}, width={width}")
    for name, v in (("fx", fx), ("fy", fy)):
        if not (v > 0.0 and v < float("inf")):
            raise ValueError(f"camera {name} must be a finite focal length > 0 pixels, got {v}")
    if not (-0.5 * width <= cx and cx <= 1.5 * width):
        raise ValueError(f"camera cx={cx} lies far outside an image of width {width}")
    if not (-0.5 * height <= cy and cy <= 1.5 * height):
        raise ValueError(f"camera cy={cy} lies far outside an image of height {height}")
    if not (near > 0.0 and near < far and far < 50.0):
        raise ValueError(f"camera depth range must satisfy 0 < near < far < 50 metres, got near={near}, far={far}")
