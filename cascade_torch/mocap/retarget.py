"""Retarget a source `Motion` onto the 38-DOF skeleton (the paper's skeleton normalisation).

The source skeleton (CMU ASF, CMU BVH, Bandai BVH or a user's) is reduced to 24
points that correspond to our joints through a joint map. Our bone lengths are
measured from those points; the joint angles are then solved so that every bone
*direction* and each 3-DOF segment's twist follow the source, whatever the two
skeletons' proportions:

1. An analytic start per frame: the desired world rotation of each 3-DOF segment is
   the source segment's rotation times a fixed rest alignment (the rotation taking
   our rest bone direction onto the source's, in the source segment's frame), and
   is decomposed into our Euler order down the tree; 1- and 2-DOF joints take the
   angles that point their bone along the source's. Euler angles are unwrapped over
   time, which gives the continuity a warm start from the previous frame would.
2. A batched damped Gauss-Newton (Levenberg-Marquardt) refinement on the analytic
   Jacobian of `Skeleton.joints`: residuals are bone vectors minus our length times
   the source direction, twist markers perpendicular to each 3-DOF bone, and the
   root position; each step is clamped to the joint limits.
3. The root height is shifted per frame so that our lowest foot point is as high
   above the floor as the source's.
"""

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ..skeleton.definition import _CLAV_DROP, DEFAULT_LENGTHS, DEFAULT_RADII, LENGTH_NAMES, Skeleton
from .motion import Motion

# Our joint -> source point: a joint name, "mid:A,B" (midpoint), or "extend:A" (a point
# one decimetre past joint A along the rest direction of the bone that enters A, carried
# by A's rotation: for end sites that the source stores with zero length).
JointMap = Dict[str, str]

CMU_ASF_MAP: JointMap = {
    "root": "mid:lfemur,rfemur", "upperback": "upperback", "head": "lowerneck", "head_end": "head_end",
    "lclavicle": "lclavicle", "lhumerus": "lhumerus", "lradius": "lradius", "lhand": "lwrist",
    "lhand_end": "lfingers_end", "rclavicle": "rclavicle", "rhumerus": "rhumerus", "rradius": "rradius",
    "rhand": "rwrist", "rhand_end": "rfingers_end", "lfemur": "lfemur", "ltibia": "ltibia",
    "lfoot": "lfoot", "ltoes": "ltoes", "ltoes_end": "ltoes_end", "rfemur": "rfemur", "rtibia": "rtibia",
    "rfoot": "rfoot", "rtoes": "rtoes", "rtoes_end": "rtoes_end",
}
CMU_BVH_MAP: JointMap = {
    "root": "mid:LeftHip,RightHip", "upperback": "Chest", "head": "lowerneck", "head_end": "Head_end",
    "lclavicle": "LeftCollar", "lhumerus": "LeftShoulder", "lradius": "LeftElbow", "lhand": "LeftWrist",
    "lhand_end": "LFingers_end", "rclavicle": "RightCollar", "rhumerus": "RightShoulder",
    "rradius": "RightElbow", "rhand": "RightWrist", "rhand_end": "RFingers_end", "lfemur": "LeftHip",
    "ltibia": "LeftKnee", "lfoot": "LeftAnkle", "ltoes": "LeftToe", "ltoes_end": "LeftToe_end",
    "rfemur": "RightHip", "rtibia": "RightKnee", "rfoot": "RightAnkle", "rtoes": "RightToe",
    "rtoes_end": "RightToe_end",
}
BANDAI_BVH_MAP: JointMap = {
    "root": "mid:UpperLeg_L,UpperLeg_R", "upperback": "Chest", "head": "Neck", "head_end": "extend:Head",
    "lclavicle": "Shoulder_L", "lhumerus": "UpperArm_L", "lradius": "LowerArm_L", "lhand": "Hand_L",
    "lhand_end": "extend:Hand_L", "rclavicle": "Shoulder_R", "rhumerus": "UpperArm_R",
    "rradius": "LowerArm_R", "rhand": "Hand_R", "rhand_end": "extend:Hand_R", "lfemur": "UpperLeg_L",
    "ltibia": "LowerLeg_L", "lfoot": "Foot_L", "ltoes": "Toes_L", "ltoes_end": "extend:Toes_L",
    "rfemur": "UpperLeg_R", "rtibia": "LowerLeg_R", "rfoot": "Foot_R", "rtoes": "Toes_R",
    "rtoes_end": "extend:Toes_R",
}
BUILTIN_MAPS: Dict[str, JointMap] = {"cmu_asf": CMU_ASF_MAP, "cmu_bvh": CMU_BVH_MAP, "bandai_bvh": BANDAI_BVH_MAP}

# Bones whose direction some DOF of ours controls: these are fitted and reported as the
# direction error.
DIRECTION_PAIRS: List[Tuple[str, str]] = [
    ("root", "upperback"), ("root", "lfemur"), ("root", "rfemur"), ("upperback", "head"),
    ("head", "head_end"), ("lclavicle", "lhumerus"), ("rclavicle", "rhumerus"),
    ("lhumerus", "lradius"), ("lradius", "lhand"), ("rhumerus", "rradius"), ("rradius", "rhand"),
    ("lfemur", "ltibia"), ("ltibia", "lfoot"), ("lfoot", "ltoes"),
    ("rfemur", "rtibia"), ("rtibia", "rfoot"), ("rfoot", "rtoes"),
]
# Bones that are rigid in our skeleton (no wrist or toe joint, as in the paper's 38-DOF
# model): they cannot follow the source, so they are reported apart and not fitted.
RIGID_PAIRS: List[Tuple[str, str]] = [
    ("lhand", "lhand_end"), ("rhand", "rhand_end"), ("ltoes", "ltoes_end"), ("rtoes", "rtoes_end"),
]
# 3-DOF segments: (our joint, the child that defines its bone, rest unit vector across the bone).
_TWIST: List[Tuple[str, str, Tuple[float, float, float]]] = [
    ("upperback", "head", (0.0, 0.0, -1.0)), ("head", "head_end", (0.0, 0.0, -1.0)),
    ("lhumerus", "lradius", (0.0, 0.0, -1.0)), ("rhumerus", "rradius", (0.0, 0.0, -1.0)),
    ("lfemur", "ltibia", (0.0, 0.0, -1.0)), ("rfemur", "rtibia", (0.0, 0.0, -1.0)),
    ("lfoot", "ltoes", (0.0, -1.0, 0.0)), ("rfoot", "rtoes", (0.0, -1.0, 0.0)),
]
_FOOT_POINTS = ["lfoot", "ltoes", "ltoes_end", "rfoot", "rtoes", "rtoes_end"]


class RetargetError(ValueError):
    """The motion cannot be retargeted (unknown joint names, degenerate skeleton)."""


@dataclass
class RetargetResult:
    """Joint coordinates on our skeleton for every frame of a clip.

    Attributes:
        q: (T, 38) float32 joint coordinates (metres, radians), camera frame.
        bones: (n_bones,) float32 lengths and radii used, metres.
        direction_error_deg: (T, P) angle between our and the source's direction for
            each articulated bone of `pairs`.
        pairs: the (joint, joint) names of the direction columns.
        rigid_error_deg: (T, 4) the same for `RIGID_PAIRS` (hand and toe ends).
        joint_map: the map that was used.
    """

    q: np.ndarray
    bones: np.ndarray
    direction_error_deg: np.ndarray
    pairs: List[Tuple[str, str]]
    rigid_error_deg: np.ndarray
    joint_map: JointMap


def detect_map(motion: Motion) -> JointMap:
    """The built-in joint map whose source joints all exist in `motion`.

    Raises:
        RetargetError: none fits; the message lists the motion's joint names.
    """
    names = set(motion.joint_names)
    for jm in BUILTIN_MAPS.values():
        if all(_spec_joints(s) <= names for s in jm.values()):
            return jm
    raise RetargetError(
        f"{motion.source}: no built-in joint map fits joints {sorted(names)}; pass joint_map= "
        f"(our joint -> source joint, 'mid:A,B' or 'extend:A') for all of {sorted(CMU_ASF_MAP)}"
    )


def _segment_joint(motion: Motion, spec: str) -> int:
    """Index of the source joint whose rotation carries the segment of a map entry.

    For "mid:A,B" that is the lowest common ancestor of A and B (the pelvis for hips).
    """
    if not spec.startswith("mid:"):
        return motion.joint_index(spec.split(":")[-1])
    a, b = (motion.joint_index(x) for x in spec[4:].split(","))
    chain = set()
    while a >= 0:
        chain.add(a)
        a = motion.parents[a]
    while b not in chain:
        b = motion.parents[b]
    return b


def _spec_joints(spec: str) -> set:
    if spec.startswith("mid:"):
        return set(spec[4:].split(","))
    if spec.startswith("extend:"):
        return {spec[7:]}
    return {spec}


def source_points(motion: Motion, joint_map: JointMap, names: Sequence[str]) -> np.ndarray:
    """Source positions of our joints `names` per `joint_map`: (T, len(names), 3) metres."""
    P, R = motion.positions, motion.rotations
    out = np.empty((P.shape[0], len(names), 3))
    for i, n in enumerate(names):
        if n not in joint_map:
            raise RetargetError(f"joint map has no entry for our joint {n!r}")
        spec = joint_map[n]
        missing = _spec_joints(spec) - set(motion.joint_names)
        if missing:
            raise RetargetError(f"{motion.source}: joint map entry {n!r} -> {spec!r} names unknown joints {sorted(missing)}")
        if spec.startswith("mid:"):
            a, b = (motion.joint_index(x) for x in spec[4:].split(","))
            out[:, i] = 0.5 * (P[:, a] + P[:, b])
        elif spec.startswith("extend:"):
            k = motion.joint_index(spec[7:])
            d = motion.offsets[k] / max(np.linalg.norm(motion.offsets[k]), 1e-9)
            out[:, i] = P[:, k] + 0.1 * (R[:, k] @ d)
        else:
            out[:, i] = P[:, motion.joint_index(spec)]
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b: (3, 3)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: turn 180 deg about any axis perpendicular to a
        axis = _unit(np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]))
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _euler(Rm: np.ndarray, order: str) -> np.ndarray:
    """Angles (T, 3) in DOF order x, y, z with `R = R_o0 R_o1 R_o2` for Tait-Bryan `order`."""
    i, j, k = ("xyz".index(c) for c in order)
    eps = 1.0 if (j - i) % 3 == 1 else -1.0
    b = np.arcsin(np.clip(eps * Rm[:, i, k], -1.0, 1.0))
    a = np.arctan2(-eps * Rm[:, j, k], Rm[:, k, k])
    c = np.arctan2(-eps * Rm[:, i, j], Rm[:, i, i])
    out = np.empty((Rm.shape[0], 3))
    out[:, i], out[:, j], out[:, k] = a, b, c
    return out


def _rot(axis: int, ang: np.ndarray) -> np.ndarray:
    c, s = np.cos(ang), np.sin(ang)
    m = np.zeros(ang.shape + (3, 3))
    u, v = (axis + 1) % 3, (axis + 2) % 3
    m[..., axis, axis] = 1
    m[..., u, u], m[..., v, v], m[..., u, v], m[..., v, u] = c, c, -s, s
    return m


def estimate_bones(sk: Skeleton, S: np.ndarray, joint_map: JointMap) -> np.ndarray:
    """Our bone lengths from the source points S (T, 24, 3); radii scaled with the body.

    Lengths the source does not store (zero-length end sites, "extend:" entries) take
    our default proportions scaled by the measured leg and spine lengths.
    """
    jn = sk.joint_names.index

    def dist(a: str, b: str) -> float:
        if joint_map[b].startswith("extend:") or joint_map[a].startswith("extend:"):
            return float("nan")
        d = np.linalg.norm(S[:, jn(b)] - S[:, jn(a)], axis=-1)
        return float(np.median(d)) if np.median(d) > 1e-3 else float("nan")

    def both(a: str, b: str) -> float:
        d = [x for x in (dist("l" + a, "l" + b), dist("r" + a, "r" + b)) if np.isfinite(x)]
        return float(np.mean(d)) if d else float("nan")

    clav_norm = float(np.hypot(1.0, _CLAV_DROP))
    measured = {
        "pelvis": dist("lfemur", "rfemur") / 2, "lowerback": dist("root", "upperback"),
        "upperback": dist("upperback", "head"), "head": dist("head", "head_end"),
        "clavicle": both("clavicle", "humerus") / clav_norm,
        "humerus": both("humerus", "radius"), "radius": both("radius", "hand"), "hand": both("hand", "hand_end"),
        "femur": both("femur", "tibia"), "tibia": both("tibia", "foot"), "foot": both("foot", "toes"),
        "toes": both("toes", "toes_end"),
    }
    ref = ["lowerback", "upperback", "femur", "tibia"]
    scale = float(np.mean([measured[n] / DEFAULT_LENGTHS[LENGTH_NAMES.index(n)] for n in ref]))
    if not np.isfinite(scale) or not 0.3 < scale < 3.0:
        raise RetargetError(f"implausible source skeleton: leg/spine lengths are {scale:.2f} x an average adult's")
    lengths = [
        measured[n] if np.isfinite(measured[n]) else scale * DEFAULT_LENGTHS[i] for i, n in enumerate(LENGTH_NAMES)
    ]
    radii = [scale * r for r in DEFAULT_RADII]
    return np.asarray(lengths + radii, dtype=np.float64)


def _kabsch(Rs: np.ndarray, pairs: List[Tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Constant rotation A (3, 3) with `Rs(t) @ A @ v ~ w(t)` for every (v, w, weight) pair.

    Args:
        Rs: (T, 3, 3) source segment rotations.
        pairs: our rest vector v (3,), source world vectors w (T, 3), weights (T,).
    """
    M = np.zeros((3, 3))
    for v, w, wt in pairs:
        loc = np.einsum("tji,tj->ti", Rs, _unit(w))  # w in the source segment's frame
        M += np.einsum("t,ti,j->ij", wt, loc, _unit(v))
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _segment_frames(sk: Skeleton, motion: Motion, joint_map: JointMap, S: np.ndarray, bones: np.ndarray) -> Dict[str, np.ndarray]:
    """Desired world rotations (T, 3, 3) of our root and 3-DOF segments.

    Each is the source segment's rotation times a constant alignment fitted over the
    clip (`_kabsch`) so that our rest bone direction follows the source bone and our
    rest bend axis follows the source's bend plane (elbow, knee, ankle) or body line
    (hips, shoulders). Fitting it over the clip, not at the rest pose, makes it
    independent of the source's rest posture (Bandai's rest has every bone along x).
    """
    jn = sk.joint_names.index
    off = sk.offsets(torch.as_tensor(bones))[0].numpy()
    one = np.ones(S.shape[0])

    def vec(a: str, b: str) -> np.ndarray:
        return S[:, jn(b)] - S[:, jn(a)]

    def bend(a: str, b: str, c: str) -> Tuple[np.ndarray, np.ndarray]:
        n = np.cross(_unit(vec(a, b)), _unit(vec(b, c)))
        return n, np.linalg.norm(n, axis=-1)

    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    specs: Dict[str, List[Tuple[np.ndarray, np.ndarray, np.ndarray]]] = {
        "root": [(ey, vec("root", "upperback"), one), (ex, vec("rfemur", "lfemur"), one)],
        "upperback": [(ey, vec("upperback", "head"), one), (ex, vec("rhumerus", "lhumerus"), 0.5 * one)],
        "head": [(ey, vec("head", "head_end"), one), (ex, vec("rhumerus", "lhumerus"), 0.2 * one)],
    }
    for s in "lr":
        # elbow and knee flex about our local x; the ankle's bend normal is -x at rest
        n, w = bend(f"{s}humerus", f"{s}radius", f"{s}hand")
        specs[f"{s}humerus"] = [(off[jn(f"{s}radius")], vec(f"{s}humerus", f"{s}radius"), one), (-ex, n, w)]
        n, w = bend(f"{s}femur", f"{s}tibia", f"{s}foot")
        specs[f"{s}femur"] = [(off[jn(f"{s}tibia")], vec(f"{s}femur", f"{s}tibia"), one), (ex, n, w)]
        n, w = bend(f"{s}tibia", f"{s}foot", f"{s}toes")
        specs[f"{s}foot"] = [(off[jn(f"{s}toes")], vec(f"{s}foot", f"{s}toes"), one), (-ex, n, w)]
    out = {}
    for our, pairs in specs.items():
        Rs = motion.rotations[:, _segment_joint(motion, joint_map[our])]
        out[our] = Rs @ _kabsch(Rs, pairs)
    return out


def _analytic_start(sk: Skeleton, S: np.ndarray, Wd: Dict[str, np.ndarray]) -> np.ndarray:
    """Per-frame joint angles from the desired segment frames `Wd` (see module docstring)."""
    T = S.shape[0]
    jn = sk.joint_names.index
    dn = sk.dof_names.index
    lim = sk.limits.numpy()
    q = np.zeros((T, 38))
    q[:, 0:3] = S[:, jn("root")]
    q[:, 3:6] = _euler(Wd["root"], "yxz")
    W = {"root": Wd["root"]}

    def set_euler(our: str, parent: str, order: str) -> None:
        idx = [dn(f"{our}_r{c}") for c in "xyz"]
        ang = np.clip(_euler(np.swapaxes(W[parent], 1, 2) @ Wd[our], order), lim[idx, 0], lim[idx, 1])
        q[:, idx] = ang
        Rm = W[parent]
        for c in order:
            Rm = Rm @ _rot("xyz".index(c), ang[:, "xyz".index(c)])
        W[our] = Rm

    def src_dir_local(parent: str, a: str, b: str) -> np.ndarray:
        return np.einsum("tji,tj->ti", W[parent], _unit(S[:, jn(b)] - S[:, jn(a)]))

    def set_angle(name: str, value: np.ndarray) -> None:
        q[:, dn(name)] = np.clip(value, lim[dn(name), 0], lim[dn(name), 1])

    set_euler("upperback", "root", "xyz")
    set_euler("head", "upperback", "xyz")
    for s, sign in (("l", 1.0), ("r", -1.0)):
        # clavicle: Ry Rz turns the rest direction (+-1, drop, 0) onto the source's.
        d = src_dir_local("upperback", f"{s}clavicle", f"{s}humerus") * np.array([sign, 1.0, 1.0])
        set_angle(f"{s}clavicle_ry", sign * np.arctan2(-d[:, 2], d[:, 0]))
        set_angle(f"{s}clavicle_rz", sign * (np.arcsin(np.clip(d[:, 1], -1, 1)) - np.arctan(_CLAV_DROP)))
        W[f"{s}clavicle"] = W["upperback"] @ _rot(1, q[:, dn(f"{s}clavicle_ry")]) @ _rot(2, q[:, dn(f"{s}clavicle_rz")])
        set_euler(f"{s}humerus", f"{s}clavicle", "xyz")
        d = src_dir_local(f"{s}humerus", f"{s}radius", f"{s}hand")
        set_angle(f"{s}radius_rx", np.arctan2(d[:, 2], d[:, 1]))
        set_euler(f"{s}femur", "root", "xyz")
        d = src_dir_local(f"{s}femur", f"{s}tibia", f"{s}foot")
        set_angle(f"{s}tibia_rx", np.arctan2(d[:, 2], d[:, 1]))
        W[f"{s}tibia"] = W[f"{s}femur"] @ _rot(0, q[:, dn(f"{s}tibia_rx")])
        set_euler(f"{s}foot", f"{s}tibia", "xzy")
    q[:, 3:] = np.unwrap(q[:, 3:], axis=0)
    return q


def _residuals(
    sk: Skeleton, q: torch.Tensor, bones: torch.Tensor, tgt: Dict[str, torch.Tensor], pairs: Tuple[torch.Tensor, torch.Tensor],
    twist: Tuple[torch.Tensor, torch.Tensor, torch.Tensor], w_twist: float
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Stacked residuals (T, M) and their Jacobian (T, M, 38).

    Residuals: bone vectors minus our length times the source direction, the root
    position, and twist markers `0.1 R_j u_j` against their targets.
    """
    T = q.shape[0]
    R, p, a_w, _ = sk.kinematics(q, bones)
    jac = sk.jacobian(q, bones).view(T, -1, 3, 38)
    a, b = pairs
    r_dir = (p[:, b] - p[:, a]) - tgt["dir"]  # (T, P, 3)
    j_dir = jac[:, b] - jac[:, a]
    tj, tu, tmove = twist  # (M,), (M, 3), (M, 38) which DOFs turn each marker
    m_vec = 0.1 * (R[:, tj] @ tu.unsqueeze(-1)).squeeze(-1)  # (T, M, 3)
    # a marker rides on its segment: d m / d q_k = a_k x m for every DOF that turns it
    j_tw = torch.cross(a_w[:, None], m_vec[:, :, None].expand(-1, -1, 38, -1), dim=-1) * tmove[None, :, :, None]
    r = torch.cat([r_dir.reshape(T, -1), p[:, 0] - tgt["root"], (w_twist * (m_vec - tgt["twist"])).reshape(T, -1)], 1)
    jr = torch.cat([j_dir.reshape(T, -1, 38), jac[:, 0], w_twist * j_tw.transpose(2, 3).reshape(T, -1, 38)], 1)
    return r, jr


def retarget(
    motion: Motion,
    skeleton: Optional[Skeleton] = None,
    bones: Optional[Union[np.ndarray, torch.Tensor]] = None,
    joint_map: Optional[JointMap] = None,
    iterations: int = 3,
    twist_weight: float = 0.5,
    chunk: int = 4096,
) -> RetargetResult:
    """Joint coordinates q (T, 38) that reproduce `motion` on our skeleton.

    Args:
        motion: source motion (metres, camera frame), any frame rate.
        skeleton: ours; `Skeleton.default()` if None.
        bones: (n_bones,) to impose instead of measuring them from the source.
        joint_map: our joint -> source point; detected among the built-in maps if None.
        iterations: damped Gauss-Newton steps after the analytic start.
        twist_weight: weight of the twist markers against bone directions.
        chunk: frames per batched solve.

    Returns:
        RetargetResult.

    Raises:
        RetargetError: unknown joint names or an implausible source skeleton.
    """
    sk = skeleton if skeleton is not None else Skeleton.default()
    jm = joint_map if joint_map is not None else detect_map(motion)
    names = sk.joint_names
    S = source_points(motion, jm, names)
    if not np.all(np.isfinite(S)):
        raise RetargetError(f"{motion.source}: source positions contain NaN or inf")
    b = estimate_bones(sk, S, jm) if bones is None else np.asarray(bones, dtype=np.float64)
    if b.shape != (len(sk.bone_names),):
        raise RetargetError(f"bones must have shape ({len(sk.bone_names)},), got {b.shape}")
    Wd = _segment_frames(sk, motion, jm, S, b)
    q0 = _analytic_start(sk, S, Wd)

    jn = names.index
    pairs = [(jn(a), jn(c)) for a, c in DIRECTION_PAIRS]
    # float32 is plenty for angles and quarter the memory traffic of float64
    dtype = torch.float32
    bt = torch.as_tensor(b, dtype=dtype)
    rest = sk.joints(torch.zeros(1, 38, dtype=dtype), bt)[0]
    plen = torch.stack([(rest[c] - rest[a]).norm() for a, c in pairs])
    St = torch.as_tensor(S, dtype=dtype)
    d_src = torch.stack([St[:, c] - St[:, a] for a, c in pairs], 1)
    d_src = d_src / d_src.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    # twist markers: a rest vector across each 3-DOF bone, carried by the desired frame
    tj = torch.tensor([jn(our) for our, _, _ in _TWIST])
    tu = torch.tensor([u for _, _, u in _TWIST], dtype=dtype)
    tmove = sk.ancestor[tj].bool() | (sk.dof_joint[None, :] == tj[:, None])
    tmove[:, 0:3] = False
    twist = (tj, tu, tmove.to(dtype))
    tw_tgt_t = torch.stack([0.1 * (torch.as_tensor(Wd[our]) @ torch.tensor(u, dtype=torch.float64))
                            for our, _, u in _TWIST], 1).to(dtype)
    pairs_t = (torch.tensor([i for i, _ in pairs]), torch.tensor([j for _, j in pairs]))

    lim = sk.limits.to(dtype)
    q = torch.as_tensor(q0, dtype=dtype)
    out = []
    for s in range(0, q.shape[0], chunk):
        qc = q[s : s + chunk].clone()
        tgt = {"dir": d_src[s : s + chunk] * plen[None, :, None], "root": St[s : s + chunk, 0],
               "twist": tw_tgt_t[s : s + chunk]}
        for _ in range(iterations):
            r, Jr = _residuals(sk, qc, bt, tgt, pairs_t, twist, twist_weight)
            H = Jr.transpose(1, 2) @ Jr
            g = (Jr.transpose(1, 2) @ r.unsqueeze(-1)).squeeze(-1)
            lam = 1e-4 + 1e-3 * H.diagonal(dim1=1, dim2=2).mean(-1, keepdim=True)
            H = H + torch.diag_embed(lam.expand(-1, 38))
            qc = qc - torch.linalg.solve(H, g)
            # the root turns freely (a heading can be anything); the joints keep their limits
            qc[:, 6:] = torch.maximum(torch.minimum(qc[:, 6:], lim[6:, 1]), lim[6:, 0])
        out.append(qc)
    q = torch.cat(out)
    q[:, 3:6] = torch.remainder(q[:, 3:6] + math.pi, 2 * math.pi) - math.pi

    # feet on the floor where the source's are: match the lowest foot point's height
    P = sk.joints(q, bt)
    fp = [jn(n) for n in _FOOT_POINTS]
    q[:, 1] += St[:, fp, 1].max(1).values - P[:, fp, 1].max(1).values

    P = sk.joints(q, bt)
    return RetargetResult(
        q=q.float().numpy(), bones=b.astype(np.float32),
        direction_error_deg=_angle_deg(P, St, pairs), pairs=list(DIRECTION_PAIRS),
        rigid_error_deg=_angle_deg(P, St, [(jn(a), jn(c)) for a, c in RIGID_PAIRS]), joint_map=dict(jm),
    )


def _angle_deg(P: torch.Tensor, S: torch.Tensor, pairs: List[Tuple[int, int]]) -> np.ndarray:
    """(T, len(pairs)) angle between our and the source's direction of each pair, degrees."""
    a = torch.tensor([i for i, _ in pairs])
    c = torch.tensor([j for _, j in pairs])
    d1, d2 = P[:, c] - P[:, a], S[:, c] - S[:, a]
    cos = (d1 * d2).sum(-1) / (d1.norm(dim=-1) * d2.norm(dim=-1)).clamp_min(1e-12)
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0))).float().numpy()
