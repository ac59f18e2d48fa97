"""Tests of the procedural pose source: limits, determinism, floor contact, coordination."""

import math

import pytest
import torch

from cascade_torch.skeleton.body import BodyModel
from cascade_torch.data.procedural import (FPS, ProceduralSource, _Composer, _gait, _Rand, body_bounds,
                                           generate_clip)
from cascade_torch.skeleton.definition import Skeleton


@pytest.fixture(scope="module")
def sk() -> Skeleton:
    return Skeleton.default()


@pytest.fixture(scope="module")
def clips():
    src = ProceduralSource(n_clips=12, frames_per_clip=90, seed=5)
    return src, [src.load(k) for k in range(len(src))]


def test_shapes_ids_and_limits(clips, sk):
    src, cs = clips
    lim = sk.limits.to(torch.float32)
    assert len(src) == 12 and src.ids == [c.id for c in cs]
    assert len(set(src.ids)) == 12
    for c in cs:
        assert c.q.shape == (90, 38) and c.q.dtype == torch.float32 and c.fps == FPS
        assert torch.isfinite(c.q).all()
        assert (c.q >= lim[:, 0]).all() and (c.q <= lim[:, 1]).all(), c.id
        # The root stays near the origin horizontally; placement is the builder's job.
        assert c.q[:, 0].abs().max() == 0 and c.q[:, 2].abs().max() == 0


def test_deterministic_and_seed_dependent():
    a = ProceduralSource(3, 60, seed=11)
    b = ProceduralSource(5, 60, seed=11)  # clip k does not depend on how many clips there are
    c = ProceduralSource(3, 60, seed=12)
    for k in range(3):
        assert torch.equal(a.load(k).q, b.load(k).q)
        assert not torch.equal(a.load(k).q, c.load(k).q)
    assert not torch.equal(a.load(0).q, a.load(1).q)


def test_feet_on_floor_and_upright(clips, sk):
    src, cs = clips
    body = BodyModel(sk)
    b = sk.default_bones()
    head, root = sk.joint_names.index("head_end"), sk.joint_names.index("root")
    for c in cs:
        foot = body_bounds(body, c.q.to(torch.float64), b.to(torch.float64))[2]
        # Never below the floor (+y is down); on it unless jumping or in the flight phase of a run.
        assert (foot <= src.floor_y + 1e-4).all(), c.id
        on_floor = (src.floor_y - foot) < 1e-3
        assert on_floor.float().mean() > 0.3, c.id
        P = sk.joints(c.q, b)
        assert (P[:, head, 1] < P[:, root, 1]).all(), f"{c.id}: head below the pelvis"
        assert (src.floor_y - foot).max() < 0.5


def test_smooth_in_time(clips):
    _, cs = clips
    for c in cs:
        step = (c.q[1:, 3:] - c.q[:-1, 3:]).abs()
        # The root heading may wrap at +-pi. A punch extends the elbow at up to about
        # 1500 deg/s (50 deg per frame at 30 fps); nothing jumps further, and most joints move slowly.
        step[:, 1] = torch.minimum(step[:, 1], 2 * math.pi - step[:, 1])
        assert step.max() < math.radians(65), c.id
        assert step.median() < math.radians(1.5) and step.mean() < math.radians(3), c.id


def test_rest_floor_puts_root_at_origin(sk):
    src = ProceduralSource(1, 10, seed=0)
    body = BodyModel(sk)
    q0 = torch.zeros(1, 38, dtype=torch.float64)
    assert abs(src.floor_y - float(body_bounds(body, q0, sk.default_bones().double())[2][0])) < 1e-9
    assert 0.85 < src.floor_y < 1.0


def test_gait_coordination_by_kinematics(sk):
    """Walking: legs in opposite phase, each arm swings with the opposite leg (checked on joints)."""
    g = torch.Generator().manual_seed(3)
    t = torch.arange(150, dtype=torch.float64) / FPS
    c = _Composer(t, list(sk.dof_names))
    _gait(c, _Rand(g), "walk", torch.ones_like(t))
    q = torch.deg2rad(c.compose())
    ix = {n: i for i, n in enumerate(sk.dof_names)}

    def corr(a: str, b: str) -> float:
        x, y = q[:, ix[a]], q[:, ix[b]]
        return float(torch.corrcoef(torch.stack([x, y]))[0, 1])

    assert corr("lfemur_rx", "rfemur_rx") < -0.9
    assert corr("lfemur_rx", "lhumerus_rx") < -0.9
    assert corr("rfemur_rx", "rhumerus_rx") < -0.9
    P = sk.joints(q, sk.default_bones().double())
    j = {n: i for i, n in enumerate(sk.joint_names)}
    t_left = int(torch.argmin(q[:, ix["lfemur_rx"]]))  # left hip most flexed
    # Left ankle in front of the right one (front = -z), right hand in front of the left hand.
    assert P[t_left, j["lfoot"], 2] < P[t_left, j["rfoot"], 2] - 0.1
    assert P[t_left, j["rhand"], 2] < P[t_left, j["lhand"], 2] - 0.05
    # The knee flexes (positive tibia_rx) at some point of every cycle.
    assert q[:, ix["ltibia_rx"]].max() > math.radians(35)


def test_actions_present_and_described():
    src = ProceduralSource(30, 150, seed=1)
    kinds = set()
    for k in range(len(src)):
        meta = src.load(k).meta
        assert meta["mode"] in ("stand", "walk", "run")
        kinds.update(a[0].split("_")[0] for a in meta["actions"])
    assert {"reach", "wave", "kick", "crouch", "bend", "turn"} <= kinds


def test_generate_clip_custom_floor(sk):
    body = BodyModel(sk)
    q, info = generate_clip(torch.Generator().manual_seed(0), 40, body, floor_y=1.2)
    foot = body_bounds(body, q.double(), sk.default_bones().double())[2]
    assert info["floor_y"] == 1.2 and (foot <= 1.2 + 1e-4).all() and (1.2 - foot).min() < 1e-3


@pytest.mark.parametrize("args", [(0, 10), (2, 0), (1.5, 10)])
def test_bad_arguments(args):
    with pytest.raises(ValueError):
        ProceduralSource(*args)
    with pytest.raises(IndexError):
        ProceduralSource(2, 5).load(2)
