"""ops.foreground: selection, back-projection and mean shift against plain references; all script."""

import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.ops import foreground
from cascade_torch.ops.foreground import (evenly_spaced_ranks, foreground_points, grid_rays, is_foreground,
                                          mean_shift, mean_shift_cm, pixel_rays, select_foreground)

INTR = torch.tensor([40.0, 41.0, 23.5, 17.0])


def _frames(B: int, H: int, W: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.full((B, H, W), BACKGROUND)
    for b in range(B):
        y0, x0 = int(torch.randint(0, H // 2, (1,), generator=g)), int(torch.randint(0, W // 2, (1,), generator=g))
        d[b, y0: y0 + H // 3, x0: x0 + W // 4] = 1.5 + torch.rand(H // 3, W // 4, generator=g)
    d[0, 0, 0] = float("nan")
    d[0, 1, 1] = -1.0
    d[-1] = BACKGROUND  # an empty frame
    return d


def test_is_foreground():
    d = torch.tensor([float("nan"), -1.0, 0.0, 0.5, 49.9, 50.0, BACKGROUND, float("inf")])
    assert is_foreground(d).tolist() == [False, False, False, True, True, False, False, False]
    assert is_foreground(d, BACKGROUND).tolist() == [False, False, False, True, True, True, False, False]


def _reference_select(fg, n, repeat):
    out, counts = [], []
    for row in fg.tolist():
        idx = [i for i, f in enumerate(row) if f]
        c = len(idx)
        ranks = [((2 * i + 1) * c) // (2 * n) if (repeat or c > n) else i for i in range(n)]
        out.append([idx[t] if t < c else len(row) - 1 for t in ranks])
        counts.append(c)
    return torch.tensor(out), torch.tensor(counts)


@pytest.mark.parametrize("repeat", [True, False])
def test_select_foreground_matches_reference(repeat):
    g = torch.Generator().manual_seed(0)
    fg = torch.rand(5, 40, generator=g) < torch.tensor([0.0, 0.05, 0.3, 0.9, 1.0]).unsqueeze(1)
    for n in (1, 7, 40, 64):
        pos, count = select_foreground(fg, n, repeat)
        ref_pos, ref_count = _reference_select(fg, n, repeat)
        assert torch.equal(count, ref_count)
        keep = (ref_count.unsqueeze(1) > 0).expand(5, n)
        if not repeat:
            keep = keep & (torch.arange(n).unsqueeze(0) < ref_count.unsqueeze(1))
        assert torch.equal(pos[keep], ref_pos[keep])
    ranks = evenly_spaced_ranks(torch.tensor([0, 3, 10, 25]), 10, repeat)
    assert ranks[2].tolist() == list(range(10)) and ranks[3].tolist() == [(2 * i + 1) * 25 // 20 for i in range(10)]
    assert ranks[1].tolist() == ([(2 * i + 1) * 3 // 20 for i in range(10)] if repeat else list(range(10)))


def test_pixel_rays_back_project_float64():
    intr = INTR.double()
    u = torch.tensor([0.0, 10.0, 47.0], dtype=torch.float64)
    v = torch.tensor([0.0, 5.0, 33.0], dtype=torch.float64)
    z = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    rx, ry = pixel_rays(u, v, intr)
    # projecting the back-projected point gives the pixel back
    assert torch.allclose(intr[0] * rx * z / z + intr[2], u, atol=1e-12)
    assert torch.allclose(intr[1] * ry * z / z + intr[3], v, atol=1e-12)
    rays = grid_rays(intr, 9, 10, 4)
    assert rays.shape == (2, 3 * 3)
    assert torch.equal(rays[0, 4], pixel_rays(torch.tensor(4.0, dtype=torch.float64), torch.tensor(4.0, dtype=torch.float64), intr)[0])


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_foreground_points_match_plain_selection(stride):
    d = _frames(4, 35, 48, stride)
    pts, cnt = foreground_points(d, grid_rays(INTR, 35, 48, stride), stride, 50)
    g = d[:, ::stride, ::stride]
    Wg = g.shape[2]
    pos, count = select_foreground(is_foreground(g.reshape(4, -1)), 50)
    assert torch.equal(cnt, count) and int(count[-1]) == 0
    z = torch.where((count > 0).unsqueeze(1), g.reshape(4, -1).gather(1, pos), torch.zeros(1))
    rx, ry = pixel_rays((pos % Wg).float() * stride, (pos // Wg).float() * stride, INTR)
    ref = torch.stack([rx * z, ry * z, z, torch.ones_like(z)], 1)
    assert pts.shape == (4, 4, 50) and torch.equal(pts, ref)


def _mean_shift_reference(points, h, iters):
    out = []
    for P in points.double():
        m = P.median(0).values  # the lower median, as torch.median
        for _ in range(iters):
            w = torch.exp(-0.5 * ((P - m) ** 2).sum(1) / (h * h))
            m = (w.unsqueeze(1) * P).sum(0) / w.sum()
        out.append(m)
    return torch.stack(out)


@pytest.mark.parametrize("B", [3, 12])  # few frames and many take different code paths
def test_mean_shift_matches_plain_iteration_float64(B):
    g = torch.Generator().manual_seed(B)
    pts = torch.randn(B, 60, 3, generator=g, dtype=torch.float64) * 0.2
    pts[:, :20] += 0.5
    got = mean_shift(pts, 0.15, 8)
    assert got.dtype == torch.float64
    assert torch.allclose(got, _mean_shift_reference(pts, 0.15, 8), atol=1e-9)
    pt4 = torch.cat([pts.transpose(1, 2), torch.ones(B, 1, 60, dtype=torch.float64)], 1)
    assert torch.equal(mean_shift_cm(pt4, 0.15, 8), got)


@pytest.mark.parametrize("name", ["is_foreground", "evenly_spaced_ranks", "select_foreground", "pixel_rays",
                                  "grid_rays", "foreground_points", "mean_shift", "mean_shift_cm"])
def test_kernels_script(name):
    d = _frames(3, 35, 48, 0)
    rays = grid_rays(INTR, 35, 48, 2)
    pts4, cnt = foreground_points(d, rays, 2, 32)
    fg = is_foreground(d.view(3, -1))
    args = {
        "is_foreground": (d, 50.0),
        "evenly_spaced_ranks": (cnt, 32, False),
        "select_foreground": (fg, 32, True),
        "pixel_rays": (torch.arange(5.0), torch.arange(5.0), INTR),
        "grid_rays": (INTR, 35, 48, 2),
        "foreground_points": (d, rays, 2, 32),
        "mean_shift": (pts4[:, :3].transpose(1, 2), 0.15, 5),
        "mean_shift_cm": (pts4, 0.15, 5),
    }[name]
    fn = getattr(foreground, name)
    eager, scripted = fn(*args), torch.jit.script(fn)(*args)
    for a, b in zip(eager if isinstance(eager, tuple) else (eager,), scripted if isinstance(scripted, tuple) else (scripted,)):
        assert torch.equal(a, b)
