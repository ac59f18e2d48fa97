"""The body surface as a function of the skeleton pose and the subject's `bones`.

The renderer sees a person as a union of 21 convex primitives, each rigidly attached
to one skeleton joint frame: tapered capsules ("round cones": the convex hull of two
spheres) along the limbs and toes, and round cones squashed by a per-axis scale
(ellipsoidal cross-sections and caps) for pelvis, abdomen, chest, head and hands.
Every primitive's endpoints and radii are fixed linear functions of `bones` (the
twelve lengths then twelve radii of `skeleton.BONE_NAMES`), so a sampled body shape
changes the surface and the kinematics consistently. Each primitive carries a body
part label, `PART_NAMES[label]` (0 is the background). `BodySampler` draws seeded,
Hydra-configurable body shapes (height, limb proportions, girth) as `bones`.
"""

import math
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor, nn

from .definition import BONE_NAMES, DEFAULT_LENGTHS, DEFAULT_RADII, JOINT_NAMES, Skeleton

__all__ = [
    "PART_NAMES",
    "N_PARTS",
    "N_BONES",
    "BonesShapeError",
    "check_bones",
    "Primitives",
    "BodyModel",
    "BodySampler",
]

N_BONES: int = len(BONE_NAMES)

PART_NAMES: List[str] = [
    "background",
    "pelvis", "abdomen", "chest", "neck", "head",
    "lshoulder", "lupperarm", "lforearm", "lhand",
    "rshoulder", "rupperarm", "rforearm", "rhand",
    "lthigh", "lshin", "lfoot", "ltoes",
    "rthigh", "rshin", "rfoot", "rtoes",
]
"""Body part names indexed by label: `PART_NAMES[0]` is the background, labels 1..N_PARTS are parts."""

N_PARTS: int = len(PART_NAMES) - 1


class BonesShapeError(ValueError):
    """`bones` has the wrong shape or impossible values; the message says what was expected."""


def check_bones(bones: Tensor, batch: Optional[int] = None) -> Tensor:
    """Validate `bones` and return it as (1 or B, n_bones).

    Args:
        bones: (n_bones,) or (B, n_bones) metres, lengths then radii (`BONE_NAMES`).
        batch: the batch size B it must broadcast to, if known.

    Raises:
        BonesShapeError: wrong shape, or a non-finite or non-positive entry.
    """
    if not isinstance(bones, Tensor):
        bones = torch.as_tensor(bones)
    want = f"({N_BONES},) or (B, {N_BONES})" + (f" with B={batch}" if batch is not None else "")
    ok = bones.dim() in (1, 2) and bones.shape[-1] == N_BONES
    if ok and bones.dim() == 2 and batch is not None and bones.shape[0] not in (1, batch):
        ok = False
    if not ok:
        raise BonesShapeError(f"bones must have shape {want} (lengths then radii), got {list(bones.shape)}")
    b = bones.reshape(-1, N_BONES)
    if not bool(torch.isfinite(b).all()) or not bool((b > 0).all()):
        bad = int(((~torch.isfinite(b)) | (b <= 0)).any(0).nonzero()[0, 0])
        raise BonesShapeError(
            f"bones must be finite and > 0 metres; entry {bad} ({BONE_NAMES[bad]}) is {b[:, bad].tolist()}")
    return b


# --------------------------------------------------------------------------- geometry table
class _Lin:
    """A linear form in the bone parameters, for writing the primitive table legibly."""

    def __init__(self, terms: Optional[Dict[int, float]] = None) -> None:
        self.terms: Dict[int, float] = dict(terms or {})

    @staticmethod
    def of(name: str) -> "_Lin":
        return _Lin({BONE_NAMES.index(name): 1.0})

    def __add__(self, other: Union["_Lin", float]) -> "_Lin":
        if not isinstance(other, _Lin):
            if other != 0:
                raise ValueError("constant offsets are not allowed: every size scales with the body")
            return self
        t = dict(self.terms)
        for k, v in other.terms.items():
            t[k] = t.get(k, 0.0) + v
        return _Lin(t)

    __radd__ = __add__

    def __mul__(self, c: float) -> "_Lin":
        return _Lin({k: v * c for k, v in self.terms.items()})

    __rmul__ = __mul__

    def __neg__(self) -> "_Lin":
        return self * -1.0

    def __sub__(self, other: "_Lin") -> "_Lin":
        return self + (-other)

    def row(self) -> List[float]:
        r = [0.0] * N_BONES
        for k, v in self.terms.items():
            r[k] = v
        return r


_L = {n: _Lin.of(f"{n}_length") for n in
      ["pelvis", "lowerback", "upperback", "head", "clavicle", "humerus", "radius", "hand", "femur", "tibia",
       "foot", "toes"]}
_R = {n: _Lin.of(f"{n}_radius") for n in
      ["pelvis", "abdomen", "chest", "neck", "head", "upperarm", "forearm", "hand", "thigh", "shin", "foot",
       "toes"]}
_Z = _Lin()
_Point = Tuple[_Lin, _Lin, _Lin]


def _p(x: Union[_Lin, float] = 0.0, y: Union[_Lin, float] = 0.0, z: Union[_Lin, float] = 0.0) -> _Point:
    return tuple(_Z + c if not isinstance(c, _Lin) else c for c in (x, y, z))  # type: ignore[return-value]


def _mirror(pt: _Point) -> _Point:
    return (-pt[0], pt[1], pt[2])


# Ankle -> toe base direction of the skeleton (forward and down), normalised.
_FN = math.sqrt(0.35 ** 2 + 1.0)
_TOE = (0.35 / _FN, -1.0 / _FN)  # (y, z) per metre of foot length


def _table() -> List[Tuple[str, str, _Point, _Point, _Lin, _Lin, Tuple[float, float, float]]]:
    """(part, joint, a, b, ra, rb, scale) per primitive, in the joint frame at rest.

    Joint frames at q = 0 are aligned with the camera: y down, x towards the body's left,
    z towards its back. `a`, `b` are in metres in the joint frame; `ra`, `rb` are radii
    before the per-axis `scale` (x, y, z), which squashes the primitive about the joint.
    """
    L, R = _L, _R
    foot_floor = L["foot"] * _TOE[0] + R["toes"]  # sole below the ankle
    toe_base = _p(0.0, L["foot"] * _TOE[0], L["foot"] * _TOE[1])
    t: List[Tuple[str, str, _Point, _Point, _Lin, _Lin, Tuple[float, float, float]]] = [
        # Trunk: a wide horizontal capsule for the pelvis, squashed vertical round cones above.
        ("pelvis", "root", _p(R["pelvis"] * -0.25, L["lowerback"] * -0.1), _p(R["pelvis"] * 0.25, L["lowerback"] * -0.1),
         R["pelvis"] * 0.75, R["pelvis"] * 0.75, (1.0, 1.0, 0.85)),
        ("abdomen", "root", _p(0.0, L["lowerback"] * -0.3), _p(0.0, -L["lowerback"]),
         R["abdomen"], R["abdomen"] * 1.04, (1.0, 0.8, 0.74)),
        ("chest", "upperback", _p(0.0, L["upperback"] * -0.1), _p(0.0, L["upperback"] * -0.72),
         R["abdomen"] * 1.04, R["chest"], (1.0, 0.65, 0.68)),
        ("neck", "head", _p(0.0, L["head"] * 0.05), _p(0.0, L["head"] * -0.45), R["neck"], R["neck"] * 0.95,
         (1.0, 1.0, 1.0)),
        ("head", "head", _p(0.0, R["head"] - L["head"], R["head"] * -0.1),
         _p(0.0, R["head"] * 1.45 - L["head"], R["head"] * -0.3), R["head"], R["head"] * 0.78, (0.82, 1.0, 1.04)),
    ]
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        arm: List[Tuple[str, str, _Point, _Point, _Lin, _Lin, Tuple[float, float, float]]] = [
            ("shoulder", "clavicle", _p(L["clavicle"] * 0.1, L["clavicle"] * 0.12), _p(L["clavicle"], L["clavicle"] * 0.15),
             R["upperarm"] * 0.95, R["upperarm"] * 1.15, (1.0, 1.0, 1.0)),
            ("upperarm", "humerus", _p(), _p(0.0, L["humerus"]), R["upperarm"], R["upperarm"] * 0.8, (1.0, 1.0, 1.0)),
            ("forearm", "radius", _p(), _p(0.0, L["radius"]), R["forearm"], R["forearm"] * 0.72, (1.0, 1.0, 1.0)),
            # Palms face the body at rest: the hand is thin along x.
            ("hand", "hand", _p(0.0, L["hand"] * 0.15), _p(0.0, L["hand"] - R["hand"]), R["hand"] * 1.2, R["hand"],
             (0.55, 1.0, 1.0)),
        ]
        leg: List[Tuple[str, str, _Point, _Point, _Lin, _Lin, Tuple[float, float, float]]] = [
            ("thigh", "femur", _p(), _p(0.0, L["femur"]), R["thigh"], R["thigh"] * 0.68, (1.0, 1.0, 1.0)),
            ("shin", "tibia", _p(), _p(0.0, L["tibia"]), R["shin"], R["shin"] * 0.62, (1.0, 1.0, 1.0)),
            # Heel sphere behind the ankle and a toe-base sphere, both resting on the sole.
            ("foot", "foot", _p(0.0, foot_floor - R["foot"], L["foot"] * 0.2),
             _p(0.0, toe_base[1] - R["toes"] * 0.2, toe_base[2]), R["foot"], R["toes"] * 1.2, (1.1, 1.0, 1.0)),
            ("toes", "toes", _p(), _p(0.0, 0.0, R["toes"] * 0.85 - L["toes"]), R["toes"], R["toes"] * 0.85,
             (1.2, 1.0, 1.0)),
        ]
        for part, jn, a, b, ra, rb, sc in arm + leg:
            if sgn < 0:
                a, b = _mirror(a), _mirror(b)
            t.append((side + part, side + jn, a, b, ra, rb, sc))
    return t


class Primitives(NamedTuple):
    """World-space primitives of a batch of bodies (K primitives each).

    A world point X lies in primitive k when its scaled local coordinates
    `x = M[k] (X - origin[k])` are within distance `ra/rb` of the round cone between
    `a[k]` and `b[k]` (radius interpolated linearly along the axis, convex hull of the
    two end spheres).

    Fields:
        M: (B, K, 3, 3) world -> scaled local (`diag(1/scale) @ R_joint^T`).
        origin: (B, K, 3) joint position, metres.
        a, b: (B, K, 3) axis end points in scaled local coordinates.
        ra, rb: (B, K) end radii in scaled local units.
        centre_a, centre_b: (B, K, 3) the end points in world coordinates, metres.
        bound_a, bound_b: (B, K) world radii of spheres around `centre_a/b` that contain the
            squashed end caps; the primitive lies in the convex hull of the two spheres.
        part: (K,) long part label per primitive (1..N_PARTS).
    """

    M: Tensor
    origin: Tensor
    a: Tensor
    b: Tensor
    ra: Tensor
    rb: Tensor
    centre_a: Tensor
    centre_b: Tensor
    bound_a: Tensor
    bound_b: Tensor
    part: Tensor


class BodyModel(nn.Module):
    """Body surface primitives attached to a skeleton.

    Args:
        skeleton: the kinematic skeleton; `Skeleton.default()` if None.
    """

    def __init__(self, skeleton: Optional[Skeleton] = None) -> None:
        super().__init__()
        self.skeleton = skeleton if skeleton is not None else Skeleton.default()
        table = _table()
        self.primitive_names: List[str] = [t[0] for t in table]
        joint = [JOINT_NAMES.index(t[1]) for t in table]
        part = [PART_NAMES.index(t[0]) for t in table]
        a_w = [[c.row() for c in t[2]] for t in table]
        b_w = [[c.row() for c in t[3]] for t in table]
        ra_w = [t[4].row() for t in table]
        rb_w = [t[5].row() for t in table]
        scale = [list(t[6]) for t in table]
        self.register_buffer("joint", torch.tensor(joint, dtype=torch.long), persistent=False)
        self.register_buffer("part", torch.tensor(part, dtype=torch.long), persistent=False)
        # (K, 3, n_bones) and (K, n_bones): end points and radii are linear in bones.
        self.register_buffer("a_w", torch.tensor(a_w, dtype=torch.float64), persistent=False)
        self.register_buffer("b_w", torch.tensor(b_w, dtype=torch.float64), persistent=False)
        self.register_buffer("ra_w", torch.tensor(ra_w, dtype=torch.float64), persistent=False)
        self.register_buffer("rb_w", torch.tensor(rb_w, dtype=torch.float64), persistent=False)
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float64), persistent=False)

    @property
    def n_primitives(self) -> int:
        return int(self.joint.shape[0])

    def local_geometry(self, bones: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """End points (metres, joint frame) and radii (before scaling) per primitive.

        Args:
            bones: (B, n_bones).

        Returns:
            a, b: (B, K, 3) metres in the joint frame. ra, rb: (B, K).
        """
        bb = bones.to(self.a_w.dtype)
        a = torch.einsum("kcn,bn->bkc", self.a_w, bb)
        b = torch.einsum("kcn,bn->bkc", self.b_w, bb)
        return a, b, bb @ self.ra_w.t(), bb @ self.rb_w.t()

    def primitives(self, q: Tensor, bones: Tensor) -> Primitives:
        """World-space primitives for poses `q` and body shapes `bones`, in float64.

        Args:
            q: (B, 38) joint coordinates.
            bones: (n_bones,) or (B, n_bones) metres.

        Returns:
            `Primitives` with batch B.

        Raises:
            BonesShapeError: bad `bones`. ValueError: bad `q`.
        """
        if q.dim() != 2 or q.shape[1] != len(self.skeleton.dof_names):
            raise ValueError(f"q must have shape (B, {len(self.skeleton.dof_names)}), got {list(q.shape)}")
        B = q.shape[0]
        bb = check_bones(bones, B).to(torch.float64)
        Rj, pj = self.skeleton.frames(q.to(torch.float64), bb)
        bb = bb.expand(B, N_BONES)
        a, b, ra, rb = self.local_geometry(bb)
        Rk = Rj[:, self.joint]  # (B, K, 3, 3)
        pk = pj[:, self.joint]  # (B, K, 3)
        inv_s = 1.0 / self.scale  # (K, 3)
        M = inv_s.unsqueeze(-1) * Rk.transpose(-1, -2)  # rows of R^T scaled: diag(1/s) R^T
        ca = pk + (Rk @ a.unsqueeze(-1)).squeeze(-1)
        cb = pk + (Rk @ b.unsqueeze(-1)).squeeze(-1)
        smax = self.scale.max(-1).values  # (K,)
        return Primitives(M=M, origin=pk, a=a * inv_s, b=b * inv_s, ra=ra, rb=rb, centre_a=ca, centre_b=cb,
                          bound_a=ra * smax, bound_b=rb * smax, part=self.part)

    def height(self, bones: Tensor) -> Tensor:
        """Standing height at q = 0 (head top to sole), metres: (B,) float64 for bones (B, n_bones)."""
        bb = check_bones(bones).to(torch.float64)
        q = torch.zeros(bb.shape[0], len(self.skeleton.dof_names), dtype=torch.float64)
        return self.vertical_extent(q, bb)

    def vertical_extent(self, q: Tensor, bones: Tensor) -> Tensor:
        """Exact extent of the body surface along the camera y axis: (B,) metres."""
        P = self.primitives(q, bones)
        e = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        # Extent of {origin + R S u : |u| <= r} along e is c.e +- r |S R^T e|.
        s = self.scale.unsqueeze(0)  # (1, K, 3)
        Rt_e = (P.M * s.unsqueeze(-1)) @ e  # S^-1 R^T e scaled back by S: R^T e, (B, K, 3)
        half = (s * Rt_e).norm(dim=-1)  # |S R^T e|
        lo = torch.minimum(P.centre_a[..., 1] - P.ra * half, P.centre_b[..., 1] - P.rb * half)
        hi = torch.maximum(P.centre_a[..., 1] + P.ra * half, P.centre_b[..., 1] + P.rb * half)
        return hi.max(-1).values - lo.min(-1).values


def _range(name: str, value: Sequence[float]) -> Tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"BodySampler {name} must be a pair (min, max), got {value!r}") from None
    return lo, hi


class BodySampler:
    """Seeded random body shapes as `bones`.

    Each body: every length is scaled by an independent factor in `1 +- limb_scale`
    (proportions), the radii by one body-wide factor in `1 +- girth_scale` times an
    independent per-radius factor in `1 +- girth_part_scale`; then everything is scaled
    uniformly so that the standing height (head top to sole at q = 0) is uniform in
    `height`. All draws are uniform.

    Args:
        height: (min, max) standing height in metres.
        limb_scale: relative spread of each length.
        girth_scale: relative spread of the body-wide girth.
        girth_part_scale: relative spread of each radius on top of the girth.
        seed: seed of the sampler's own generator (used when `sample` gets none).
    """

    def __init__(self, height: Sequence[float] = (1.50, 1.95), limb_scale: float = 0.05,
                 girth_scale: float = 0.20, girth_part_scale: float = 0.05, seed: int = 0) -> None:
        lo, hi = _range("height", height)
        if not (0.5 <= lo <= hi <= 2.5):
            raise ValueError(f"BodySampler height must satisfy 0.5 <= min <= max <= 2.5 metres, got {height!r}")
        for name, v, top in (("limb_scale", limb_scale, 0.5), ("girth_scale", girth_scale, 0.9),
                             ("girth_part_scale", girth_part_scale, 0.5)):
            if not (isinstance(v, (int, float)) and 0.0 <= float(v) < top):
                raise ValueError(f"BodySampler {name} must be in [0, {top}), got {v!r}")
        self.height = (lo, hi)
        self.limb_scale = float(limb_scale)
        self.girth_scale = float(girth_scale)
        self.girth_part_scale = float(girth_part_scale)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        self._body = BodyModel()
        self._default = torch.tensor(DEFAULT_LENGTHS + DEFAULT_RADII, dtype=torch.float64)

    def __repr__(self) -> str:
        return (f"BodySampler(height={self.height}, limb_scale={self.limb_scale}, girth_scale={self.girth_scale}, "
                f"girth_part_scale={self.girth_part_scale}, seed={self.seed})")

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> Tensor:
        """Draw `n` body shapes.

        Args:
            n: number of bodies (>= 0).
            generator: source of randomness; the sampler's own seeded generator if None.

        Returns:
            (n, n_bones) float32 metres, lengths then radii.
        """
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        g = generator if generator is not None else self.generator
        nl = len(DEFAULT_LENGTHS)
        u = torch.rand(n, nl + nl + 2, generator=g, dtype=torch.float64) * 2.0 - 1.0
        lengths = self._default[:nl] * (1.0 + self.limb_scale * u[:, :nl])
        girth = 1.0 + self.girth_scale * u[:, 2 * nl:2 * nl + 1]
        radii = self._default[nl:] * girth * (1.0 + self.girth_part_scale * u[:, nl:2 * nl])
        bones = torch.cat([lengths, radii], 1)
        if n == 0:
            return bones.float()
        target = self.height[0] + (self.height[1] - self.height[0]) * (u[:, -1] + 1.0) * 0.5
        bones = bones * (target / self._body.height(bones)).unsqueeze(1)
        return bones.float()
