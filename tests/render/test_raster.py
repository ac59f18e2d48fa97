"""Tests for cascade_torch.render: exactness against brute force, geometry, invariants, speed path."""

import math

import pytest
import torch

import cascade_torch
from cascade_torch.render import raster as R
from cascade_torch.skeleton.body import BodyModel, BodySampler, PART_NAMES
from cascade_torch.camera.pinhole import Camera
from cascade_torch.render.noise import KinectNoise
from cascade_torch.render.raster import BACKGROUND, DepthRenderer, raycast_reference, render
from cascade_torch.skeleton.definition import Skeleton

SK = Skeleton.default()
BONES = SK.default_bones()


def random_poses(n: int, seed: int) -> torch.Tensor:
    """Joint angles in the middle half of each limit range, any yaw, 1.5-4 m away."""
    g = torch.Generator().manual_seed(seed)
    lim = SK.limits.float()
    mid, half = lim.mean(1), (lim[:, 1] - lim[:, 0]) * 0.25
    q = mid + half * (2 * torch.rand(n, 38, generator=g) - 1)
    q[:, 3] = 0.3 * (2 * torch.rand(n, generator=g) - 1)
    q[:, 4] = math.pi * (2 * torch.rand(n, generator=g) - 1)
    q[:, 5] = 0.2 * (2 * torch.rand(n, generator=g) - 1)
    z = 1.5 + 2.5 * torch.rand(n, generator=g)
    q[:, 0] = 0.5 * z * (torch.rand(n, generator=g) - 0.5)
    q[:, 1] = 0.1 * z * (torch.rand(n, generator=g) - 0.5)
    q[:, 2] = z
    return q


def centred(pose: torch.Tensor, z: float) -> torch.Tensor:
    q = pose.clone()[None]
    p = SK.joints(q, BONES)[0]
    q[0, 2] += z - p[:, 2].mean()
    q[0, 0] -= p[:, 0].mean()
    q[0, 1] -= p[:, 1].mean()
    return q


def test_background_is_reexported():
    assert R.BACKGROUND == cascade_torch.BACKGROUND == 100.0


def test_matches_brute_force_ray_casting():
    cam = Camera.kinect_v2()
    n, per = 6, 50
    q = random_poses(n, seed=11)
    bones = BodySampler(seed=2).sample(n)
    depth, labels = render(q, bones, cam)
    g = torch.Generator().manual_seed(5)
    pix = []
    for b in range(n):
        fg = (depth[b] < BACKGROUND).nonzero()
        assert len(fg) > 500, "the body must be in view"
        pick = fg[torch.randint(0, len(fg), (per,), generator=g)]
        lo, hi = fg.min(0).values - 4, fg.max(0).values + 4
        box = torch.stack([torch.randint(int(lo[0]), int(hi[0]), (per,), generator=g),
                           torch.randint(int(lo[1]), int(hi[1]), (per,), generator=g)], 1)
        box[:, 0].clamp_(0, cam.height - 1)
        box[:, 1].clamp_(0, cam.width - 1)
        vu = torch.cat([pick, box])  # foreground pixels, then any pixel near the body
        pix.append(vu.flip(1))
    pix = torch.stack(pix)  # (n, 2 per, 2) as (u, v)
    ref_d, ref_l, amb = raycast_reference(q, bones, cam, pix, return_ambiguous=True)
    bi = torch.arange(n).unsqueeze(1)
    d = depth[bi, pix[..., 1], pix[..., 0]].double()
    lab = labels[bi, pix[..., 1], pix[..., 0]].long()
    ok = ~amb
    assert int(ok.sum()) >= 0.97 * ok.numel()
    assert torch.equal((d < BACKGROUND)[ok], (ref_d < BACKGROUND)[ok])  # nothing culled, nothing extra
    both = ok & (d < BACKGROUND)
    assert int(both[:, :per].sum()) >= 0.95 * n * per and int((ok & (d == BACKGROUND)).sum()) > 10
    assert float((d - ref_d)[both].abs().max()) <= 1e-3
    assert float((d - ref_d)[both].abs().median()) <= 1e-5
    assert torch.equal(lab[ok], ref_l[ok])


def test_tpose_silhouette_height():
    cam = Camera.kinect_v2()
    q = centred(SK.t_pose(), 2.5)
    depth, labels = render(q, BONES, cam)
    fg = depth[0] < BACKGROUND
    rows = fg.any(1).nonzero()
    h_px = int(rows.max() - rows.min() + 1)
    height = float(BodyModel().vertical_extent(q, BONES)[0])
    assert h_px == pytest.approx(cam.fy * height / 2.5, rel=0.05)
    joints = SK.joints(q, BONES)[0]
    ratio = h_px / (cam.fy * float(joints[:, 1].max() - joints[:, 1].min()) / 2.5)
    assert 1.0 <= ratio <= 1.25
    # The T-pose is wider than tall at the arms: arm span about the height.
    cols = fg.any(0).nonzero()
    assert int(cols.max() - cols.min() + 1) > 0.9 * h_px


def test_background_and_labels_agree():
    q = random_poses(8, seed=3)
    depth, labels = render(q, BONES)
    assert depth.dtype == torch.float32 and labels.dtype == torch.uint8
    assert depth.shape == labels.shape == (8, 424, 512)
    fg = depth < BACKGROUND
    assert torch.all(depth[~fg] == BACKGROUND)
    assert torch.equal(labels > 0, fg)
    assert float(depth[fg].min()) >= 0.5 and float(depth[fg].max()) <= 4.5
    assert int(labels.max()) <= len(PART_NAMES) - 1
    # Most parts are visible somewhere in 8 random poses.
    assert len(torch.unique(labels)) >= 15


def test_deterministic_and_independent_of_batching():
    q = random_poses(10, seed=4)
    bones = BodySampler(seed=1).sample(10)
    d1, l1 = DepthRenderer(max_batch=64)(q, bones)
    d2, l2 = DepthRenderer(max_batch=3, chunk_pairs=100, threads=2)(q, bones)
    d3, l3 = render(q[4:5], bones[4:5])
    assert torch.equal(d1, d2) and torch.equal(l1, l2)
    assert torch.equal(d1[4:5], d3) and torch.equal(l1[4:5], l3)
    # With noise too: the draws do not depend on how the renderer splits the batch.
    nz = KinectNoise()
    n1 = DepthRenderer(max_batch=64)(q, bones, noise=nz, generator=torch.Generator().manual_seed(3))
    n2 = DepthRenderer(max_batch=4, threads=2)(q, bones, noise=nz, generator=torch.Generator().manual_seed(3))
    assert torch.equal(n1[0], n2[0]) and torch.equal(n1[1], n2[1])
    # Shared bones broadcast like per-frame copies.
    e1, _ = render(q[:3], bones[0])
    e2, _ = render(q[:3], bones[0].expand(3, -1))
    assert torch.equal(e1, e2)


def test_noise_off_is_bit_identical_and_noise_on_is_seeded():
    q = random_poses(2, seed=6)
    a, la = render(q, BONES)
    b, lb = render(q, BONES, noise=None)
    assert torch.equal(a, b) and torch.equal(la, lb)
    off = KinectNoise(axial=False, lateral=False, flying=False, dropout=False, quantize=False)
    c, lc = render(q, BONES, noise=off, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, c) and torch.equal(la, lc)
    nz = KinectNoise()
    n1, m1 = render(q, BONES, noise=nz, generator=torch.Generator().manual_seed(1))
    n2, m2 = render(q, BONES, noise=nz, generator=torch.Generator().manual_seed(1))
    n3, _ = render(q, BONES, noise=nz, generator=torch.Generator().manual_seed(2))
    assert torch.equal(n1, n2) and torch.equal(m1, m2) and not torch.equal(n1, n3)
    assert torch.equal(m1 > 0, n1 < BACKGROUND)


def test_cost_follows_size_on_screen():
    r = DepthRenderer()
    near = centred(SK.a_pose(), 1.6)
    far = centred(SK.a_pose(), 4.0)
    n_near = r._pairs(r.body.primitives(near, BONES))[0].numel()
    n_far = r._pairs(r.body.primitives(far, BONES))[0].numel()
    assert n_far < 0.3 * n_near
    assert n_near < 0.25 * r.n_tx * r.n_ty * r.body.n_primitives


def test_out_of_range_reads_as_background():
    d, lab = render(centred(SK.a_pose(), 6.0), BONES)
    assert torch.all(d == BACKGROUND) and torch.all(lab == 0)
    q = centred(SK.a_pose(), 2.0)
    q[0, 0] += 10.0  # far outside the view
    d, lab = render(q, BONES)
    assert torch.all(d == BACKGROUND)


def test_odd_sized_camera_matches_reference():
    cam = Camera(width=101, height=77, fx=80.0, fy=82.0, cx=50.3, cy=37.9)
    q = centred(SK.a_pose(), 2.3)
    depth, labels = render(q, BONES, cam)
    assert depth.shape == (1, 77, 101)
    fg = (depth[0] < BACKGROUND).nonzero()
    assert len(fg) > 200
    g = torch.Generator().manual_seed(0)
    vu = torch.cat([fg[torch.randint(0, len(fg), (40,), generator=g)],
                    torch.stack([torch.randint(0, 77, (40,), generator=g), torch.randint(0, 101, (40,), generator=g)], 1)])
    pix = vu.flip(1).unsqueeze(0)
    ref_d, ref_l, amb = raycast_reference(q, BONES, cam, pix, return_ambiguous=True)
    d = depth[0, vu[:, 0], vu[:, 1]].double()
    ok = ~amb[0]
    assert torch.equal((d < BACKGROUND)[ok], (ref_d[0] < BACKGROUND)[ok])
    assert float((d - ref_d[0])[ok].abs().max()) <= 1e-3


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match=r"\(24,\) or \(B, 24\)"):
        render(torch.zeros(2, 38), BONES[:20])
    with pytest.raises(ValueError, match=r"B=2"):
        render(torch.zeros(2, 38), BONES.expand(3, -1))
    with pytest.raises(ValueError, match=r"\(B, 38\)"):
        render(torch.zeros(2, 37), BONES)
    with pytest.raises(ValueError, match="finite"):
        render(torch.full((1, 38), float("nan")), BONES)
