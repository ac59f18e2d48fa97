"""Tests for cascade_torch.noise: the Kinect v2 axial model on planes, switches, invariants."""

import math

import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.camera.pinhole import Camera
from cascade_torch.render.noise import KinectNoise, axial_sigma, incidence_cosine
from cascade_torch.render.raster import render
from cascade_torch.skeleton.definition import Skeleton

CAM = Camera.kinect_v2()
# Planes are rendered by a small camera with the Kinect's angular resolution: the noise
# model does not depend on the image size, and the tests stay fast.
PCAM = Camera(width=128, height=96, fx=365.5, fy=365.5, cx=63.5, cy=47.5)
ONLY_AXIAL = dict(lateral=False, flying=False, dropout=False, quantize=False)


def plane(z0: float, tilt_deg: float, frames: int = 1) -> torch.Tensor:
    """Depth seen by PCAM of a plane through (0, 0, z0) turned by `tilt_deg` about the y axis."""
    x = (torch.arange(PCAM.width, dtype=torch.float64) - PCAM.cx) / PCAM.fx
    den = 1.0 - x * math.tan(math.radians(tilt_deg))
    z = torch.where(den > 0.05, z0 / den.clamp_min(0.05), torch.full_like(den, BACKGROUND))
    z = torch.where(z <= PCAM.far, z, torch.full_like(z, BACKGROUND))
    return z.to(torch.float32).view(1, 1, -1).expand(frames, PCAM.height, -1).contiguous()


def patch(t: torch.Tensor, half: int = 24) -> torch.Tensor:
    v, u = int(PCAM.cy), int(PCAM.cx)
    return t[:, v - half:v + half, u - half:u + half]


def rays():
    x = ((torch.arange(PCAM.width) - PCAM.cx) / PCAM.fx).view(1, 1, -1)
    y = ((torch.arange(PCAM.height) - PCAM.cy) / PCAM.fy).view(1, -1, 1)
    return x, y


def fg_labels(depth: torch.Tensor) -> torch.Tensor:
    return (depth < BACKGROUND).to(torch.uint8)


def test_axial_model_values():
    z = torch.tensor([1.0, 2.0, 3.0])
    assert torch.allclose(axial_sigma(z, torch.zeros(3)), torch.tensor([1.3e-3, 1.7e-3, 2.7e-3]), atol=1e-9)
    # At 60 deg the angle term is 0.1 mm * z^1.5 * 4.
    s = axial_sigma(torch.tensor([2.0]), torch.tensor([math.radians(60.0)]))
    assert float(s) == pytest.approx((1.7 + 0.4 * 2.0 ** 1.5) * 1e-3, rel=1e-5)


def test_incidence_from_depth():
    x, y = rays()
    flat = plane(2.0, 0.0)
    cos = incidence_cosine(flat, x, y, PCAM.fx, PCAM.fy)
    ray = torch.sqrt(x * x + y * y + 1)
    assert torch.allclose(cos, (1.0 / ray).expand_as(cos), atol=1e-5)  # normal = optical axis
    for tilt in (30.0, 60.0):
        c = incidence_cosine(plane(2.0, tilt), x, y, PCAM.fx, PCAM.fy)
        v, u = int(PCAM.cy), int(PCAM.cx)
        assert math.degrees(math.acos(float(c[0, v, u]))) == pytest.approx(tilt, abs=0.5)


@pytest.mark.parametrize("z0", [1.0, 2.0, 3.0])
def test_axial_std_on_a_flat_patch(z0):
    clean = plane(z0, 0.0, frames=4)
    g = torch.Generator().manual_seed(int(z0 * 10))
    noisy, _ = KinectNoise(**ONLY_AXIAL)(clean, fg_labels(clean), PCAM, g)
    measured = float(patch(noisy - clean).std())
    x, y = rays()
    theta = torch.acos(patch(incidence_cosine(clean, x, y, PCAM.fx, PCAM.fy)))
    model = float(axial_sigma(patch(clean), theta).pow(2).mean().sqrt())
    assert measured == pytest.approx(model, rel=0.15)
    assert model == pytest.approx(float(axial_sigma(torch.tensor(z0), torch.tensor(0.0))), rel=0.02)
    # With 1 mm quantisation the spread adds about 1/12 mm^2 of variance.
    q, _ = KinectNoise(lateral=False, flying=False, dropout=False)(clean, fg_labels(clean), PCAM,
                                                                   torch.Generator().manual_seed(1))
    assert float(patch(q - clean).std()) == pytest.approx(math.sqrt(model ** 2 + 1e-6 / 12), rel=0.15)
    mm = patch(q).double() * 1000
    assert torch.allclose(mm, mm.round(), atol=1e-3)


def test_axial_std_grows_with_incidence():
    clean = plane(2.0, 60.0, frames=4)
    noisy, _ = KinectNoise(**ONLY_AXIAL)(clean, fg_labels(clean), PCAM, torch.Generator().manual_seed(3))
    # Along a row of the tilted plane depth varies; compare the residual with the model pixelwise.
    res = patch(noisy - clean, 12)
    model = axial_sigma(patch(clean, 12), torch.full_like(res, math.radians(60.0)))
    assert float((res / model).std()) == pytest.approx(1.0, rel=0.15)
    assert float(res.std()) > 1.4 * float(axial_sigma(torch.tensor(2.0), torch.tensor(0.0)))


def test_grazing_dropout():
    nz = KinectNoise(axial=False, lateral=False, flying=False, quantize=False, edge_dropout_prob=0.0,
                     grazing_deg=(75.0, 85.0))
    fracs = {}
    for tilt in (30.0, 80.0, 88.0):
        clean = plane(2.0, tilt, frames=8)
        d, l = nz(clean, fg_labels(clean), PCAM, torch.Generator().manual_seed(0))
        kept = patch(d < BACKGROUND, 6)
        fracs[tilt] = float(kept.float().mean())
        assert torch.equal(l > 0, d < BACKGROUND)
    assert fracs[30.0] == 1.0 and fracs[88.0] == 0.0
    assert fracs[80.0] == pytest.approx(0.5, abs=0.12)


def _body(frames: int = 2):
    sk = Skeleton.default()
    bones = sk.default_bones()
    q = sk.a_pose().repeat(frames, 1)
    q[:, 2] = torch.linspace(2.0, 3.5, frames)
    q[:, 4] = torch.linspace(0.0, 1.2, frames)
    return render(q, bones, CAM)


def test_all_off_is_identity_and_seeding():
    depth, labels = _body()
    off = KinectNoise(axial=False, lateral=False, flying=False, dropout=False, quantize=False)
    d, l = off(depth, labels, CAM, torch.Generator().manual_seed(0))
    assert torch.equal(d, depth) and torch.equal(l, labels)
    nz = KinectNoise()
    a = nz(depth, labels, CAM, torch.Generator().manual_seed(4))
    b = nz(depth, labels, CAM, torch.Generator().manual_seed(4))
    c = nz(depth, labels, CAM, torch.Generator().manual_seed(5))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and not torch.equal(a[0], c[0])
    # Inputs are left alone unless inplace=True.
    d0 = depth.clone()
    nz(depth, labels, CAM, torch.Generator().manual_seed(4))
    assert torch.equal(depth, d0)
    nz(depth, labels, CAM, torch.Generator().manual_seed(4), inplace=True)
    assert torch.equal(depth, a[0])


def test_full_noise_invariants_on_a_body():
    depth, labels = _body(3)
    d, l = KinectNoise()(depth, labels, CAM, torch.Generator().manual_seed(2))
    fg = d < BACKGROUND
    assert torch.equal(l > 0, fg) and torch.all(d[~fg] == BACKGROUND)
    assert float(d[fg].min()) >= CAM.near and float(d[fg].max()) <= CAM.far
    mm = d[fg].double() * 1000
    assert torch.allclose(mm, mm.round(), atol=1e-3)
    # Silhouettes change, but the body keeps its size and the interior its depth.
    n0, n1 = int((depth < BACKGROUND).sum()), int(fg.sum())
    assert abs(n1 - n0) < 0.1 * n0 and n1 != n0
    both = fg & (depth < BACKGROUND)
    assert float((d - depth)[both].abs().median()) < 3e-3


def test_edge_effects_stay_at_edges():
    depth, labels = _body(2)
    band = 2
    only_edges = KinectNoise(axial=False, dropout=False, quantize=False, lateral_band=band, flying_prob=0.5)
    d, l = only_edges(depth, labels, CAM, torch.Generator().manual_seed(7))
    changed = (d != depth) | (l != labels)
    assert int(changed.sum()) > 100
    # Every changed pixel lies within the band of a depth discontinuity of the clean image.
    fg = depth < BACKGROUND
    pad = torch.nn.functional.pad(depth.unsqueeze(1), (1, 1, 1, 1), mode="replicate").squeeze(1)
    far = torch.stack([pad[:, 1:-1, 2:], pad[:, 1:-1, :-2], pad[:, 2:, 1:-1], pad[:, :-2, 1:-1]]).amax(0)
    edge = fg & (far - depth > 0.05)
    near_edge = torch.nn.functional.max_pool2d(edge.float().unsqueeze(1), 2 * band + 1, 1, band).squeeze(1) > 0
    assert not bool((changed & ~near_edge).any())
    # Flying pixels sit behind their surface, never in front of the near side.
    moved = (d < BACKGROUND) & (depth < BACKGROUND) & (l == labels) & (d > depth + 1e-4)
    assert int(moved.sum()) > 20


@pytest.mark.parametrize("kwargs", [dict(axial_scale=-1.0), dict(lateral_band=20), dict(flying_prob=1.5),
                                    dict(grazing_deg=(80.0, 70.0)), dict(quantum=0.0), dict(grazing_deg=3)])
def test_bad_config_raises(kwargs):
    with pytest.raises(ValueError):
        KinectNoise(**kwargs)


def test_hydra_kwargs_and_shape_check():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    nz = instantiate(OmegaConf.create({"_target_": "cascade_torch.render.noise.KinectNoise", "lateral": False,
                                       "grazing_deg": [70, 80], "lateral_sigma_px": 1.0}))
    assert isinstance(nz, KinectNoise) and not nz.lateral
    with pytest.raises(ValueError, match=r"\(B, H, W\)"):
        nz(torch.zeros(4, 4), torch.zeros(4, 4, dtype=torch.uint8), CAM)
