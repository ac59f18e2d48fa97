"""Kinematic pose-indexed depth features of the paper's Eq. 6-8.

A feature is a pair of probes, each a 3D offset attached to a joint's frame in the
canonical (q = 0) pose. Under the current pose estimate the offsets move with the
joints' world transforms (`x = p_i + R_i @ offset`, Eq. 7), are projected into the
depth image, and the feature is the difference of the two depths read there
(Eq. 6). Half of the features use the same joint for both probes (unary), half two
different joints (binary); offsets are uniform in a ball whose radius adapts to the
body part (Eq. 8, see `joint_probe_radii`). `mode="relative"` (an extension, the
cascade's default) replaces each probe's depth by its clamped distance to the
surface behind it, `clamp(d - z_probe, +-clip)`, before differencing: the value
then says where the body lies relative to the current estimate, which generalised
better to unseen clips (`combine_probes`).

The pure tensor kernels (`probe_points`, `project_probes`, `read_image`,
`combine_probes`, `features_from_image`), which the scripted model and the runtime
call, live in `ops.probes`; this module keeps the eager helpers (`FeatureSpec`,
`sample_features`, `compute_features`) used in training. Depth can be read from full
in-memory images `(B, H, W)` or straight from the dataset's compact storage
(`data.compact.CompactDepth`: per-frame foreground crops in a flat uint16 millimetre
array), which never builds full images.
"""

from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor

from ..data.compact import DepthSource, source_len, source_select
from ..ops.probes import combine_probes, probe_matrix, probe_points, project_probes, read_image
from ..skeleton.definition import DEFAULT_LENGTHS, DEFAULT_RADII, LENGTH_NAMES, RADIUS_NAMES, Skeleton
from .objectives import Objective

# --------------------------------------------------------------------------- Eq. 8
# Each anchor joint belongs to one body part; the part's (bone length, segment
# radius) pair sets its probe radius relative to the limbs (the criterion radius).
_ROOT_PART_JOINTS = ("root",)
_TORSO_PART_JOINTS = ("upperback", "head", "lclavicle", "rclavicle")
_ROOT_PART = ("lowerback", "abdomen")  # root -> upperback segment, its girth
_TORSO_PART = ("upperback", "chest")  # upperback -> neck segment, its girth
_LIMB_PARTS = (("humerus", "upperarm"), ("radius", "forearm"), ("femur", "thigh"), ("tibia", "shin"))


def _part_product(length: str, radius: str, lengths: Sequence[float], radii: Sequence[float]) -> float:
    return float(lengths[LENGTH_NAMES.index(length)]) * float(radii[RADIUS_NAMES.index(radius)])


def part_radius_ratios(bones: Optional[Tensor] = None) -> Dict[str, float]:
    """Eq. 8's ratios `Bl * Br / (Bl^l * Br^l)` for the root and torso parts.

    The limb reference `Bl^l * Br^l` is the mean of `length * radius` over the four
    long limb bones (humerus/upper arm, radius/forearm, femur/thigh, tibia/shin).
    The root part is the lower back (root to upperback) with the abdomen radius, the
    torso part the upper back with the chest radius. With the default bones the
    ratios are 1.565 (root) and 2.269 (torso), so a 100 mm criterion gives probe
    balls of 156.5 mm and 226.9 mm.

    Args:
        bones: (n_bones,) lengths then radii, metres; the default adult if None.

    Returns:
        {"root": ratio, "torso": ratio, "limb": 1.0}
    """
    if bones is None:
        lengths, radii = list(DEFAULT_LENGTHS), list(DEFAULT_RADII)
    else:
        b = [float(v) for v in bones.reshape(-1).tolist()]
        lengths, radii = b[: len(LENGTH_NAMES)], b[len(LENGTH_NAMES):]
    limb = sum(_part_product(l, r, lengths, radii) for l, r in _LIMB_PARTS) / len(_LIMB_PARTS)
    return {
        "root": _part_product(*_ROOT_PART, lengths, radii) / limb,
        "torso": _part_product(*_TORSO_PART, lengths, radii) / limb,
        "limb": 1.0,
    }


def joint_probe_radii(skeleton: Skeleton, probe_radius: float, bones: Optional[Tensor] = None) -> Tensor:
    """Probe-ball radius per anchor joint (Eq. 8), metres.

    `root` uses the root-part ratio, upperback/head/clavicles the torso-part ratio,
    every limb joint (humeri, radii, hands, femurs, tibiae, feet, toes and end
    sites) the criterion `probe_radius` itself.

    Returns:
        (J,) float32.
    """
    ratio = part_radius_ratios(bones)
    out = []
    for name in skeleton.joint_names:
        part = "root" if name in _ROOT_PART_JOINTS else "torso" if name in _TORSO_PART_JOINTS else "limb"
        out.append(probe_radius * ratio[part])
    return torch.tensor(out, dtype=torch.float32)


# ----------------------------------------------------------------------- the spec
@dataclass
class FeatureSpec:
    """F pose-indexed features: two probes, each an offset in a joint's canonical frame.

    Attributes:
        joint_a, joint_b: (F,) long anchor joint of each probe.
        offset_a, offset_b: (F, 3) float32 offsets in the anchor's local frame
            (equal to the world axes in the canonical pose q = 0), metres.
    """

    joint_a: Tensor
    joint_b: Tensor
    offset_a: Tensor
    offset_b: Tensor

    def __post_init__(self) -> None:
        F = self.joint_a.shape[0]
        for name, t, shape in (("joint_b", self.joint_b, (F,)), ("offset_a", self.offset_a, (F, 3)),
                               ("offset_b", self.offset_b, (F, 3))):
            if tuple(t.shape) != shape:
                raise ValueError(f"FeatureSpec.{name} must have shape {shape}, got {tuple(t.shape)}")
        self.joint_a = self.joint_a.long()
        self.joint_b = self.joint_b.long()
        self.offset_a = self.offset_a.float()
        self.offset_b = self.offset_b.float()

    def __len__(self) -> int:
        return int(self.joint_a.shape[0])

    def subset(self, index: Tensor) -> "FeatureSpec":
        """The features at `index` (e.g. only those a forest uses)."""
        return FeatureSpec(self.joint_a[index], self.joint_b[index], self.offset_a[index], self.offset_b[index])

    def tensors(self) -> Dict[str, Tensor]:
        return {"joint_a": self.joint_a, "joint_b": self.joint_b, "offset_a": self.offset_a,
                "offset_b": self.offset_b}


def candidate_joints(skeleton: Skeleton, group: str) -> List[int]:
    """Anchor joints of a stage: the group's joints and their parents, sorted."""
    if group not in skeleton.group_joints:
        raise ValueError(f"unknown group {group!r}; expected one of {sorted(skeleton.group_joints)}")
    parents = skeleton.parents.tolist()
    js = set(skeleton.group_joints[group])
    js |= {parents[j] for j in list(js) if parents[j] >= 0}
    return sorted(js)


def _uniform_ball(n: int, radius: Tensor, generator: Optional[torch.Generator]) -> Tensor:
    d = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
    r = torch.rand(n, generator=generator, dtype=torch.float64).pow(1.0 / 3.0)
    return (d * (r * radius.double()).unsqueeze(1)).float()


def sample_features(
    skeleton: Skeleton,
    group: str,
    n_features: int,
    probe_radius: float = 0.1,
    unary_fraction: float = 0.5,
    generator: Optional[torch.Generator] = None,
) -> FeatureSpec:
    """Draw a stage's features (paper §4.2.2, Eq. 8).

    Anchors come from `candidate_joints(skeleton, group)`. A fraction
    `unary_fraction` of the features (rounded) use one joint for both probes; the
    others a pair of distinct joints, uniformly among ordered pairs. Each offset is
    uniform in the ball of its anchor's radius (`joint_probe_radii`).

    Args:
        skeleton: the skeleton.
        group: stage group name (`root`, `torso`, `left_arm`, ...).
        n_features: F > 0.
        probe_radius: the limbs' (criterion) radius of Eq. 8, metres, > 0.
        unary_fraction: in [0, 1].
        generator: the only source of randomness.

    Returns:
        FeatureSpec with F features.
    """
    if n_features <= 0:
        raise ValueError(f"n_features must be > 0, got {n_features}")
    if not probe_radius > 0:
        raise ValueError(f"probe_radius must be > 0 metres, got {probe_radius}")
    if not 0.0 <= unary_fraction <= 1.0:
        raise ValueError(f"unary_fraction must be in [0, 1], got {unary_fraction}")
    cand = torch.tensor(candidate_joints(skeleton, group), dtype=torch.long)
    n_unary = int(round(n_features * unary_fraction))
    if cand.numel() < 2:
        n_unary = n_features
    n_bin = n_features - n_unary
    ja = torch.empty(n_features, dtype=torch.long)
    jb = torch.empty(n_features, dtype=torch.long)
    u = cand[torch.randint(cand.numel(), (n_unary,), generator=generator)]
    ja[:n_unary], jb[:n_unary] = u, u
    if n_bin:
        C = cand.numel()
        first = torch.randint(C, (n_bin,), generator=generator)
        # second != first: draw from C - 1 and skip over first.
        second = torch.randint(C - 1, (n_bin,), generator=generator)
        second = second + (second >= first).long()
        ja[n_unary:], jb[n_unary:] = cand[first], cand[second]
    radii = joint_probe_radii(skeleton, probe_radius)
    oa = _uniform_ball(n_features, radii[ja], generator)
    ob = _uniform_ball(n_features, radii[jb], generator)
    return FeatureSpec(ja, jb, oa, ob)


FEATURE_MODES: Tuple[str, ...] = ("depth_difference", "relative")


def _intrinsics(camera) -> Tuple[Tensor, int, int]:
    """(fx, fy, cx, cy) tensor and image size of a camera-like object or tensor."""
    if isinstance(camera, Tensor):
        raise TypeError("camera must be a Camera-like object with fx, fy, cx, cy, width, height")
    vals = [float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy")]
    return torch.tensor(vals, dtype=torch.float32), int(camera.height), int(camera.width)


def compute_features(
    spec: FeatureSpec,
    R: Tensor,
    p: Tensor,
    depth_source: DepthSource,
    camera,
    chunk: int = 1024,
    mode: str = "depth_difference",
    clip: float = 0.5,
) -> Tensor:
    """Eq. 6-7 for a batch: (B, F) float32 depth differences.

    Args:
        spec: the features.
        R: (B, J, 3, 3) joint world rotations under the current pose.
        p: (B, J, 3) joint world positions.
        depth_source: (B, H, W) float32 metres, or a `CompactDepth` / `SpilledDepth` of B frames.
        camera: object with `fx, fy, cx, cy, width, height` (e.g. `Camera.kinect_v2()`).
        chunk: frames per vectorised pass; about 1000 keeps the temporaries in cache (and
            is how many frames of a `SpilledDepth` are read into memory at a time).
        mode: "depth_difference" (Eq. 6) or "relative" (see `combine_probes`).
        clip: clamp of the relative mode, metres.

    Returns:
        (B, F) float32: depth at probe a minus depth at probe b, `BACKGROUND` for
        probes off the image.
    """
    intr, H, W = _intrinsics(camera)
    B, J = p.shape[0], p.shape[1]
    if R.shape != (B, J, 3, 3):
        raise ValueError(f"R must have shape ({B}, {J}, 3, 3), got {tuple(R.shape)}")
    if source_len(depth_source) != B:
        raise ValueError(f"depth source holds {source_len(depth_source)} frames, poses {B}")
    if isinstance(depth_source, Tensor) and tuple(depth_source.shape[1:]) != (H, W):
        raise ValueError(f"depth images are {tuple(depth_source.shape[1:])}, camera expects {(H, W)}")
    if not isinstance(depth_source, Tensor) and (depth_source.height, depth_source.width) != (H, W):
        raise ValueError(f"compact depth is {(depth_source.height, depth_source.width)}, camera expects {(H, W)}")
    if mode not in FEATURE_MODES:
        raise ValueError(f"feature mode must be one of {list(FEATURE_MODES)}, got {mode!r}")
    m = FEATURE_MODES.index(mode)
    anchors, A = probe_matrix(spec.joint_a, spec.joint_b, spec.offset_a, spec.offset_b)
    F = len(spec)
    out = torch.empty(B, F, dtype=torch.float32)
    for s in range(0, B, chunk):
        e = min(B, s + chunk)
        X = probe_points(R[s:e].float(), p[s:e].float(), anchors, A)
        if isinstance(depth_source, Tensor):
            u, v, inside = project_probes(X, intr, H, W)
            d = read_image(depth_source[s:e], u, v, inside)
        else:
            d = depth_source.select(torch.arange(s, e)).read_points(X, intr)
        # read_points leaves z in place (only clamped at 1e-6, where d is BACKGROUND anyway)
        out[s:e] = combine_probes(d, X[2], m, clip)
    return out


def stage_features(objective: Objective, spec: FeatureSpec, state: Tensor, bones: Tensor, depth: DepthSource,
                   camera: Any, chunk: int = 4096, mode: str = "depth_difference", clip: float = 0.5) -> Tensor:
    """(N, F) float32 features of a stage for every frame, frames computed chunk by chunk.

    The features are indexed by the objective's frames of `state` (N, ...) with `bones`
    (N, n_bones); `depth` holds the N frames (full images or compact crops).
    """
    N = state.shape[0]
    out = torch.empty(N, len(spec), dtype=torch.float32)
    for s in range(0, N, chunk):
        e = min(N, s + chunk)
        R, p = objective.frames(state[s:e], bones[s:e])
        out[s:e] = compute_features(spec, R, p, source_select(depth, torch.arange(s, e)), camera, mode=mode,
                                    clip=clip)
    return out
