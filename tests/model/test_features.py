"""Tests of cascade_torch.features: sampling (Eq. 8), Eq. 6-7 against a per-sample reference, depth sources."""

import math

import numpy as np
import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.camera.pinhole import Camera
from cascade_torch.data.compact import CompactDepth
from cascade_torch.model.features import (FeatureSpec, candidate_joints, compute_features, joint_probe_radii,
                                          part_radius_ratios, sample_features)
from cascade_torch.ops.probes import features_from_image, probe_matrix
from cascade_torch.skeleton.definition import Skeleton


@pytest.fixture(scope="module")
def skel():
    return Skeleton.default()


def _cam():
    return Camera(width=64, height=48, fx=40.0, fy=42.0, cx=31.5, cy=23.5)


def _random_frames(skel, n, seed):
    g = torch.Generator().manual_seed(seed)
    q = skel.a_pose().expand(n, -1).clone()
    q[:, 6:] += 0.3 * torch.randn(n, 32, generator=g)
    q[:, 3:6] = 0.3 * torch.randn(n, 3, generator=g)
    q[:, 2] = 2.5 + 0.5 * torch.rand(n, generator=g)
    R, p = skel.frames(q, skel.default_bones())
    return R, p


def _depth_images(n, cam, seed):
    g = torch.Generator().manual_seed(seed)
    d = 1.5 + 2.0 * torch.rand(n, cam.height, cam.width, generator=g)
    d[torch.rand(n, cam.height, cam.width, generator=g) < 0.3] = BACKGROUND
    return d


def _reference(spec, R, p, depth, cam, relative=False, clip=0.5):
    """Slow per-sample, per-feature Python version of Eq. 6-7 (and of the relative variant)."""
    B, F = p.shape[0], len(spec)
    out = torch.empty(B, F)
    for b in range(B):
        for f in range(F):
            vals = []
            for j, off in ((spec.joint_a[f], spec.offset_a[f]), (spec.joint_b[f], spec.offset_b[f])):
                x = (p[b, j].double() + R[b, j].double() @ off.double()).tolist()
                d = BACKGROUND
                if x[2] > 1e-6:
                    u = math.floor(cam.fx * x[0] / x[2] + cam.cx + 0.5)
                    v = math.floor(cam.fy * x[1] / x[2] + cam.cy + 0.5)
                    if 0 <= u < cam.width and 0 <= v < cam.height:
                        d = float(depth[b, v, u])
                if relative:
                    d = min(max(d - x[2], -clip), clip)
                vals.append(d)
            out[b, f] = vals[0] - vals[1]
    return out


def test_background_constant_matches_scripted_literal():
    # read_image and init spell BACKGROUND out as 100.0 (TorchScript cannot read globals)
    assert BACKGROUND == 100.0


def test_eq8_ratios_documented_values():
    r = part_radius_ratios()
    assert r["limb"] == 1.0
    assert r["root"] == pytest.approx(0.25 * 0.12 / 0.019168, rel=1e-3)
    assert r["torso"] == pytest.approx(0.29 * 0.15 / 0.019168, rel=1e-3)
    assert r["root"] == pytest.approx(1.565, abs=1e-3) and r["torso"] == pytest.approx(2.269, abs=1e-3)


def test_joint_radii_by_part(skel):
    rad = joint_probe_radii(skel, 0.1)
    names = skel.joint_names
    assert rad[names.index("lradius")] == pytest.approx(0.1)
    assert rad[names.index("rtibia")] == pytest.approx(0.1)
    assert rad[names.index("root")] == pytest.approx(0.1565, abs=1e-4)
    assert rad[names.index("head")] == pytest.approx(0.2269, abs=1e-4)


def test_sample_features_properties(skel):
    g = torch.Generator().manual_seed(3)
    spec = sample_features(skel, "left_leg", 2000, probe_radius=0.1, unary_fraction=0.5, generator=g)
    cand = set(candidate_joints(skel, "left_leg"))
    assert cand == {skel.joint_names.index(n) for n in ("root", "lfemur", "ltibia", "lfoot", "ltoes")}
    assert set(spec.joint_a.tolist()) <= cand and set(spec.joint_b.tolist()) <= cand
    unary = (spec.joint_a == spec.joint_b).float().mean().item()
    assert unary == pytest.approx(0.5, abs=1e-3)  # exact split, binary pairs are always distinct
    radii = joint_probe_radii(skel, 0.1)
    assert (spec.offset_a.norm(dim=1) <= radii[spec.joint_a] + 1e-6).all()
    assert (spec.offset_b.norm(dim=1) <= radii[spec.joint_b] + 1e-6).all()
    # uniform in the ball: the median radius is r * 0.5**(1/3)
    limb = spec.joint_a != skel.joint_names.index("root")
    med = spec.offset_a[limb].norm(dim=1).median().item()
    assert med == pytest.approx(0.1 * 0.5 ** (1 / 3), rel=0.08)
    again = sample_features(skel, "left_leg", 2000, generator=torch.Generator().manual_seed(3))
    assert all(torch.equal(a, b) for a, b in zip(spec.tensors().values(), again.tensors().values()))


def test_sample_features_rejects_bad_values(skel):
    with pytest.raises(ValueError, match="n_features"):
        sample_features(skel, "root", 0)
    with pytest.raises(ValueError, match="probe_radius"):
        sample_features(skel, "root", 10, probe_radius=-1.0)
    with pytest.raises(ValueError, match="unknown group"):
        sample_features(skel, "tail", 10)


def test_features_match_per_sample_reference(skel):
    cam = _cam()
    R, p = _random_frames(skel, 5, 0)
    p = p.clone()
    p[:, :, 2] -= 1.5  # closer: some probes fall off the image, and behind the camera
    p[4, :, 2] = -0.3
    spec = sample_features(skel, "torso", 60, probe_radius=0.3, generator=torch.Generator().manual_seed(1))
    depth = _depth_images(5, cam, 2)
    got = compute_features(spec, R, p, depth, cam)
    ref = _reference(spec, R, p, depth, cam)
    assert got.dtype == torch.float32 and got.shape == (5, 60)
    # a probe within float32 rounding of a pixel border may land on the neighbour pixel
    close = (got - ref).abs() < 1e-5
    assert close.float().mean() > 0.99
    assert (got[4] == 0).all()  # both probes behind the camera: BACKGROUND - BACKGROUND


def test_relative_features_match_reference(skel):
    cam = _cam()
    R, p = _random_frames(skel, 4, 3)
    spec = sample_features(skel, "left_arm", 50, probe_radius=0.3, generator=torch.Generator().manual_seed(2))
    depth = _depth_images(4, cam, 3)
    got = compute_features(spec, R, p, depth, cam, mode="relative", clip=0.3)
    ref = _reference(spec, R, p, depth, cam, relative=True, clip=0.3)
    assert ((got - ref).abs() < 1e-5).float().mean() > 0.99
    assert got.abs().max() <= 0.6 + 1e-6
    src = CompactDepth.from_images(torch.round(depth * 1000) / 1000)
    a = compute_features(spec, R, p, src, cam, mode="relative", clip=0.3)
    b = compute_features(spec, R, p, src.images(), cam, mode="relative", clip=0.3)
    assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="feature mode"):
        compute_features(spec, R, p, depth, cam, mode="ratio")


def test_off_image_probes_read_background(skel):
    cam = _cam()
    R, p = _random_frames(skel, 2, 1)
    spec = FeatureSpec(torch.tensor([0, 0]), torch.tensor([0, 0]), torch.tensor([[50.0, 0, 0], [0, 0, 0]]),
                       torch.zeros(2, 3))
    depth = torch.full((2, cam.height, cam.width), 2.0)
    f = compute_features(spec, R, p, depth, cam)
    assert torch.allclose(f[:, 0], torch.full((2,), BACKGROUND - 2.0))
    assert (f[:, 1] == 0).all()


def test_compact_source_equals_image_source(skel):
    cam = _cam()
    R, p = _random_frames(skel, 6, 4)
    spec = sample_features(skel, "root", 80, probe_radius=0.3, generator=torch.Generator().manual_seed(5))
    depth = _depth_images(6, cam, 6)
    depth[:, :5] = BACKGROUND  # crops smaller than the image
    depth[:, :, -7:] = BACKGROUND
    depth[3] = BACKGROUND  # an empty frame
    depth = torch.round(depth * 1000) / 1000  # what mm storage keeps
    depth[depth > 50] = BACKGROUND
    src = CompactDepth.from_images(depth)
    assert torch.allclose(src.images(), depth, atol=1e-6)
    a = compute_features(spec, R, p, depth, cam)
    b = compute_features(spec, R, p, src, cam, chunk=4)
    assert torch.allclose(a, b, atol=1e-5)
    sub = src.select(torch.tensor([5, 1]))
    c = compute_features(spec, R[[5, 1]], p[[5, 1]], sub, cam)
    assert torch.allclose(c, a[[5, 1]], atol=1e-5)


def test_compact_uint16_background_codes():
    flat = torch.tensor([0, 1500, 65535, 40000], dtype=torch.int32).to(torch.uint16)
    src = CompactDepth(flat, torch.tensor([0]), torch.tensor([[0, 0, 4, 1]]), 1, 4)
    d = src.read(torch.arange(4).view(1, 4), torch.zeros(1, 4, dtype=torch.long), torch.ones(1, 4, dtype=torch.bool))
    assert d.tolist() == [[BACKGROUND, 1.5, BACKGROUND, BACKGROUND]]


def test_compact_from_dataset_matches_decoded_frames(tmp_path):
    from cascade_torch.data.dataset import DatasetWriter, DepthDataset

    cam = _cam()
    n = 7
    depth = _depth_images(n, cam, 8)
    depth[:, :3] = BACKGROUND
    depth[2] = BACKGROUND
    depth[4, 10:20, 5:9] = 0.0  # dropout inside the box: stored as 0, reads background
    labels = (depth < 50).to(torch.uint8)
    labels[4, 10:20, 5:9] = 1
    w = DatasetWriter(tmp_path / "ds", cam.to_dict())
    sk = Skeleton.default()
    w.add(depth, labels, torch.zeros(n, 38), sk.default_bones().expand(n, -1), torch.zeros(n, 24, 3),
          torch.zeros(n, dtype=torch.long), torch.arange(n), torch.zeros(n, dtype=torch.long))
    w.finish(["c0"], (1.0, 0.0, 0.0), 0)
    ds = DepthDataset(tmp_path / "ds", "all")
    ref = ds.batch(np.arange(n))["depth"]
    src = CompactDepth.from_dataset(ds)
    assert torch.equal(src.images(), ref)
    part = CompactDepth.from_dataset(ds, rows=[6, 2, 4])
    assert torch.equal(part.images(), ref[[6, 2, 4]])


def test_features_from_image_scripts(skel):
    cam = _cam()
    R, p = _random_frames(skel, 3, 7)
    spec = sample_features(skel, "right_arm", 40, generator=torch.Generator().manual_seed(0))
    anchors, A = probe_matrix(spec.joint_a, spec.joint_b, spec.offset_a, spec.offset_b)
    intr = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy])
    depth = _depth_images(3, cam, 9)
    scripted = torch.jit.script(features_from_image)
    assert torch.equal(scripted(depth, R, p, anchors, A, intr), features_from_image(depth, R, p, anchors, A, intr))
    assert torch.equal(scripted(depth, R, p, anchors, A, intr, 1, 0.2),
                       compute_features(spec, R, p, depth, cam, mode="relative", clip=0.2))
    assert torch.equal(features_from_image(depth, R, p, anchors, A, intr), compute_features(spec, R, p, depth, cam))


def test_compute_features_checks_shapes(skel):
    cam = _cam()
    R, p = _random_frames(skel, 2, 0)
    spec = sample_features(skel, "root", 4, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="frames"):
        compute_features(spec, R, p, _depth_images(3, cam, 0), cam)
    with pytest.raises(ValueError, match="camera expects"):
        compute_features(spec, R, p, torch.zeros(2, 10, 10), cam)


def test_spilled_crops_give_the_same_features(skel, tmp_path):
    """Features read from crops in a temporary file (a chunk of frames at a time) equal those in memory."""
    from cascade_torch.data.compact import SpilledDepth
    from cascade_torch.model.features import stage_features
    from cascade_torch.model.objectives import make_objective

    cam = _cam()
    n = 37
    depth = torch.round(_depth_images(n, cam, 5) * 1000) / 1000
    mem = CompactDepth.from_images(depth)
    spilled = SpilledDepth.spill(mem, directory=str(tmp_path))
    R, p = _random_frames(skel, n, 6)
    spec = sample_features(skel, "torso", 60, generator=torch.Generator().manual_seed(1))
    for mode in ("depth_difference", "relative"):
        for chunk in (1, 8, 1024):  # (a batch of 1 may differ from larger ones in the last bit: other kernels)
            ref = compute_features(spec, R, p, mem, cam, chunk=chunk, mode=mode)
            assert torch.equal(compute_features(spec, R, p, spilled, cam, chunk=chunk, mode=mode), ref)
    obj = make_objective("pose_gradient", skel)
    g = torch.Generator().manual_seed(2)
    q = skel.a_pose().expand(n, -1).clone()
    q[:, 6:] += 0.3 * torch.randn(n, 32, generator=g)
    q[:, 2] = 2.5
    bones = skel.default_bones().expand(n, -1)
    assert torch.equal(stage_features(obj, spec, q, bones, spilled, cam, chunk=10),
                       stage_features(obj, spec, q, bones, mem, cam))
