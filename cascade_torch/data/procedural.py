"""Procedural human motion: seeded pose clips that need no mocap files.

`ProceduralSource(n_clips, frames_per_clip, seed)` yields clips `q (T, 38)` at
30 fps on our skeleton, so `+data=procedural`, the README's main job and the
tests run on a bare machine. Each clip is a base locomotion mode (standing,
walking or running: hip, knee and ankle cycles with the arms swinging in
opposite phase to the legs, pelvis rotation and counter-rotating thorax) with
a schedule of overlapping actions on top (reaching, waving, boxing, kicking,
crouching and squatting, bending, turning, jumping, raising the arms, looking
around, shifting weight), plus smooth, correlated random perturbations of every
joint. Coordination rules keep it human-like: the supporting feet stay flat on
the floor (ankle angles cancel the leg's pitch and roll), the gaze is partly
kept level, arms hang under gravity when the torso bends. Angles are clamped
to `Skeleton.limits`, and the root height is set so that the lowest point of
the feet's surface (`body_bounds`, exact for `body.py`'s primitives) touches
the floor `floor_y` (or is lifted
above it during jumps and the flight phase of running). The root's horizontal
position is 0; heading starts at 0 (facing the camera) and changes with turns.

Sign conventions used below (checked by forward kinematics, see the tests):
hip flexion (leg forward) is negative `femur_rx`, knee flexion positive
`tibia_rx`, ankle plantar flexion (toes down) positive `foot_rx`; elbow flexion
negative `radius_rx`; shoulder flexion (arm forward) negative `humerus_rx`,
left abduction negative `lhumerus_rz` (right: positive); torso forward bend
positive `upperback_rx`, root pitch forward positive `root_rx`; rotations about
y and z change sign between the left and right side.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, Iterator, List, Optional, Tuple

import torch
from torch import Tensor

from ..skeleton.body import PART_NAMES, BodyModel
from ..skeleton.definition import Skeleton
from .clips import Clip, ClipSource

__all__ = ["FPS", "FOOT_PARTS", "ProceduralSource", "body_bounds", "generate_clip"]

FPS: float = 30.0

# Body parts that stand on the floor.
FOOT_PARTS: Tuple[str, ...] = ("lfoot", "ltoes", "rfoot", "rtoes")


def body_bounds(body: BodyModel, q: Tensor, bones: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Exact axis-aligned bounds of the body surface and the lowest point of the feet.

    Args:
        body: the surface model the renderer uses.
        q: (B, 38) poses.
        bones: (n_bones,) or (B, n_bones) metres.

    Returns:
        lo, hi: (B, 3) float64 camera-frame bounds of the whole surface, metres.
        foot_low: (B,) float64 largest y (lowest point, +y is down) of the foot and toe parts.
    """
    P = body.primitives(q, bones)
    s = body.scale.unsqueeze(0)  # (1, K, 3)
    Rt = P.M * s.unsqueeze(-1)  # R^T, (B, K, 3, 3)
    # Extent of {c + R S u : |u| <= r} along axis e is c.e +- r |S R^T e|.
    half = (s.unsqueeze(-1) * Rt).norm(dim=-2)  # (B, K, 3)
    lo_k = torch.minimum(P.centre_a - P.ra.unsqueeze(-1) * half, P.centre_b - P.rb.unsqueeze(-1) * half)
    hi_k = torch.maximum(P.centre_a + P.ra.unsqueeze(-1) * half, P.centre_b + P.rb.unsqueeze(-1) * half)
    feet = torch.tensor([PART_NAMES.index(n) for n in FOOT_PARTS])
    is_foot = (P.part.unsqueeze(-1) == feet).any(-1)
    return lo_k.amin(1), hi_k.amax(1), hi_k[:, is_foot, 1].amax(1)


# ------------------------------------------------------------------ time helpers


def _smoothstep(x: Tensor) -> Tensor:
    x = x.clamp(0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _envelope(t: Tensor, t0: float, rise: float, hold: float, fall: float) -> Tensor:
    """0 before t0, smooth rise to 1, hold, smooth fall back to 0: (T,)."""
    up = _smoothstep((t - t0) / max(rise, 1e-6))
    down = 1.0 - _smoothstep((t - t0 - rise - hold) / max(fall, 1e-6))
    return up * down


def _keys(s: Tensor, knots: List[float], values: List[float]) -> Tensor:
    """Piecewise smoothstep interpolation through (knot, value) pairs (zero speed at knots).

    Args:
        s: (T,) time in the knots' units; held constant outside the knots.
    """
    out = torch.full_like(s, values[0])
    for i in range(len(knots) - 1):
        w = _smoothstep((s - knots[i]) / max(knots[i + 1] - knots[i], 1e-6))
        seg = (s >= knots[i]) if i > 0 else torch.ones_like(s, dtype=torch.bool)
        out = torch.where(seg, values[i] + w * (values[i + 1] - values[i]), out)
    return out


class _Rand:
    """Uniform draws and choices from one torch.Generator (float64, CPU)."""

    def __init__(self, g: torch.Generator) -> None:
        self.g = g

    def u(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * float(torch.rand((), generator=self.g, dtype=torch.float64))

    def choice(self, weights: Dict[str, float]) -> str:
        names = list(weights)
        w = torch.tensor([weights[n] for n in names], dtype=torch.float64)
        return names[int(torch.multinomial(w, 1, generator=self.g))]

    def side(self) -> str:
        return "l" if self.u(0, 1) < 0.5 else "r"

    def smooth(self, t: Tensor, n: int, f_lo: float, f_hi: float, k: int = 3) -> Tensor:
        """(T, n) sums of k random sinusoids (frequencies in [f_lo, f_hi] Hz), unit variance."""
        f = f_lo + (f_hi - f_lo) * torch.rand(k, n, generator=self.g, dtype=torch.float64)
        ph = 2 * math.pi * torch.rand(k, n, generator=self.g, dtype=torch.float64)
        a = 0.5 + torch.rand(k, n, generator=self.g, dtype=torch.float64)
        x = (a[None] * torch.sin(2 * math.pi * f[None] * t[:, None, None] + ph[None])).sum(1)
        return x / torch.sqrt((a * a).sum(0) / 2.0)[None]


# ------------------------------------------------------------------ composition


class _Composer:
    """Accumulates one clip in degrees: a base pose, owned targets, additive deltas, lift.

    `own(side, name, value, env)` blends the DOF towards an absolute target with
    weight `env` (actions that replace what the base does, e.g. an arm raised
    while walking); `add(...)` adds `env * value`. Names without side prefix
    ("humerus_rz") are mirrored for side "r": rotations about y and z change sign.
    """

    def __init__(self, t: Tensor, dof_names: List[str]) -> None:
        T = t.shape[0]
        self.t = t
        self.T = T
        self.names = dof_names
        self.index = {n: i for i, n in enumerate(dof_names)}
        z = lambda: torch.zeros(T, len(dof_names), dtype=torch.float64)  # noqa: E731
        self.base, self.target, self.weight, self.delta = z(), z(), z(), z()
        self.lift = torch.zeros(T, dtype=torch.float64)
        # Per side: 1 keeps the foot flat on the floor; kicks lower it.
        self.flat = {"l": torch.ones(T, dtype=torch.float64), "r": torch.ones(T, dtype=torch.float64)}
        # Gain of the gait on the legs (leg actions fade it out; arm actions own the arm DOFs instead).
        self.leg_gain = torch.ones(T, dtype=torch.float64)

    def _dof(self, side: str, name: str) -> Tuple[int, float]:
        if side == "":
            return self.index[name], 1.0
        full = side + name
        sign = -1.0 if side == "r" and (name.endswith("_ry") or name.endswith("_rz")) else 1.0
        return self.index[full], sign

    def set_base(self, side: str, name: str, value) -> None:
        i, s = self._dof(side, name)
        self.base[:, i] += s * value

    def own(self, side: str, name: str, value, env: Tensor) -> None:
        i, s = self._dof(side, name)
        self.target[:, i] += env * s * value
        self.weight[:, i] += env

    def add(self, side: str, name: str, value, env) -> None:
        i, s = self._dof(side, name)
        self.delta[:, i] += env * s * value

    def compose(self) -> Tensor:
        w = self.weight
        owned = self.target / w.clamp(min=1.0)
        return self.base * (1.0 - w).clamp(min=0.0) + owned + self.delta


# ------------------------------------------------------------------ the motions

_GAIT = {
    # stride frequency (Hz), hip flexion offset/amplitude, knee stance/swing, ankle, arm swing,
    # elbow offset/amplitude, pelvis yaw, torso lean, flight height (m)
    "walk": dict(f=(0.75, 1.0), hip_off=4.0, hip_amp=(14.0, 22.0), knee0=5.0, knee_sw=(45.0, 60.0),
                 ankle=(8.0, 14.0), arm_amp=(10.0, 25.0), elb_off=(8.0, 25.0), elb_amp=(8.0, 20.0),
                 pelvis=(3.0, 7.0), lean=(0.0, 5.0), flight=(0.0, 0.0)),
    "run": dict(f=(1.25, 1.5), hip_off=15.0, hip_amp=(25.0, 35.0), knee0=18.0, knee_sw=(70.0, 95.0),
                ankle=(12.0, 20.0), arm_amp=(25.0, 45.0), elb_off=(70.0, 95.0), elb_amp=(10.0, 25.0),
                pelvis=(5.0, 10.0), lean=(5.0, 12.0), flight=(0.02, 0.07)),
}


def _gait(c: _Composer, r: _Rand, mode: str, amp: Tensor) -> None:
    """Walk or run cycle into the base pose; `amp` (T,) scales it (0 = standing)."""
    p = _GAIT[mode]
    f = r.u(*p["f"])
    # A slowly varying cadence: integrate the frequency instead of scaling time.
    fr = f * (1.0 + 0.06 * r.smooth(c.t, 1, 0.05, 0.2)[:, 0])
    phi = 2 * math.pi * torch.cumsum(fr, 0) / FPS + r.u(0, 2 * math.pi)
    hip_amp, knee_sw, ankle = r.u(*p["hip_amp"]), r.u(*p["knee_sw"]), r.u(*p["ankle"])
    arm_amp, elb_off, elb_amp = r.u(*p["arm_amp"]), r.u(*p["elb_off"]), r.u(*p["elb_amp"])
    leg = amp * c.leg_gain
    for side, ph in (("l", phi), ("r", phi + math.pi)):
        # Hip flexion peaks at heel strike; the knee flexes most early in swing
        # (a quarter cycle before the hip's peak), the toes point down at toe-off.
        c.set_base(side, "femur_rx", -leg * (p["hip_off"] + hip_amp * torch.sin(ph)))
        c.set_base(side, "tibia_rx", leg * (p["knee0"] + knee_sw * ((1 + torch.cos(ph + math.pi / 4)) / 2) ** 3))
        c.set_base(side, "foot_rx", -leg * ankle * torch.sin(ph))
        c.set_base(side, "femur_rz", -leg * 2.0 * torch.clamp(torch.cos(ph), min=0.0))
        # Arms swing against the leg of the same side.
        arm = amp
        c.set_base(side, "humerus_rx", -arm * (3.0 + arm_amp * torch.sin(ph + math.pi)))
        c.set_base(side, "radius_rx", -arm * (elb_off + elb_amp * (1 + torch.sin(ph + math.pi)) / 2))
    pelvis = r.u(*p["pelvis"])
    # The pelvis turns with the forward leg (root_ry > 0 brings the left hip forward), the chest back.
    c.set_base("", "root_ry", leg * pelvis * torch.sin(phi))
    c.set_base("", "upperback_ry", -leg * 1.4 * pelvis * torch.sin(phi))
    c.set_base("", "root_rz", leg * 2.5 * torch.sin(phi))
    lean = r.u(*p["lean"])
    c.set_base("", "upperback_rx", amp * lean)
    c.set_base("", "root_rx", amp * 0.5 * lean)
    fl = r.u(*p["flight"])
    if fl > 0:
        # Airborne about a third of the cycle, between toe-off and the next heel strike.
        c.lift += leg * fl * (torch.clamp(torch.sin(2 * phi - 0.6) - 0.3, min=0.0) / 0.7) ** 2


def _reach(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    both = r.u(0, 1) < 0.25
    sides = ["l", "r"] if both else [r.side()]
    rise = r.u(0.4, 0.9)
    env = _envelope(c.t, t0, rise, max(dur - 2 * rise, 0.1), rise)
    low = r.u(0, 1) < 0.3
    for s in sides:
        rx = r.u(-60.0, -10.0) if low else r.u(-160.0, -40.0)
        rz = r.u(-70.0, 0.0)
        c.own(s, "humerus_rx", rx, env)
        c.own(s, "humerus_rz", rz, env)
        c.own(s, "humerus_ry", r.u(-30.0, 30.0), env)
        # The elbow straightens at the target and is bent on the way.
        bent = 1.0 - _smoothstep((c.t - t0) / rise)
        c.own(s, "radius_rx", r.u(-35.0, -3.0) - 40.0 * bent, env)
        c.add(s, "clavicle_ry", r.u(0.0, 15.0), env)
        c.add(s, "clavicle_rz", -r.u(0.0, 10.0) if rx < -90 else 0.0, env)
        if not both:
            c.add("", "upperback_ry", (1 if s == "l" else -1) * r.u(0.0, 20.0), env)
            c.add("", "upperback_rz", (1 if s == "l" else -1) * r.u(0.0, 10.0), env)
    if low:
        d = r.u(0.2, 0.7)
        _crouch_into(c, r, d, env)
        c.add("", "upperback_rx", r.u(15.0, 45.0), env)
    else:
        c.add("", "upperback_rx", r.u(-5.0, 15.0), env)
    return "reach_both" if both else f"reach_{sides[0]}" + ("_low" if low else "")


def _wave(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    s = r.side()
    rise = r.u(0.4, 0.7)
    env = _envelope(c.t, t0, rise, max(dur - 2 * rise, 0.2), rise)
    fw = r.u(1.5, 3.0)
    osc = torch.sin(2 * math.pi * fw * (c.t - t0))
    # Upper arm sideways (rz) and turned about x so that elbow flexion lifts the forearm;
    # the wave itself swings the forearm in the arm's plane by flexing the elbow.
    c.own(s, "humerus_rx", r.u(-100.0, -60.0), env)
    c.own(s, "humerus_rz", r.u(-110.0, -45.0), env)
    c.own(s, "humerus_ry", r.u(-10.0, 10.0), env)
    c.own(s, "radius_rx", r.u(-100.0, -70.0) + r.u(15.0, 30.0) * osc, env)
    c.add(s, "clavicle_rz", -r.u(0.0, 12.0), env)
    c.add("", "upperback_rz", (-1 if s == "l" else 1) * r.u(0.0, 6.0), env)
    c.add("", "head_ry", (1 if s == "l" else -1) * r.u(0.0, 20.0), env)
    return f"wave_{s}"


def _box(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    rise = 0.35
    env = _envelope(c.t, t0, rise, max(dur - 2 * rise, 0.3), rise)
    guard = {"humerus_rx": r.u(-75.0, -50.0), "humerus_ry": r.u(10.0, 30.0), "humerus_rz": r.u(-25.0, -5.0),
             "radius_rx": r.u(-135.0, -110.0)}
    punches: Dict[str, Tensor] = {"l": torch.zeros_like(c.t), "r": torch.zeros_like(c.t)}
    tp = t0 + rise
    side = r.side()
    while tp < t0 + dur - rise - 0.3:
        length = r.u(0.25, 0.45)
        hit = _keys(c.t, [tp, tp + 0.4 * length, tp + length], [0.0, 1.0, 0.0])
        punches[side] = torch.maximum(punches[side], hit)
        tp += length + r.u(0.05, 0.4)
        side = "r" if side == "l" else "l"
    for s in ("l", "r"):
        p = punches[s]
        c.own(s, "humerus_rx", guard["humerus_rx"] * (1 - p) + r.u(-95.0, -80.0) * p, env)
        c.own(s, "humerus_ry", guard["humerus_ry"] * (1 - p), env)
        c.own(s, "humerus_rz", guard["humerus_rz"] * (1 - p) + r.u(-5.0, 10.0) * p, env)
        c.own(s, "radius_rx", guard["radius_rx"] * (1 - p) + r.u(-15.0, -3.0) * p, env)
        c.add("", "upperback_ry", (-1 if s == "l" else 1) * 18.0 * p, env)
        c.add(s, "clavicle_ry", 12.0 * p, env)
    c.add("", "upperback_rx", r.u(5.0, 15.0), env)
    c.add("", "head_rx", r.u(-10.0, 5.0), env)
    for s in ("l", "r"):
        c.add(s, "tibia_rx", r.u(5.0, 20.0), env)
        c.add(s, "femur_rx", -r.u(5.0, 15.0), env)
    return "box"


def _kick(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    s = r.side()
    o = "r" if s == "l" else "l"
    side_kick = r.u(0, 1) < 0.3
    env = _envelope(c.t, t0 - 0.2, 0.3, max(dur - 0.2, 0.2), 0.4)
    sl = (c.t - t0) / dur
    c.leg_gain = c.leg_gain * (1.0 - env)
    c.flat[s] = c.flat[s] * (1.0 - _keys(sl, [-0.1, 0.1, 0.9, 1.05], [0.0, 1.0, 1.0, 0.0]))
    if side_kick:
        c.add(s, "femur_rz", _keys(sl, [0.0, 0.35, 0.55, 1.0], [0.0, -r.u(35.0, 58.0), -r.u(35.0, 58.0), 0.0]), 1.0)
        c.add(s, "femur_rx", _keys(sl, [0.0, 0.3, 0.6, 1.0], [0.0, -30.0, -20.0, 0.0]), 1.0)
        c.add(s, "tibia_rx", _keys(sl, [0.0, 0.25, 0.45, 0.6, 1.0], [0.0, 90.0, 10.0, 60.0, 0.0]), 1.0)
        c.add("", "upperback_rz", (-1 if s == "l" else 1) * _keys(sl, [0.0, 0.4, 1.0], [0.0, r.u(10.0, 30.0), 0.0]), 1.0)
        c.add("", "root_rz", (-1 if s == "l" else 1) * _keys(sl, [0.0, 0.4, 1.0], [0.0, r.u(5.0, 15.0), 0.0]), 1.0)
    else:
        peak = r.u(55.0, 100.0)
        c.add(s, "femur_rx", _keys(sl, [0.0, 0.3, 0.5, 0.7, 1.0], [0.0, -0.7 * peak, -peak, -0.6 * peak, 0.0]), 1.0)
        c.add(s, "tibia_rx", _keys(sl, [0.0, 0.3, 0.5, 0.7, 1.0], [0.0, r.u(80.0, 110.0), r.u(0.0, 15.0), 80.0, 0.0]), 1.0)
        c.add("", "upperback_rx", _keys(sl, [0.0, 0.5, 1.0], [0.0, -r.u(0.0, 20.0), 0.0]), 1.0)
    c.add(s, "foot_rx", _keys(sl, [0.0, 0.4, 0.6, 1.0], [0.0, r.u(10.0, 45.0), r.u(10.0, 45.0), 0.0]), 1.0)
    # Supporting leg soft, arms out for balance.
    c.add(o, "tibia_rx", r.u(5.0, 20.0), env)
    c.add(o, "femur_rx", -r.u(3.0, 12.0), env)
    for a in ("l", "r"):
        c.own(a, "humerus_rz", -r.u(15.0, 50.0), env)
        c.own(a, "humerus_rx", -r.u(0.0, 40.0), env)
        c.own(a, "radius_rx", -r.u(10.0, 60.0), env)
    return f"kick_{s}" + ("_side" if side_kick else "")


def _crouch_into(c: _Composer, r: _Rand, d: float, env: Tensor) -> None:
    """Add a squat of depth d (0..1) with weight env; feet stay flat through the flat-foot rule."""
    knee = 135.0 * d
    root = 20.0 * d
    knees_out = r.u(0.0, 15.0) * d
    for s in ("l", "r"):
        # Hip flexion chosen so that the shank leans forward like a real squat
        # (global shank pitch = root + hip + knee, about 30 deg at full depth).
        c.add(s, "tibia_rx", knee, env)
        c.add(s, "femur_rx", -(root + knee - 32.0 * d), env)
        c.add(s, "femur_rz", -knees_out, env)
        c.add(s, "femur_ry", -knees_out, env)
    c.add("", "root_rx", root, env)
    c.add("", "upperback_rx", r.u(5.0, 30.0) * d, env)


def _crouch(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    d = r.u(0.3, 1.0)
    rise = r.u(0.6, 1.2)
    env = _envelope(c.t, t0, rise, max(dur - 2 * rise, 0.2), rise)
    c.leg_gain = c.leg_gain * (1.0 - env)
    _crouch_into(c, r, d, env)
    if r.u(0, 1) < 0.6:
        # Arms forward for balance.
        for s in ("l", "r"):
            c.own(s, "humerus_rx", -r.u(40.0, 90.0) * d, env)
            c.own(s, "humerus_rz", -r.u(0.0, 20.0), env)
            c.own(s, "radius_rx", -r.u(5.0, 40.0), env)
    return f"crouch_{d:.2f}"


def _bend(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    kind = r.choice({"forward": 0.6, "side": 0.25, "back": 0.15})
    rise = r.u(0.7, 1.3)
    env = _envelope(c.t, t0, rise, max(dur - 2 * rise, 0.2), rise)
    c.leg_gain = c.leg_gain * (1.0 - 0.8 * env)
    if kind == "forward":
        # Pelvis pitches over straight legs (the thighs cancel the root pitch), the spine bends more.
        pelvis, spine = r.u(10.0, 55.0), r.u(20.0, 75.0)
        c.add("", "root_rx", pelvis, env)
        for s in ("l", "r"):
            c.add(s, "femur_rx", -pelvis, env)
            c.add(s, "tibia_rx", r.u(0.0, 20.0), env)
        c.add("", "upperback_rx", spine, env)
        hang = r.u(0.4, 1.0)
        for s in ("l", "r"):
            # Arms hang (the arm's pitch cancels the torso's), partly.
            c.own(s, "humerus_rx", -(pelvis + spine) * hang, env)
            c.own(s, "radius_rx", -r.u(0.0, 30.0), env)
            c.own(s, "humerus_rz", -r.u(0.0, 15.0), env)
        c.add("", "head_rx", -r.u(0.0, 25.0), env)
    elif kind == "side":
        sgn = 1.0 if r.u(0, 1) < 0.5 else -1.0
        c.add("", "upperback_rz", sgn * r.u(15.0, 38.0), env)
        tilt = sgn * r.u(0.0, 8.0)
        c.add("", "root_rz", tilt, env)
        for s in ("l", "r"):
            c.add(s, "femur_rz", -tilt if s == "l" else tilt, env)
        if r.u(0, 1) < 0.5:
            # The arm on the far side goes over the head.
            far = "r" if sgn > 0 else "l"
            c.own(far, "humerus_rz", -r.u(120.0, 170.0), env)
            c.own(far, "radius_rx", -r.u(0.0, 30.0), env)
    else:
        c.add("", "upperback_rx", -r.u(10.0, 28.0), env)
        c.add("", "head_rx", -r.u(0.0, 30.0), env)
        for s in ("l", "r"):
            c.add(s, "tibia_rx", r.u(0.0, 15.0), env)
    return f"bend_{kind}"


def _turn(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    delta = (1 if r.u(0, 1) < 0.5 else -1) * r.u(45.0, 180.0)
    x = (c.t - t0) / dur
    c.add("", "root_ry", delta * _smoothstep(x), 1.0)
    # Head leads, the chest follows, the pelvis last.
    lead = 4.0 * x.clamp(0, 1) * (1.0 - x.clamp(0, 1))
    c.add("", "head_ry", 0.25 * delta * lead, 1.0)
    c.add("", "upperback_ry", 0.15 * delta * lead, 1.0)
    # Small steps while turning on the spot.
    c.leg_gain = torch.maximum(c.leg_gain, 0.5 * lead)
    return f"turn_{delta:+.0f}"


def _jump(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    h = r.u(0.08, 0.35)
    tf = math.sqrt(8.0 * h / 9.81)  # time in the air for a ballistic jump of height h
    prep, push = r.u(0.35, 0.6), 0.15
    land = r.u(0.3, 0.5)
    k = [t0, t0 + prep, t0 + prep + push, t0 + prep + push + tf, t0 + prep + push + tf + 0.12,
         t0 + prep + push + tf + 0.12 + land]
    d = _keys(c.t, k, [0.0, r.u(0.35, 0.6), 0.0, 0.05, r.u(0.25, 0.45), 0.0])
    env = _envelope(c.t, t0 - 0.2, 0.2, k[-1] - t0, 0.3)
    c.leg_gain = c.leg_gain * (1.0 - env)
    _crouch_into(c, r, 1.0, d)
    airborne = ((c.t - k[2]) / tf).clamp(0, 1)
    c.lift += torch.where((c.t > k[2]) & (c.t < k[3]), 4.0 * h * airborne * (1.0 - airborne), torch.zeros_like(c.t))
    # Toes point down at take-off and in the air.
    for s in ("l", "r"):
        c.add(s, "foot_rx", 25.0 * _keys(c.t, [k[1], k[2], k[3], k[4]], [0.0, 1.0, 0.6, 0.0]), 1.0)
        c.flat[s] = c.flat[s] * (1.0 - _keys(c.t, [k[1], k[2], k[3], k[4]], [0.0, 1.0, 1.0, 0.0]))
        arm = _keys(c.t, [t0, k[1], k[2], k[3], k[5]], [0.0, 40.0, -r.u(80.0, 150.0), -60.0, 0.0])
        c.own(s, "humerus_rx", arm, env)
        c.own(s, "radius_rx", -r.u(10.0, 40.0), env)
        c.own(s, "humerus_rz", -r.u(5.0, 20.0), env)
    return f"jump_{h:.2f}"


def _arms(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    kind = r.choice({"t_pose": 0.25, "overhead": 0.25, "jacks": 0.3, "hips": 0.2})
    rise = r.u(0.4, 0.8)
    env = _envelope(c.t, t0, rise, max(dur - 2 * rise, 0.2), rise)
    if kind == "t_pose":
        for s in ("l", "r"):
            c.own(s, "humerus_rz", -r.u(75.0, 100.0), env)
            c.own(s, "humerus_rx", r.u(-20.0, 10.0), env)
            c.own(s, "radius_rx", -r.u(0.0, 20.0), env)
    elif kind == "overhead":
        for s in ("l", "r"):
            c.own(s, "humerus_rz", -r.u(140.0, 175.0), env)
            c.own(s, "humerus_rx", r.u(-25.0, 5.0), env)
            c.own(s, "radius_rx", -r.u(0.0, 50.0), env)
            c.add(s, "clavicle_rz", -r.u(5.0, 20.0), env)
    elif kind == "jacks":
        fj = r.u(0.7, 1.3)
        ph = 0.5 - 0.5 * torch.cos(2 * math.pi * fj * (c.t - t0))
        c.leg_gain = c.leg_gain * (1.0 - env)
        for s in ("l", "r"):
            c.own(s, "humerus_rz", -(10.0 + r.u(120.0, 160.0) * ph), env)
            c.own(s, "humerus_rx", -r.u(0.0, 15.0) + 0.0 * ph, env)
            c.own(s, "radius_rx", -r.u(0.0, 25.0), env)
            c.add(s, "femur_rz", -r.u(10.0, 25.0) * ph, env)
        c.lift += env * r.u(0.02, 0.08) * torch.sin(2 * math.pi * fj * (c.t - t0)).abs()
    else:
        # Hands on the hips: elbows out and bent.
        for s in ("l", "r"):
            c.own(s, "humerus_rz", -r.u(35.0, 55.0), env)
            c.own(s, "humerus_rx", r.u(0.0, 20.0), env)
            c.own(s, "humerus_ry", r.u(-40.0, -15.0), env)
            c.own(s, "radius_rx", -r.u(80.0, 110.0), env)
    return f"arms_{kind}"


def _look(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    env = _envelope(c.t, t0, dur * 0.3, dur * 0.4, dur * 0.3)
    c.add("", "head_ry", r.u(-70.0, 70.0), env)
    c.add("", "head_rx", r.u(-30.0, 40.0), env)
    c.add("", "upperback_ry", r.u(-20.0, 20.0), env)
    return "look"


def _idle(c: _Composer, r: _Rand, t0: float, dur: float) -> str:
    s = r.side()
    env = _envelope(c.t, t0, dur * 0.3, dur * 0.4, dur * 0.3)
    c.leg_gain = c.leg_gain * (1.0 - env)
    # Weight on one leg: the pelvis drops on the relaxed side, whose knee bends.
    tilt = (1 if s == "l" else -1) * r.u(2.0, 7.0)
    c.add("", "root_rz", tilt, env)
    for leg in ("l", "r"):
        c.add(leg, "femur_rz", -tilt if leg == "l" else tilt, env)
    c.add(s, "tibia_rx", r.u(5.0, 25.0), env)
    c.add(s, "femur_rx", -r.u(0.0, 12.0), env)
    if r.u(0, 1) < 0.4:
        for a in ("l", "r"):
            # Arms folded in front (forearms horizontal) or hands behind the back.
            if r.u(0, 1) < 0.5:
                c.own(a, "humerus_rx", -r.u(0.0, 20.0), env)
                c.own(a, "radius_rx", -r.u(80.0, 110.0), env)
                c.own(a, "humerus_ry", r.u(20.0, 45.0), env)
            else:
                c.own(a, "humerus_rx", r.u(15.0, 35.0), env)
                c.own(a, "radius_rx", -r.u(30.0, 70.0), env)
    return f"idle_{s}"


_ACTIONS: Dict[str, Tuple[Callable[[_Composer, _Rand, float, float], str], Tuple[float, float], float]] = {
    # name: (function, duration range in s, weight)
    "reach": (_reach, (1.5, 3.5), 1.2),
    "wave": (_wave, (1.8, 4.0), 0.8),
    "box": (_box, (1.8, 4.0), 0.7),
    "kick": (_kick, (0.8, 1.5), 0.8),
    "crouch": (_crouch, (2.0, 4.0), 0.9),
    "bend": (_bend, (2.0, 4.0), 0.9),
    "turn": (_turn, (0.8, 2.5), 0.7),
    "jump": (_jump, (1.0, 1.0), 0.6),
    "arms": (_arms, (1.8, 4.0), 0.8),
    "look": (_look, (1.5, 3.0), 0.5),
    "idle": (_idle, (2.0, 4.0), 0.6),
}

# Perturbation amplitude (degrees, 1 sigma) per DOF name suffix group.
_PERTURB = {
    "root_rx": 2.0, "root_ry": 4.0, "root_rz": 1.5,
    "upperback": 4.0, "head": 7.0, "clavicle": 3.0, "humerus": 9.0, "radius": 9.0,
    "femur": 4.0, "tibia": 4.0, "foot": 3.0,
}


def _perturb_sigma(names: List[str]) -> Tensor:
    out = torch.zeros(len(names), dtype=torch.float64)
    for i, n in enumerate(names):
        if n in _PERTURB:
            out[i] = _PERTURB[n]
            continue
        for key, v in _PERTURB.items():
            if key in n and not n.startswith("root"):
                out[i] = v
    return out


def generate_clip(generator: torch.Generator, frames: int, body: BodyModel,
                  bones: Optional[Tensor] = None, floor_y: Optional[float] = None) -> Tuple[Tensor, Dict[str, object]]:
    """One procedural clip.

    Args:
        generator: the only source of randomness.
        frames: T, number of frames at `FPS`.
        body: the surface model (its skeleton gives DOF names, limits, kinematics).
        bones: (n_bones,) body used to put the feet on the floor; default bones if None.
        floor_y: camera-frame y of the floor; None puts it under the rest pose,
            so that a standing pose has its root at the origin.

    Returns:
        q: (T, 38) float32, radians (root translation metres), within `skeleton.limits`.
        info: {"mode": locomotion mode, "actions": [(name, start_s, duration_s), ...], "floor_y": float}.
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    skeleton = body.skeleton
    r = _Rand(generator)
    t = torch.arange(frames, dtype=torch.float64) / FPS
    names = list(skeleton.dof_names)
    c = _Composer(t, names)
    duration = frames / FPS

    # A personal resting posture.
    for s in ("l", "r"):
        c.set_base(s, "humerus_rz", -r.u(3.0, 12.0))
        c.set_base(s, "humerus_rx", r.u(-8.0, 5.0))
        c.set_base(s, "humerus_ry", r.u(-15.0, 15.0))
        c.set_base(s, "radius_rx", -r.u(3.0, 25.0))
        c.set_base(s, "tibia_rx", r.u(0.0, 6.0))
        c.set_base(s, "femur_rz", -r.u(-2.0, 5.0))
        c.set_base(s, "femur_ry", r.u(-12.0, 5.0))
    c.set_base("", "upperback_rx", r.u(-3.0, 8.0))
    c.set_base("", "head_rx", r.u(-8.0, 12.0))

    # Actions, in sequence with overlaps.
    actions: List[Tuple[str, float, float]] = []
    mode = r.choice({"stand": 0.4, "walk": 0.4, "run": 0.2})
    tc = r.u(-0.5, 1.0)
    weights = {k: v[2] for k, v in _ACTIONS.items()}
    if mode == "run":
        weights = {k: (w if k in ("turn", "look", "box", "wave", "jump", "arms") else 0.15 * w) for k, w in weights.items()}
    while tc < duration - 0.3:
        name = r.choice(weights)
        fn, (dlo, dhi), _ = _ACTIONS[name]
        dur = r.u(dlo, dhi)
        label = fn(c, r, tc, dur)
        actions.append((label, round(tc, 3), round(dur, 3)))
        tc += dur * r.u(0.75, 1.0) + r.u(0.0, 1.0)

    if mode != "stand":
        # Speed varies; sometimes the person starts or stops within the clip.
        amp = (0.8 + 0.2 * r.smooth(t, 1, 0.05, 0.2)[:, 0]).clamp(0.3, 1.0)
        if r.u(0, 1) < 0.3:
            ts = r.u(0.0, duration)
            amp = amp * (_smoothstep((t - ts) / 0.8) if r.u(0, 1) < 0.5 else 1.0 - _smoothstep((t - ts) / 0.8))
        _gait(c, r, mode, amp)

    # Correlated smooth perturbations: a few shared latent signals mixed into all
    # DOFs (whole-body sway) plus independent ones per DOF.
    sigma = _perturb_sigma(names)
    n_lat = 6
    lat = r.smooth(t, n_lat, 0.05, 0.6)
    mix = torch.randn(n_lat, len(names), generator=generator, dtype=torch.float64) / math.sqrt(n_lat)
    own = r.smooth(t, len(names), 0.1, 1.2)
    c.delta += (0.6 * lat @ mix + 0.8 * own) * sigma[None]

    q = c.compose()
    ix = c.index
    # Supporting feet flat on the floor: cancel the leg's pitch and roll at the ankle.
    for s in ("l", "r"):
        pitch = q[:, ix["root_rx"]] + q[:, ix[f"{s}femur_rx"]] + q[:, ix[f"{s}tibia_rx"]]
        q[:, ix[f"{s}foot_rx"]] -= c.flat[s] * pitch
        roll = q[:, ix["root_rz"]] + q[:, ix[f"{s}femur_rz"]]
        q[:, ix[f"{s}foot_rz"]] -= c.flat[s] * roll
    # Keep the gaze partly level when the trunk pitches.
    q[:, ix["head_rx"]] -= 0.4 * (q[:, ix["root_rx"]] + q[:, ix["upperback_rx"]])
    q[:, ix["root_ry"]] = torch.remainder(q[:, ix["root_ry"]] + 180.0, 360.0) - 180.0

    q = torch.deg2rad(q)
    q[:, 0:3] = 0.0
    lim = skeleton.limits.to(torch.float64)
    q = torch.maximum(torch.minimum(q, lim[:, 1]), lim[:, 0])

    b64 = (skeleton.default_bones() if bones is None else bones).to(torch.float64)
    if floor_y is None:
        floor_y = float(body_bounds(body, torch.zeros(1, len(names), dtype=torch.float64), b64)[2][0])
    low = body_bounds(body, q, b64)[2]
    q[:, 1] = floor_y - low - c.lift
    q32 = q.to(torch.float32)
    # Clamp again in float32: a value on the float64 limit may round just outside it.
    lim32 = skeleton.limits.to(torch.float32)
    q32 = torch.maximum(torch.minimum(q32, lim32[:, 1]), lim32[:, 0])
    return q32, {"mode": mode, "actions": actions, "floor_y": floor_y}


class ProceduralSource(ClipSource):
    """`n_clips` procedural clips of `frames_per_clip` frames at 30 fps.

    Clip k depends only on (seed, k), so a larger source starts with the same
    clips as a smaller one. Feet touch the floor at the rest pose's foot height
    (`floor_y`, +y down), so a standing pose has its root near the origin.

    Args:
        n_clips: number of clips, >= 1.
        frames_per_clip: frames per clip, >= 1.
        seed: base seed.
        skeleton: target skeleton; None means `Skeleton.default()`.
    """

    def __init__(self, n_clips: int, frames_per_clip: int, seed: int = 0,
                 skeleton: Optional[Skeleton] = None) -> None:
        if not (isinstance(n_clips, int) and n_clips >= 1):
            raise ValueError(f"n_clips must be an int >= 1, got {n_clips!r}")
        if not (isinstance(frames_per_clip, int) and frames_per_clip >= 1):
            raise ValueError(f"frames_per_clip must be an int >= 1, got {frames_per_clip!r}")
        self.n_clips = n_clips
        self.frames_per_clip = frames_per_clip
        self.seed = int(seed)
        self.skeleton = skeleton if skeleton is not None else Skeleton.default()
        self.body = BodyModel(self.skeleton)
        b = self.skeleton.default_bones().to(torch.float64)
        q0 = torch.zeros(1, len(self.skeleton.dof_names), dtype=torch.float64)
        self.floor_y = float(body_bounds(self.body, q0, b)[2][0])

    @property
    def ids(self) -> List[str]:
        return [f"procedural/{self.seed}/{k:05d}" for k in range(self.n_clips)]

    def load(self, k: int) -> Clip:
        if not 0 <= k < self.n_clips:
            raise IndexError(f"clip index {k} out of range for {self.n_clips} clips")
        g = torch.Generator().manual_seed((self.seed * 1_000_003 + k) % (2**63 - 1))
        q, info = generate_clip(g, self.frames_per_clip, self.body, floor_y=self.floor_y)
        return Clip(id=f"procedural/{self.seed}/{k:05d}", q=q, fps=FPS, bones=None,
                    floor_y=self.floor_y, meta=info)

    def __iter__(self) -> Iterator[Clip]:
        for k in range(self.n_clips):
            yield self.load(k)
