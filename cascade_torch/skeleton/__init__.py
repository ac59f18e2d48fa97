"""The body: the 38-DOF kinematic skeleton (`definition`) and its capsule surface (`body`).

`from cascade_torch.skeleton import Skeleton` is the public entry; forward
kinematics itself is the pure kernel `cascade_torch.ops.kinematics`.
"""
from .definition import BONE_NAMES, DEFAULT_LENGTHS, DEFAULT_RADII, DOF_NAMES, JOINT_NAMES, LENGTH_NAMES, Skeleton

__all__ = ["BONE_NAMES", "DEFAULT_LENGTHS", "DEFAULT_RADII", "DOF_NAMES", "JOINT_NAMES", "LENGTH_NAMES", "Skeleton"]
