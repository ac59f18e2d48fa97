"""Tests of cascade_torch.init: mean shift, point subsampling, the initial pose, empty frames."""

import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.camera.pinhole import Camera
from cascade_torch.data.compact import CompactDepth
from cascade_torch.model.init import DEFAULT_ROOT, fit_root_offset, foreground_points, initial_pose, root_mode
from cascade_torch.ops.foreground import mean_shift
from cascade_torch.render.raster import render
from cascade_torch.skeleton.definition import Skeleton

CAM = Camera(width=128, height=106, fx=91.375, fy=91.375, cx=63.5, cy=52.5)  # Kinect v2 at quarter size


@pytest.fixture(scope="module")
def skel():
    return Skeleton.default()


@pytest.fixture(scope="module")
def frames(skel):
    g = torch.Generator().manual_seed(0)
    n = 12
    q = skel.a_pose().expand(n, -1).clone()
    q[:, 6:] += 0.2 * torch.randn(n, 32, generator=g)
    q[:, 0] = 0.4 * (torch.rand(n, generator=g) - 0.5)
    q[:, 1] = 0.1
    q[:, 2] = 2.0 + 1.5 * torch.rand(n, generator=g)
    q[:, 4] = 0.8 * (torch.rand(n, generator=g) - 0.5)
    depth, _ = render(q, skel.default_bones(), CAM)
    return depth, q


def test_mean_shift_finds_the_dense_mode():
    g = torch.Generator().manual_seed(1)
    big = torch.randn(1, 700, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 2.0])
    small = torch.randn(1, 300, 3, generator=g) * 0.05 + torch.tensor([0.6, 0.0, 2.0])
    pts = torch.cat([big, small], 1)
    m = mean_shift(pts, bandwidth=0.1, iters=20)
    assert torch.allclose(m[0], torch.tensor([0.0, 0.0, 2.0]), atol=0.01)
    # the plain mean is pulled towards the second cluster; the mode is not
    assert pts.mean(1)[0, 0] > 0.15
    assert torch.jit.script(mean_shift)(pts, 0.1, 20).allclose(m)


def test_mean_shift_batched_matches_one_frame_at_a_time():
    # many frames take the broadcast path, one frame the matmul path: same modes
    g = torch.Generator().manual_seed(2)
    pts = torch.randn(20, 257, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 2.5])
    pts[:, :90] += torch.tensor([0.5, -0.2, 0.1])
    many = mean_shift(pts, 0.15, 10)
    one = torch.cat([mean_shift(pts[i: i + 1], 0.15, 10) for i in range(20)])
    assert (many - one).abs().max() < 1e-5
    # far from every point (all kernel weights underflow) the mode stays where it was
    far = torch.zeros(1, 8, 3)
    far[0, 0] = 1e3
    assert torch.isfinite(mean_shift(far, 0.01, 3)).all()


def test_initial_pose_places_root_near_truth(frames, skel):
    depth, q = frames
    q0, valid = initial_pose(depth, CAM, skel)
    assert valid.all() and q0.shape == (12, 38) and q0.dtype == torch.float32
    assert torch.equal(q0[:, 3:], skel.a_pose()[3:].expand(12, -1))  # A-pose, root rotation 0
    err = (q0[:, :3] - q[:, :3]).norm(dim=1)
    assert err.median() < 0.12, err
    mode, cnt = root_mode(depth, CAM)
    off = fit_root_offset(mode, cnt, q)
    q1, _ = initial_pose(depth, CAM, skel, root_offset=off)
    assert (q1[:, :3] - q[:, :3]).norm(dim=1).mean() <= err.mean() + 1e-6


def test_empty_frame_gives_defined_pose(frames, skel):
    depth, _ = frames
    d = depth[:3].clone()
    d[1] = BACKGROUND
    d[2] = float("nan")
    q0, valid = initial_pose(d, CAM, skel)
    assert valid.tolist() == [True, False, False]
    assert torch.isfinite(q0).all()
    assert q0[1, :3].tolist() == list(DEFAULT_ROOT)


def test_compact_path_equals_image_path(frames):
    depth, _ = frames
    d = torch.round(depth * 1000) / 1000
    d[d > 50] = BACKGROUND
    d[4] = BACKGROUND
    intr = torch.tensor([CAM.fx, CAM.fy, CAM.cx, CAM.cy])
    for stride in (1, 2, 3):
        a = root_mode(d, CAM, stride=stride, n_points=256)
        b = root_mode(CompactDepth.from_images(d), CAM, stride=stride, n_points=256, chunk=5)
        assert torch.equal(a[1], b[1])
        assert torch.allclose(a[0], b[0], atol=1e-6)
    pts, cnt = foreground_points(d, intr, 2, 64)
    assert pts.shape == (12, 64, 3) and cnt[4] == 0 and (pts[4] == 0).all()


def test_fewer_points_than_requested_repeat(skel):
    d = torch.full((1, CAM.height, CAM.width), BACKGROUND)
    d[0, 50, 60] = 2.0
    d[0, 52, 64] = 2.2
    pts, cnt = foreground_points(d, torch.tensor([CAM.fx, CAM.fy, CAM.cx, CAM.cy]), 2, 8)
    assert cnt.item() == 2
    assert (pts[0, :4, 2] == 2.0).all() and (pts[0, 4:, 2] == pytest.approx(2.2))


def test_scripted_foreground_points(frames):
    depth, _ = frames
    intr = torch.tensor([CAM.fx, CAM.fy, CAM.cx, CAM.cy])
    s = torch.jit.script(foreground_points)
    a, b = s(depth, intr, 2, 128), foreground_points(depth, intr, 2, 128)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_bad_arguments(frames, skel):
    depth, _ = frames
    with pytest.raises(ValueError, match="bandwidth"):
        initial_pose(depth, CAM, skel, bandwidth=0.0)
    with pytest.raises(ValueError, match="shape"):
        initial_pose(depth[:, :10], CAM, skel)


def test_root_mode_of_spilled_crops_and_any_points_chunk(frames, monkeypatch):
    """Crops read from a file give the same bits, and the points pass's own chunk changes none."""
    import cascade_torch.model.init as init
    from cascade_torch.data.compact import SpilledDepth

    depth, _ = frames
    d = torch.round(depth * 1000) / 1000
    d[d > 50] = BACKGROUND
    d[4] = BACKGROUND
    mem = CompactDepth.from_images(d)
    ref = root_mode(mem, CAM, stride=2, n_points=128, chunk=5)
    for points_chunk in (1, 2, 512):
        monkeypatch.setattr(init, "POINTS_CHUNK", points_chunk)
        for src in (mem, SpilledDepth.spill(mem)):
            got = root_mode(src, CAM, stride=2, n_points=128, chunk=5)
            assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])
    empty = root_mode(SpilledDepth.spill(mem).select(torch.zeros(0, dtype=torch.long)), CAM)
    assert empty[0].shape == (0, 3) and empty[1].shape == (0,)
