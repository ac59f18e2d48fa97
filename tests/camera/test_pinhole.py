"""Tests for cascade_torch.camera: projection conventions, validation, config, TorchScript."""

import math

import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.camera.pinhole import Camera, CameraConfigError, backproject_depth, pixel_rays, project_points


def test_kinect_v2_intrinsics():
    cam = Camera.kinect_v2()
    assert (cam.width, cam.height) == (512, 424)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (365.5, 365.5, 255.5, 211.5)
    assert (cam.near, cam.far) == (0.5, 4.5)
    assert Camera().to_dict() == cam.to_dict()


def test_project_known_points():
    cam = Camera.kinect_v2()
    pts = torch.tensor([[[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [-0.2, 0.3, 4.0]]])
    uv, z = cam.project(pts)
    assert uv.shape == (1, 3, 2) and z.shape == (1, 3)
    expect = torch.tensor([[[255.5, 211.5], [255.5 + 365.5 / 2, 211.5 - 365.5 / 4],
                            [255.5 - 365.5 * 0.05, 211.5 + 365.5 * 0.075]]])
    assert torch.allclose(uv, expect, atol=1e-4)
    assert torch.equal(z, pts[..., 2])


def test_backproject_then_project_round_trip():
    cam = Camera(width=40, height=30, fx=50.0, fy=55.0, cx=19.0, cy=15.5)
    g = torch.Generator().manual_seed(0)
    depth = 0.6 + 3.5 * torch.rand(2, 30, 40, generator=g, dtype=torch.float64)
    depth[0, 3, 4] = BACKGROUND
    depth[1, 0, 0] = 0.2  # closer than near: not a measurement
    pts, mask = cam.backproject(depth)
    assert pts.shape == (2, 30, 40, 3) and mask.dtype == torch.bool
    assert not mask[0, 3, 4] and not mask[1, 0, 0] and int(mask.sum()) == 2 * 30 * 40 - 2
    assert torch.all(pts[~mask] == 0)
    uv, z = cam.project(pts[mask].view(1, -1, 3))
    vv, uu = torch.meshgrid(torch.arange(30.0), torch.arange(40.0), indexing="ij")
    grid = torch.stack([uu, vv], -1).expand(2, 30, 40, 2)[mask].double()
    assert torch.allclose(uv[0], grid, atol=1e-9)
    assert torch.allclose(z[0], depth[mask])


def test_rays_are_z1_and_scale_to_points():
    cam = Camera.kinect_v2()
    rays = cam.rays()
    assert rays.shape == (424, 512, 3) and rays.dtype == torch.float32
    assert torch.all(rays[..., 2] == 1)
    depth = torch.full((1, 424, 512), 2.0)
    pts, _ = cam.backproject(depth)
    assert torch.allclose(pts[0], rays * 2.0, atol=1e-6)
    # The principal point lies between the four central pixels.
    assert rays[211, 255, 0] == pytest.approx(-0.5 / 365.5) and rays[212, 256, 1] == pytest.approx(0.5 / 365.5)


def test_backproject_rejects_wrong_shape():
    with pytest.raises(ValueError, match="424, 512"):
        Camera.kinect_v2().backproject(torch.ones(1, 10, 10))


@pytest.mark.parametrize("key,value", [
    ("fx", 0.0), ("fy", -3.0), ("width", 0), ("height", -5), ("width", 12.5), ("cx", 2000.0),
    ("cy", -400.0), ("near", 0.0), ("far", 0.4), ("fx", float("nan")), ("far", 200.0), ("fx", "abc"),
])
def test_impossible_intrinsics_raise_naming_key_and_value(key, value):
    with pytest.raises(CameraConfigError) as info:
        Camera(**{key: value})
    msg = str(info.value)
    assert key in msg and repr(value)[:4] in msg
    assert isinstance(info.value, ValueError)


def test_dict_round_trip_and_unknown_keys():
    cam = Camera(width=320, height=240, fx=300.0, fy=301.0, cx=160.0, cy=120.0, near=0.3, far=6.0)
    again = Camera.from_dict(cam.to_dict())
    assert again.to_dict() == cam.to_dict()
    with pytest.raises(CameraConfigError, match="focal"):
        Camera.from_dict({"width": 320, "focal": 300.0})


def test_hydra_instantiate():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"_target_": "cascade_torch.camera.pinhole.Camera", "width": 512, "height": 424,
                            "fx": 365.5, "fy": 365.5, "cx": 255.5, "cy": 211.5})
    cam = instantiate(cfg)
    assert isinstance(cam, Camera) and cam.to_dict() == Camera.kinect_v2().to_dict()


def test_torchscript():
    cam = Camera.kinect_v2()
    scripted = torch.jit.script(cam)
    pts = torch.tensor([[[0.1, -0.2, 2.5], [0.3, 0.4, 1.5]]])
    uv, z = scripted.project(pts)
    uv0, z0 = cam.project(pts)
    assert torch.equal(uv, uv0) and torch.equal(z, z0)
    depth = torch.full((1, 424, 512), 3.0)
    p1, m1 = scripted.backproject(depth)
    p0, m0 = cam.backproject(depth)
    assert torch.equal(p1, p0) and torch.equal(m1, m0)
    fn = torch.jit.script(project_points)
    assert torch.equal(fn(pts, 365.5, 365.5, 255.5, 211.5)[0], uv0)
    torch.jit.script(backproject_depth)
    torch.jit.script(pixel_rays)


def test_projection_matches_field_of_view():
    # Kinect v2 depth: about 70.6 x 60 degrees.
    cam = Camera.kinect_v2()
    hfov = 2 * math.degrees(math.atan(cam.width / 2 / cam.fx))
    vfov = 2 * math.degrees(math.atan(cam.height / 2 / cam.fy))
    assert hfov == pytest.approx(70.0, abs=1.0) and vfov == pytest.approx(60.2, abs=1.0)
