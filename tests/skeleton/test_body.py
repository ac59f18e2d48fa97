"""Tests for cascade_torch.body: primitive table, bones validation, body-shape sampler."""

import pytest
import torch

from cascade_torch.skeleton.body import N_BONES, N_PARTS, PART_NAMES, BodyModel, BodySampler, BonesShapeError, check_bones
from cascade_torch.skeleton.definition import BONE_NAMES, Skeleton


def test_parts_cover_the_segments():
    body = BodyModel()
    assert PART_NAMES[0] == "background" and N_PARTS == len(PART_NAMES) - 1 >= 16
    used = set(body.part.tolist())
    assert used == set(range(1, N_PARTS + 1))  # every part is some primitive's, labels 1..P
    assert len(body.primitive_names) == body.n_primitives <= 31


def test_primitives_follow_the_skeleton():
    sk = Skeleton.default()
    body = BodyModel(sk)
    bones = sk.default_bones()
    g = torch.Generator().manual_seed(0)
    q = 0.3 * torch.randn(3, 38, generator=g)
    q[:, 2] += 2.5
    P = body.primitives(q, bones)
    R, p = sk.frames(q.double(), bones.double())
    names = body.primitive_names
    # The thigh starts at the hip joint and ends at the knee.
    k = names.index("lthigh")
    assert torch.allclose(P.centre_a[:, k], p[:, sk.joint_names.index("lfemur")], atol=1e-9)
    assert torch.allclose(P.centre_b[:, k], p[:, sk.joint_names.index("ltibia")], atol=1e-9)
    # M maps world to scaled local coordinates: the end centres map to a and b.
    loc_a = (P.M[:, k] @ (P.centre_a[:, k] - P.origin[:, k]).unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(loc_a, P.a[:, k], atol=1e-9)
    # Radii come from the bones' radius entries.
    assert P.ra[0, k] == pytest.approx(float(bones[BONE_NAMES.index("thigh_radius")]))
    # At rest, the top of the head is level with the head end site.
    h = names.index("head")
    P0 = body.primitives(torch.zeros(1, 38), bones)
    top = P0.centre_a[0, h, 1] - P0.ra[0, h] * float(body.scale[h, 1])
    head_end = sk.joints(torch.zeros(1, 38), bones)[0, sk.joint_names.index("head_end")]
    assert float(top) == pytest.approx(float(head_end[1]), abs=1e-6)


def test_default_height_and_scaling():
    body = BodyModel()
    bones = Skeleton.default().default_bones()
    h = float(body.height(bones))
    assert 1.65 < h < 1.80
    # Everything scales with the bones: doubling them doubles the height.
    assert float(body.height(2 * bones)) == pytest.approx(2 * h, rel=1e-9)


def test_check_bones_shapes_and_values():
    b = Skeleton.default().default_bones()
    assert check_bones(b).shape == (1, N_BONES)
    assert check_bones(b.expand(4, -1), 4).shape == (4, N_BONES)
    for bad in (b[:23], b.view(1, 1, -1), torch.zeros(3, 24)[:, :20]):
        with pytest.raises(BonesShapeError, match=r"\(24,\) or \(B, 24\)"):
            check_bones(bad)
    with pytest.raises(BonesShapeError, match="B=3"):
        check_bones(b.expand(2, -1), 3)
    neg = b.clone()
    neg[BONE_NAMES.index("shin_radius")] = -0.01
    with pytest.raises(BonesShapeError, match="shin_radius"):
        check_bones(neg)
    assert issubclass(BonesShapeError, ValueError)


def test_sampler_ranges_and_proportions():
    s = BodySampler(height=(1.5, 1.95), limb_scale=0.05, girth_scale=0.2, girth_part_scale=0.05, seed=3)
    bones = s.sample(400)
    assert bones.shape == (400, N_BONES) and bones.dtype == torch.float32
    h = BodyModel().height(bones)
    assert float(h.min()) >= 1.5 - 1e-4 and float(h.max()) <= 1.95 + 1e-4
    assert float(h.max() - h.min()) > 0.35  # spread over the range
    default = Skeleton.default().default_bones().double()
    rel = bones.double() / default
    lengths, radii = rel[:, :12], rel[:, 12:]
    # Each length varies independently by at most +-5 % around the body's overall scale.
    spread = lengths.max(1).values / lengths.min(1).values
    assert float(spread.max()) <= 1.05 / 0.95 + 1e-6 and float(spread.mean()) > 1.03
    # Girth relative to size: within (1 +- 0.2)(1 +- 0.05) / (1 -+ 0.05).
    scale = lengths.mean(1, keepdim=True)
    g = radii / scale
    assert float(g.max()) <= 1.2 * 1.05 / 0.95 + 1e-6 and float(g.min()) >= 0.8 * 0.95 / 1.05 - 1e-6
    assert float(g.mean(1).std()) > 0.05  # the body-wide girth really varies


def test_sampler_is_seeded():
    a = BodySampler(seed=7).sample(16)
    b = BodySampler(seed=7).sample(16)
    c = BodySampler(seed=8).sample(16)
    assert torch.equal(a, b) and not torch.equal(a, c)
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert torch.equal(BodySampler().sample(5, g1), BodySampler(seed=99).sample(5, g2))
    assert BodySampler().sample(0).shape == (0, N_BONES)


@pytest.mark.parametrize("kwargs", [dict(height=(1.9, 1.6)), dict(height=(0.1, 1.0)), dict(limb_scale=-0.1),
                                    dict(girth_scale=1.5), dict(height=1.7)])
def test_sampler_rejects_bad_config(kwargs):
    with pytest.raises(ValueError):
        BodySampler(**kwargs)


def test_sampler_hydra_kwargs():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"_target_": "cascade_torch.skeleton.body.BodySampler", "height": [1.6, 1.7],
                            "limb_scale": 0.03, "girth_scale": 0.1, "seed": 5})
    s = instantiate(cfg)
    h = BodyModel().height(s.sample(20))
    assert float(h.min()) >= 1.6 - 1e-4 and float(h.max()) <= 1.7 + 1e-4
