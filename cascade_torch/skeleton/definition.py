"""The 38-DOF kinematic skeleton every loss, feature and metric goes through.

`Skeleton` holds the tree of DESIGN.md (root, spine, head, clavicles, arms, legs,
plus five end sites), flattened once by `ops.kinematics.flatten_tree` into buffers
(`flat_tree()` hands them out as a `KinematicTree`), and evaluates forward
kinematics, the analytic geometric Jacobian and `J^T r` with the pure kernels of
`ops/kinematics.py`, so it scripts with `torch.jit.script`. `Skeleton.chain(bones)`
builds the same tree as a pytorch-kinematics `Chain` from a generated URDF: that is
the reference the tensor code is tested against.

Conventions: q = 0 is an upright body (head towards -y) facing the camera (front
towards -z) with the arms hanging along the body, palms inwards; the body's left
is +x. Each 3-DOF joint is an Euler triple whose middle axis is the bone's twist
axis at rest, which puts the Euler singularity at +-90 deg of twist, at or beyond
human joint limits. The root uses yaw (y) outermost, so its singularity is at
+-90 deg of pitch (lying down), not at any heading.
"""


import functools
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Dict, List, Optional, Tuple

import torch
from torch import Tensor, nn

from ..ops import kinematics as K

DOF_NAMES: List[str] = [
    "root_tx", "root_ty", "root_tz", "root_rx", "root_ry", "root_rz",
    "upperback_rx", "upperback_ry", "upperback_rz",
    "head_rx", "head_ry", "head_rz",
    "lclavicle_ry", "lclavicle_rz", "rclavicle_ry", "rclavicle_rz",
    "lhumerus_rx", "lhumerus_ry", "lhumerus_rz",
    "rhumerus_rx", "rhumerus_ry", "rhumerus_rz",
    "lradius_rx", "rradius_rx",
    "lfemur_rx", "lfemur_ry", "lfemur_rz",
    "rfemur_rx", "rfemur_ry", "rfemur_rz",
    "ltibia_rx", "rtibia_rx",
    "lfoot_rx", "lfoot_ry", "lfoot_rz",
    "rfoot_rx", "rfoot_ry", "rfoot_rz",
]

LENGTH_NAMES: List[str] = [
    "pelvis", "lowerback", "upperback", "head", "clavicle", "humerus", "radius",
    "hand", "femur", "tibia", "foot", "toes",
]
RADIUS_NAMES: List[str] = [
    "pelvis", "abdomen", "chest", "neck", "head", "upperarm", "forearm", "hand",
    "thigh", "shin", "foot", "toes",
]
BONE_NAMES: List[str] = [f"{n}_length" for n in LENGTH_NAMES] + [f"{n}_radius" for n in RADIUS_NAMES]

# An average adult of about 1.74 m (head top above the floor in the rest pose).
DEFAULT_LENGTHS = [0.09, 0.25, 0.29, 0.27, 0.16, 0.29, 0.25, 0.18, 0.43, 0.42, 0.15, 0.06]
DEFAULT_RADII = [0.15, 0.12, 0.15, 0.055, 0.095, 0.048, 0.038, 0.03, 0.075, 0.05, 0.04, 0.025]

# Share of the clavicle length: clavicle root beside the neck base, shoulder a bit lower.
_CLAV_IN = 0.15
_CLAV_DROP = 0.15
# Ankle -> toe-base direction in the rest pose (forward and down, about 19 deg).
_FOOT_DIR = (0.0, 0.35, -1.0)

# name, parent, Euler order (outermost first, as axis letters), DOFs per axis letter,
# offset from the parent as {length name: (x, y, z) coefficients}.
_FOOT_N = math.sqrt(sum(c * c for c in _FOOT_DIR))
_JOINTS: List[Tuple[str, str, str, Dict[str, str], Dict[str, Tuple[float, float, float]]]] = [
    ("root", "", "yxz", {"x": "root_rx", "y": "root_ry", "z": "root_rz"}, {}),
    ("upperback", "root", "xyz", {"x": "upperback_rx", "y": "upperback_ry", "z": "upperback_rz"},
     {"lowerback": (0.0, -1.0, 0.0)}),
    ("head", "upperback", "xyz", {"x": "head_rx", "y": "head_ry", "z": "head_rz"},
     {"upperback": (0.0, -1.0, 0.0)}),
    ("lclavicle", "upperback", "yz", {"y": "lclavicle_ry", "z": "lclavicle_rz"},
     {"upperback": (0.0, -1.0, 0.0), "clavicle": (_CLAV_IN, 0.0, 0.0)}),
    ("lhumerus", "lclavicle", "xyz", {"x": "lhumerus_rx", "y": "lhumerus_ry", "z": "lhumerus_rz"},
     {"clavicle": (1.0, _CLAV_DROP, 0.0)}),
    ("lradius", "lhumerus", "x", {"x": "lradius_rx"}, {"humerus": (0.0, 1.0, 0.0)}),
    ("lhand", "lradius", "", {}, {"radius": (0.0, 1.0, 0.0)}),
    ("rclavicle", "upperback", "yz", {"y": "rclavicle_ry", "z": "rclavicle_rz"},
     {"upperback": (0.0, -1.0, 0.0), "clavicle": (-_CLAV_IN, 0.0, 0.0)}),
    ("rhumerus", "rclavicle", "xyz", {"x": "rhumerus_rx", "y": "rhumerus_ry", "z": "rhumerus_rz"},
     {"clavicle": (-1.0, _CLAV_DROP, 0.0)}),
    ("rradius", "rhumerus", "x", {"x": "rradius_rx"}, {"humerus": (0.0, 1.0, 0.0)}),
    ("rhand", "rradius", "", {}, {"radius": (0.0, 1.0, 0.0)}),
    ("lfemur", "root", "xyz", {"x": "lfemur_rx", "y": "lfemur_ry", "z": "lfemur_rz"},
     {"pelvis": (1.0, 0.0, 0.0)}),
    ("ltibia", "lfemur", "x", {"x": "ltibia_rx"}, {"femur": (0.0, 1.0, 0.0)}),
    ("lfoot", "ltibia", "xzy", {"x": "lfoot_rx", "y": "lfoot_ry", "z": "lfoot_rz"},
     {"tibia": (0.0, 1.0, 0.0)}),
    ("ltoes", "lfoot", "", {}, {"foot": tuple(c / _FOOT_N for c in _FOOT_DIR)}),
    ("rfemur", "root", "xyz", {"x": "rfemur_rx", "y": "rfemur_ry", "z": "rfemur_rz"},
     {"pelvis": (-1.0, 0.0, 0.0)}),
    ("rtibia", "rfemur", "x", {"x": "rtibia_rx"}, {"femur": (0.0, 1.0, 0.0)}),
    ("rfoot", "rtibia", "xzy", {"x": "rfoot_rx", "y": "rfoot_ry", "z": "rfoot_rz"},
     {"tibia": (0.0, 1.0, 0.0)}),
    ("rtoes", "rfoot", "", {}, {"foot": tuple(c / _FOOT_N for c in _FOOT_DIR)}),
    ("head_end", "head", "", {}, {"head": (0.0, -1.0, 0.0)}),
    ("lhand_end", "lhand", "", {}, {"hand": (0.0, 1.0, 0.0)}),
    ("rhand_end", "rhand", "", {}, {"hand": (0.0, 1.0, 0.0)}),
    ("ltoes_end", "ltoes", "", {}, {"toes": (0.0, 0.0, -1.0)}),
    ("rtoes_end", "rtoes", "", {}, {"toes": (0.0, 0.0, -1.0)}),
]
JOINT_NAMES: List[str] = [j[0] for j in _JOINTS]
END_SITES: List[str] = ["head_end", "lhand_end", "rhand_end", "ltoes_end", "rtoes_end"]

# Human ranges in degrees (root translation in metres), after the CMU ASF limits.
_LIMITS_DEG: Dict[str, Tuple[float, float]] = {
    "root_tx": (-10.0, 10.0), "root_ty": (-10.0, 10.0), "root_tz": (-10.0, 10.0),
    "root_rx": (-85.0, 85.0), "root_ry": (-180.0, 180.0), "root_rz": (-85.0, 85.0),
    "upperback_rx": (-30.0, 80.0), "upperback_ry": (-45.0, 45.0), "upperback_rz": (-40.0, 40.0),
    "head_rx": (-50.0, 70.0), "head_ry": (-80.0, 80.0), "head_rz": (-45.0, 45.0),
    "lclavicle_ry": (-20.0, 30.0), "lclavicle_rz": (-30.0, 10.0),
    "rclavicle_ry": (-30.0, 20.0), "rclavicle_rz": (-10.0, 30.0),
    "lhumerus_rx": (-180.0, 60.0), "lhumerus_ry": (-85.0, 85.0), "lhumerus_rz": (-180.0, 30.0),
    "rhumerus_rx": (-180.0, 60.0), "rhumerus_ry": (-85.0, 85.0), "rhumerus_rz": (-30.0, 180.0),
    "lradius_rx": (-155.0, 5.0), "rradius_rx": (-155.0, 5.0),
    "lfemur_rx": (-130.0, 35.0), "lfemur_ry": (-60.0, 60.0), "lfemur_rz": (-60.0, 30.0),
    "rfemur_rx": (-130.0, 35.0), "rfemur_ry": (-60.0, 60.0), "rfemur_rz": (-30.0, 60.0),
    "ltibia_rx": (-5.0, 155.0), "rtibia_rx": (-5.0, 155.0),
    "lfoot_rx": (-35.0, 60.0), "lfoot_ry": (-40.0, 40.0), "lfoot_rz": (-35.0, 35.0),
    "rfoot_rx": (-35.0, 60.0), "rfoot_ry": (-40.0, 40.0), "rfoot_rz": (-35.0, 35.0),
}

GROUPS: Dict[str, List[int]] = {
    "root": list(range(0, 6)),
    "torso": list(range(6, 22)) + list(range(24, 30)),
    "left_arm": [16, 17, 18, 22],
    "right_arm": [19, 20, 21, 23],
    "left_leg": [24, 25, 26, 30, 32, 33, 34],
    "right_leg": [27, 28, 29, 31, 35, 36, 37],
    # whole-body refinement stages (after the limbs): every DOF at once
    "body": list(range(0, 38)),
}
# Joints whose frames a stage group moves directly (features are indexed on these).
GROUP_JOINTS: Dict[str, List[str]] = {
    "root": ["root", "upperback", "lfemur", "rfemur"],
    "torso": ["upperback", "head", "lclavicle", "rclavicle", "lhumerus", "rhumerus", "lfemur", "rfemur"],
    "left_arm": ["lhumerus", "lradius", "lhand"],
    "right_arm": ["rhumerus", "rradius", "rhand"],
    "left_leg": ["lfemur", "ltibia", "lfoot", "ltoes"],
    "right_leg": ["rfemur", "rtibia", "rfoot", "rtoes"],
    "body": ["root", "upperback", "head", "lclavicle", "rclavicle", "lhumerus", "rhumerus", "lradius", "rradius",
             "lhand", "rhand", "lfemur", "rfemur", "ltibia", "rtibia", "lfoot", "rfoot", "ltoes", "rtoes"],
}


# Skeleton buffers holding the `KinematicTree` tensors: the names of its fields.
_TREE_BUFFERS: List[str] = [f for f in K.KinematicTree._fields if f not in ("level_parents", "level_sizes")]

# Poses per parallel part of a Jacobian batch (smaller batches run on one thread).
PARALLEL_MIN_POSES = 16384


def skeleton_signature() -> Dict[str, Any]:
    """What identifies the skeleton a checkpoint belongs to: DOF, joint and bone names."""
    return {"dof_names": list(DOF_NAMES), "joint_names": list(JOINT_NAMES), "bone_names": list(BONE_NAMES)}


@functools.lru_cache(maxsize=None)
def _scripted(name: str):
    """`kinematics.<name>` (a chunk loop) compiled by TorchScript, once per process. Its
    interpreter runs the ~150 small ops of a chunk with less overhead than Python and
    without holding the GIL, so parallel parts really overlap (FK + Jacobian of 200 K
    poses on 2 threads: 1.23 -> 0.94 s)."""
    return torch.jit.script(getattr(K, name))


def _run_split(fn, B: int, args: tuple) -> None:
    """`fn(*args, start, stop)` over [0, B): a big batch split over the intra-op threads,
    each part on a Python thread with single-threaded ops, which beats OpenMP on ops of
    a few thousand elements; small batches in one call."""
    n_tasks = max(1, min(torch.get_num_threads(), B // PARALLEL_MIN_POSES))
    if n_tasks == 1:
        fn(*args, 0, B)
        return
    bounds = [B * t // n_tasks for t in range(n_tasks + 1)]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # no nested OpenMP teams inside the parts
    try:
        with ThreadPoolExecutor(n_tasks) as pool:
            for f in [pool.submit(fn, *args, bounds[t], bounds[t + 1]) for t in range(n_tasks)]:
                f.result()
    finally:
        torch.set_num_threads(threads)


class Skeleton(nn.Module):
    """The articulated body: 38 joint coordinates, 24 joints, per-subject `bones`.

    `bones` is `(n_bones,)` or `(B, n_bones)`: the twelve segment lengths then the
    twelve segment radii of `bone_names`, metres. Only the lengths enter the
    kinematics; the radii shape the rendered surface (`body.py`).
    """

    dof_names: List[str]
    joint_names: List[str]
    bone_names: List[str]
    level_parents: List[Tensor]
    level_sizes: List[int]

    def __init__(self) -> None:
        super().__init__()
        self.dof_names = list(DOF_NAMES)
        self.joint_names = list(JOINT_NAMES)
        self.bone_names = list(BONE_NAMES)
        self.end_sites = list(END_SITES)
        self.groups: Dict[str, List[int]] = {k: list(v) for k, v in GROUPS.items()}
        self.group_joints: Dict[str, List[int]] = {
            k: [JOINT_NAMES.index(n) for n in v] for k, v in GROUP_JOINTS.items()
        }
        n_dof, n_joint, n_bone = len(DOF_NAMES), len(JOINT_NAMES), len(BONE_NAMES)
        parents = [JOINT_NAMES.index(p) if p else -1 for _, p, _, _, _ in _JOINTS]
        rot_dof = torch.full((n_joint, 3), n_dof, dtype=torch.long)
        rot_axis = torch.zeros(n_joint, 3, dtype=torch.long)
        offset_w = torch.zeros(n_bone, n_joint, 3, dtype=torch.float64)
        for j, (_, _, order, dofs, off) in enumerate(_JOINTS):
            # pad the Euler order to a permutation of xyz (unused slots turn by zero)
            full = order + "".join(sorted(set("xyz") - set(order), key=lambda c: ("xyz".index(c) - "xyz".index(order[-1])) % 3 if order else "xyz".index(c)))
            for s, ax in enumerate(full):
                rot_axis[j, s] = "xyz".index(ax)
                if ax in order:
                    rot_dof[j, s] = DOF_NAMES.index(dofs[ax])
            for length, coef in off.items():
                offset_w[LENGTH_NAMES.index(length), j] = torch.tensor(coef, dtype=torch.float64)
        # flattened once; FK, the Jacobian and the runtime compiler all read these tables
        tree = K.flatten_tree(parents, rot_dof, rot_axis, offset_w, n_dof)
        self.level_sizes = tree.level_sizes
        self.level_parents = tree.level_parents
        lim = torch.tensor([_LIMITS_DEG[n] for n in DOF_NAMES], dtype=torch.float64)
        lim[3:] = torch.deg2rad(lim[3:])
        for name in _TREE_BUFFERS:
            self.register_buffer(name, getattr(tree, name), persistent=False)
            if name == "offset_w_lv":
                self.register_buffer("limits", lim, persistent=False)

    # ----------------------------------------------------------------- constructors
    @classmethod
    def default(cls) -> "Skeleton":
        """The skeleton of DESIGN.md."""
        return cls()

    @torch.jit.unused
    def default_bones(self) -> Tensor:
        """Lengths and radii of an average adult (about 1.74 m), metres: (n_bones,) float32."""
        return torch.tensor(DEFAULT_LENGTHS + DEFAULT_RADII, dtype=torch.float32)

    @torch.jit.unused
    def a_pose(self) -> Tensor:
        """The paper's initial pose (arms 40 deg from the body), root at the origin: (38,)."""
        q = torch.zeros(len(DOF_NAMES))
        q[DOF_NAMES.index("lhumerus_rz")] = math.radians(-40.0)
        q[DOF_NAMES.index("rhumerus_rz")] = math.radians(40.0)
        return q

    @torch.jit.unused
    def t_pose(self) -> Tensor:
        """Arms horizontal, sideways; root at the origin: (38,)."""
        q = torch.zeros(len(DOF_NAMES))
        q[DOF_NAMES.index("lhumerus_rz")] = math.radians(-90.0)
        q[DOF_NAMES.index("rhumerus_rz")] = math.radians(90.0)
        return q

    @property
    @torch.jit.unused
    def n_dof(self) -> int:
        return len(self.dof_names)

    @property
    @torch.jit.unused
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    @torch.jit.unused
    def n_bones(self) -> int:
        return len(self.bone_names)

    @torch.jit.unused
    def bone_index(self, name: str) -> int:
        """Index of `name` (e.g. "femur_length") in `bones`."""
        if name not in self.bone_names:
            raise KeyError(f"unknown bone {name!r}; expected one of {self.bone_names}")
        return self.bone_names.index(name)

    # ---------------------------------------------------------------- kinematics
    def _check(self, q: Tensor, bones: Tensor) -> None:
        if q.dim() != 2 or q.shape[1] != len(self.dof_names):
            raise ValueError(f"q must have shape (B, {len(self.dof_names)}), got {list(q.shape)}")
        nb = len(self.bone_names)
        if bones.shape[-1] != nb or bones.dim() > 2 or (bones.dim() == 2 and bones.shape[0] not in (1, q.shape[0])):
            raise ValueError(f"bones must have shape ({nb},) or (B, {nb}) with B={q.shape[0]}, got {list(bones.shape)}")

    @torch.jit.export
    def flat_tree(self) -> K.KinematicTree:
        """The skeleton's flattened tree (`ops.kinematics.KinematicTree`): the tables its
        FK and Jacobian run on, on the skeleton's device, for compilers of other FK
        layouts (e.g. `ops.kinematics.affine_chain`)."""
        if not torch.jit.is_scripting():
            return self._flat_tree_eager()
        return K.KinematicTree(
            self.parents, self.rot_dof, self.rot_axis, self.to_public, self.dof_joint, self.dof_joint_lv,
            self.dof_slot, self.ancestor, self.prismatic, self.offset_w, self.offset_w_lv, self.axis_col_a,
            self.axis_col_b, self.axis_twist_dof, self.axis_twist_sign, self.axis_joint, self.pair_joint,
            self.pair_dof, self.pair_cols, self.trans_cols, self.level_parents, self.level_sizes)

    @torch.jit.unused
    def _flat_tree_eager(self) -> K.KinematicTree:
        # every FK call builds one: straight from the buffer dict, a tenth of the cost of
        # 20 nn.Module attribute look-ups (about 20 us, 4 % of a one-pose `joints`)
        b = self._buffers
        return K.KinematicTree(*[b[n] for n in _TREE_BUFFERS], self.level_parents, self.level_sizes)

    @torch.jit.export
    def offsets(self, bones: Tensor) -> Tensor:
        """Each joint's origin in its parent's frame.

        Args:
            bones: (n_bones,) or (B, n_bones).

        Returns:
            (B or 1, J, 3) in the dtype of `bones`.
        """
        return K.joint_offsets(self.offset_w, bones, bones.dtype)

    def _offsets_lv(self, q: Tensor, bones: Tensor) -> Tensor:
        """(B or 1, J, 3) joint offsets in level order, in q's dtype."""
        self._check(q, bones)
        return K.joint_offsets(self.offset_w_lv, bones, q.dtype)

    def _fk(self, q: Tensor, bones: Tensor, need_rotations: bool, need_axes: bool
            ) -> Tuple[Tensor, Tensor, Tensor]:
        """`kinematics.forward_kinematics` in level order; in eager mode without autograd
        through the compiled chunk loop split over the threads."""
        off = self._offsets_lv(q, bones)
        tree = self.flat_tree()
        if torch.jit.is_scripting() or (torch.is_grad_enabled() and (q.requires_grad or off.requires_grad)):
            return K.forward_kinematics(tree, q, off, need_rotations, need_axes)
        return self._fk_threads(tree, q, off, need_rotations, need_axes)

    @torch.jit.unused
    def _fk_threads(self, tree: K.KinematicTree, q: Tensor, off: Tensor, need_rotations: bool, need_axes: bool
                    ) -> Tuple[Tensor, Tensor, Tensor]:
        R, p, a = K.fk_outputs(tree, q, need_rotations, need_axes)
        _run_split(_scripted("forward_kinematics_chunks"), q.shape[0], (tree, q, off, R, p, a))
        return R, p, a

    @torch.jit.export
    def frames(self, q: Tensor, bones: Tensor) -> Tuple[Tensor, Tensor]:
        """World rotations and positions of all joints.

        Args:
            q: (B, 38) joint coordinates.
            bones: (n_bones,) or (B, n_bones) metres.

        Returns:
            R: (B, J, 3, 3) world rotations. p: (B, J, 3) world positions, metres.
        """
        R, p, _ = self._fk(q, bones, True, False)
        return R.index_select(1, self.to_public), p.index_select(1, self.to_public)

    @torch.jit.export
    def joints(self, q: Tensor, bones: Tensor) -> Tensor:
        """Joint positions `J(q)`: (B, J, 3) metres, for q (B, 38)."""
        _, p, _ = self._fk(q, bones, False, False)
        return p.index_select(1, self.to_public)

    @torch.jit.export
    def kinematics(self, q: Tensor, bones: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """Everything a Jacobian needs from one FK pass, in joint order.

        Args:
            q: (B, 38). bones: (n_bones,) or (B, n_bones).

        Returns:
            R: (B, J, 3, 3) world rotations. p: (B, J, 3) positions.
            a: (B, 38, 3) world axis of each DOF (world x, y, z for the root
            translation). o: (B, 38, 3) world origin of each DOF.
        """
        R_lv, p_lv, a = self._fk(q, bones, True, True)
        eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(q.shape[0], 3, 3)
        return (R_lv.index_select(1, self.to_public), p_lv.index_select(1, self.to_public),
                torch.cat([eye, a], 1), p_lv[:, self.dof_joint_lv])

    @torch.jit.export
    def joints_and_jacobian(self, q: Tensor, bones: Tensor, out: Optional[Tensor] = None
                            ) -> Tuple[Tensor, Tensor]:
        """`joints` and the analytic geometric Jacobian `dJ/dq` from one FK pass.

        Args:
            q: (B, 38). bones: (n_bones,) or (B, n_bones).
            out: optional contiguous (B, 3J, 38) tensor of q's dtype that receives the
                Jacobian (every entry overwritten). Reuse one across calls of the same
                batch size: a fresh 200 K-pose Jacobian is 2.2 GB of new pages.

        Returns:
            joints: (B, J, 3). jacobian: (B, 3J, 38); row `3j + c` is coordinate c of joint j.
        """
        off = self._offsets_lv(q, bones)
        tree = self.flat_tree()
        if torch.jit.is_scripting():
            p, jac = K.joints_and_jacobian(tree, q, off, out)
        else:
            p, jac = self._joints_and_jacobian_threads(tree, q, off, out)
        return p.index_select(1, self.to_public), jac

    @torch.jit.unused
    def _joints_and_jacobian_threads(self, tree: K.KinematicTree, q: Tensor, off: Tensor, out: Optional[Tensor]
                                     ) -> Tuple[Tensor, Tensor]:
        """Eager `kinematics.joints_and_jacobian` through its compiled chunk loop, split
        over the threads (`_run_split`)."""
        B, n, J = q.shape[0], q.shape[1], len(self.joint_names)
        source, p, jac = K.jacobian_outputs(tree, q, out)
        _run_split(_scripted("jacobian_chunks"), B, (tree, q, off, source, p, jac))
        return p, jac.view(B, 3 * J, n)

    @torch.jit.export
    def jacobian(self, q: Tensor, bones: Tensor, out: Optional[Tensor] = None) -> Tensor:
        """Analytic geometric Jacobian `dJ/dq`: (B, 3J, 38) for q (B, 38); `out` as in
        `joints_and_jacobian`."""
        return self.joints_and_jacobian(q, bones, out)[1]

    @torch.jit.export
    def jacobian_t(self, q: Tensor, bones: Tensor, residual: Tensor) -> Tensor:
        """`(dJ/dq)^T r` without forming the Jacobian.

        Args:
            q: (B, 38). bones: (n_bones,) or (B, n_bones).
            residual: (B, J, 3) one vector per joint.

        Returns:
            (B, 38).
        """
        _, p, a, o = self.kinematics(q, bones)
        return K.jacobian_transpose(p, a, o, self.ancestor, self.prismatic, residual)

    def forward(self, q: Tensor, bones: Tensor) -> Tensor:
        """Same as `joints`: (B, J, 3)."""
        return self.joints(q, bones)

    # ------------------------------------------------------------ reference chain
    @torch.jit.unused
    def urdf(self, bones: Tensor) -> str:
        """A URDF description of the skeleton for `bones` (n_bones,); joint names = DOF names."""
        if bones.dim() != 1 or bones.shape[0] != len(self.bone_names):
            raise ValueError(f"bones must have shape ({len(self.bone_names)},), got {list(bones.shape)}")
        off = self.offsets(bones.to(torch.float64))[0].tolist()
        lim = self.limits.tolist()
        lines = ['<?xml version="1.0"?>', '<robot name="cascade_skeleton">', '  <link name="world"/>']

        def joint(name: str, kind: str, parent: str, child: str, xyz, axis, k: int = -1) -> None:
            lines.append(f'  <link name="{child}"/>')
            lines.append(f'  <joint name="{name}" type="{kind}">')
            lines.append(f'    <parent link="{parent}"/><child link="{child}"/>')
            lines.append('    <origin xyz="{} {} {}" rpy="0 0 0"/>'.format(*(repr(float(v)) for v in xyz)))
            if kind != "fixed":
                lines.append('    <axis xyz="{} {} {}"/>'.format(*axis))
                lines.append(f'    <limit lower="{lim[k][0]!r}" upper="{lim[k][1]!r}" effort="0" velocity="0"/>')
            lines.append("  </joint>")

        parent_link = "world"
        for c, name in enumerate(("root_tx", "root_ty", "root_tz")):
            ax = [0, 0, 0]
            ax[c] = 1
            joint(name, "prismatic", parent_link, name + "_link", (0.0, 0.0, 0.0), ax, c)
            parent_link = name + "_link"
        for j, (seg, par, order, dofs, _) in enumerate(_JOINTS):
            parent_link = parent_link if seg == "root" else par
            xyz = off[j] if seg != "root" else (0.0, 0.0, 0.0)
            if not order:
                joint(seg + "_fixed", "fixed", parent_link, seg, xyz, None)
                continue
            for s, axl in enumerate(order):
                name = dofs[axl]
                child = seg if s == len(order) - 1 else name + "_link"
                ax = [0, 0, 0]
                ax["xyz".index(axl)] = 1
                joint(name, "revolute", parent_link, child, xyz if s == 0 else (0.0, 0.0, 0.0), ax,
                      DOF_NAMES.index(name))
                parent_link = child
        lines.append("</robot>")
        return "\n".join(lines)

    @torch.jit.unused
    def chain(self, bones: Tensor):
        """The reference pytorch-kinematics `Chain` for `bones` (n_bones,).

        Its joint names are `dof_names`; its link named after each joint sits at that
        joint's origin.
        """
        import pytorch_kinematics as pk

        return pk.build_chain_from_urdf(self.urdf(torch.as_tensor(bones)).encode())


def tpose_poses(n: int, generator: Optional[torch.Generator] = None, jitter_deg: float = 3.0,
                skeleton: Optional[Skeleton] = None) -> Tensor:
    """T-poses as people perform them: `Skeleton.t_pose()` plus uniform joint-angle jitter.

    Args:
        n: number of poses. generator: randomness.
        jitter_deg: half-width of the uniform jitter of every rotational DOF, degrees.
        skeleton: gives the T-pose and the limits; default skeleton if None.

    Returns:
        (n, 38) float32, root at the origin, clamped to the joint limits.
    """
    sk = skeleton if skeleton is not None else Skeleton.default()
    q = sk.t_pose().double().unsqueeze(0).repeat(n, 1)
    u = torch.rand(n, q.shape[1] - 3, generator=generator, dtype=torch.float64) * 2.0 - 1.0
    q[:, 3:] += math.radians(jitter_deg) * u
    lim = sk.limits.double()
    return torch.maximum(torch.minimum(q, lim[:, 1]), lim[:, 0]).float()


def _mirror_name(name: str) -> str:
    """The name of `name`'s counterpart on the other side ("lhand" <-> "rhand"); itself if central."""
    for a, b in (("l", "r"), ("r", "l")):
        other = b + name[1:]
        if name.startswith(a) and other in DOF_NAMES + JOINT_NAMES:
            return other
    return name


# Left-right mirror image through the body's sagittal plane x = 0 (x -> -x). The rest
# offsets of the two sides are mirror images and every DOF turns about a coordinate axis,
# so with M = diag(-1, 1, 1): M Rx(a) M = Rx(a), M Ry(b) M = Ry(-b), M Rz(c) M = Rz(-c).
# A mirrored pose is then the pose with its sides swapped, its y and z angles and root_tx
# negated - exact for any Euler order, and the joint limits map onto each other.
MIRROR_DOF: List[int] = [DOF_NAMES.index(_mirror_name(n)) for n in DOF_NAMES]
MIRROR_SIGN: List[float] = [-1.0 if n == "root_tx" or n.endswith(("_ry", "_rz")) else 1.0 for n in DOF_NAMES]
MIRROR_JOINT: List[int] = [JOINT_NAMES.index(_mirror_name(n)) for n in JOINT_NAMES]


def mirror_pose(q: Tensor) -> Tensor:
    """The left-right mirror image of poses (reflected through the plane x = 0).

    With the same bones, `joints(mirror_pose(q))[..., MIRROR_JOINT, :]` is `joints(q)` with
    x negated (the left hand goes where the right hand was, reflected).

    Args:
        q: (..., 38) poses, any float dtype.

    Returns:
        (..., 38) the mirrored poses, same dtype; within the joint limits if `q` is.
    """
    if q.shape[-1] != len(DOF_NAMES):
        raise ValueError(f"mirror_pose: expected (..., {len(DOF_NAMES)}) poses, got shape {tuple(q.shape)}")
    sign = torch.tensor(MIRROR_SIGN, dtype=q.dtype, device=q.device)
    return q[..., MIRROR_DOF] * sign
