"""ops.probes: the probe kernels against float64 references, both projections agree, all script."""

import math

import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.ops import probes
from cascade_torch.ops.probes import (anchor_rows, combine_probes, features_from_image, gather_depth, probe_matrix,
                                      probe_offsets, probe_points, project_folded, project_probes, read_image,
                                      relative_depth, transform_probes)

H, W = 24, 32
FX, FY, CX, CY = 30.0, 31.0, 15.5, 11.5


def _rotations(n: int, g: torch.Generator) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, generator=g, dtype=torch.float64))
    return q


def _problem(B: int = 3, J: int = 5, F: int = 7, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    R = _rotations(B * J, g).view(B, J, 3, 3)
    p = torch.randn(B, J, 3, generator=g, dtype=torch.float64) * 0.3
    p[..., 2] += 2.0
    ja = torch.randint(1, J, (F,), generator=g)  # joint 0 never anchors: anchors are a subset
    jb = torch.randint(1, J, (F,), generator=g)
    oa = torch.randn(F, 3, generator=g) * 0.2
    ob = torch.randn(F, 3, generator=g) * 0.2
    return R, p, ja, jb, oa, ob


def test_probe_points_equal_rigid_offsets_float64():
    R, p, ja, jb, oa, ob = _problem()
    anchors, A = probe_matrix(ja, jb, oa, ob)
    assert anchors.tolist() == sorted(set(ja.tolist()) | set(jb.tolist()))
    X = probe_points(R, p, anchors, A.double())
    joints, off = torch.cat([ja, jb]), torch.cat([oa, ob]).double()
    ref = p[:, joints] + torch.einsum("bpij,pj->bpi", R[:, joints], off)  # (B, P, 3)
    assert X.shape == (3, 3, 2 * len(ja))
    assert torch.allclose(X.permute(1, 2, 0), ref, atol=1e-12, rtol=0)


def test_probe_offsets_layout():
    slot = torch.tensor([1, 0, 1])
    off = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    A = probe_offsets(slot, off, 2).view(2, 4, 3)
    assert A[1, :, 0].tolist() == [1.0, 2.0, 3.0, 1.0] and A[0, :, 0].tolist() == [0.0] * 4
    assert A[0, :, 1].tolist() == [4.0, 5.0, 6.0, 1.0] and A[1, :, 2].tolist() == [7.0, 8.0, 9.0, 1.0]


def test_anchor_rows_and_transform_probes_are_the_camera_product():
    R, p, ja, jb, oa, ob = _problem(B=2)
    anchors, A = probe_matrix(ja, jb, oa, ob)
    M = anchor_rows(R, p, anchors)
    assert M.shape == (3 * 2, 4 * anchors.numel())
    assert torch.equal(transform_probes(M, A.double()).view(3, 2, -1), probe_points(R, p, anchors, A.double()))


def _camera_points(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    X = torch.empty(3, 2, n, dtype=torch.float64)
    X[2] = 1.0 + 2.0 * torch.rand(2, n, generator=g, dtype=torch.float64)
    X[0] = (torch.rand(2, n, generator=g, dtype=torch.float64) * 1.6 - 0.8) * X[2] * (W / FX)
    X[1] = (torch.rand(2, n, generator=g, dtype=torch.float64) * 1.6 - 0.8) * X[2] * (H / FY)
    X[2, 0, :5] = -1.0  # behind the camera
    X[0, 0, :5] = 0.3
    return X


def test_folded_projection_equals_intrinsics_projection_float64():
    X = _camera_points(400, 1)
    intr = torch.tensor([FX, FY, CX, CY], dtype=torch.float64)
    u, v, inside = project_probes(X, intr, H, W)
    K = torch.tensor([[FX, 0.0, CX + 0.5], [0.0, FY, CY + 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    uvw = torch.einsum("ij,jbp->ibp", K, X)
    index, inside_f = project_folded(uvw, H, W)
    assert inside.sum() > 100 and (~inside).sum() > 20
    assert torch.equal(inside_f, inside)
    assert torch.equal(index[inside], (v * W + u)[inside])
    assert int(index.min()) >= 0 and int(index.max()) < H * W


def test_project_probes_matches_python_floor():
    X = _camera_points(50, 2)
    u, v, inside = project_probes(X, torch.tensor([FX, FY, CX, CY], dtype=torch.float64), H, W)
    for b in range(2):
        for k in range(50):
            x, y, z = (float(X[c, b, k]) for c in range(3))
            ok = z > 1e-6
            if ok:
                uu, vv = math.floor(FX * x / z + CX + 0.5), math.floor(FY * y / z + CY + 0.5)
                ok = 0 <= uu < W and 0 <= vv < H
            assert bool(inside[b, k]) == ok
            if ok:
                assert (int(u[b, k]), int(v[b, k])) == (uu, vv)


def test_gather_and_read_image():
    g = torch.Generator().manual_seed(3)
    depth = torch.rand(2, H, W, generator=g, dtype=torch.float64)
    u = torch.randint(W, (2, 9), generator=g)
    v = torch.randint(H, (2, 9), generator=g)
    inside = torch.rand(2, 9, generator=g) < 0.7
    d = read_image(depth, u, v, inside)
    for b in range(2):
        for k in range(9):
            assert float(d[b, k]) == (float(depth[b, v[b, k], u[b, k]]) if inside[b, k] else BACKGROUND)
    assert torch.equal(gather_depth(depth.view(2, -1), v * W + u, inside, -1.0)[~inside],
                       torch.full((int((~inside).sum()),), -1.0, dtype=torch.float64))


def test_combine_probes_modes_float64():
    g = torch.Generator().manual_seed(4)
    d = torch.rand(3, 8, generator=g, dtype=torch.float64) * 4
    z = torch.rand(3, 8, generator=g, dtype=torch.float64) * 4
    assert torch.equal(combine_probes(d, z, 0, 0.3), d[:, :4] - d[:, 4:])
    r = torch.clamp(d - z, -0.3, 0.3)
    assert torch.equal(relative_depth(d, z, 0.3), r)
    assert torch.equal(combine_probes(d, z, 1, 0.3), r[:, :4] - r[:, 4:])


def test_features_from_image_float64_reference():
    R, p, ja, jb, oa, ob = _problem(B=2, F=30, seed=5)
    g = torch.Generator().manual_seed(6)
    depth = 1.5 + torch.rand(2, H, W, generator=g, dtype=torch.float64)
    anchors, A = probe_matrix(ja, jb, oa, ob)
    intr = torch.tensor([FX, FY, CX, CY], dtype=torch.float64)
    got = features_from_image(depth, R, p, anchors, A.double(), intr, 1, 0.4)
    for b in range(2):
        for f in range(30):
            vals = []
            for j, off in ((ja[f], oa[f]), (jb[f], ob[f])):
                x = (p[b, j] + R[b, j] @ off.double()).tolist()
                d = BACKGROUND
                if x[2] > 1e-6:
                    uu, vv = math.floor(FX * x[0] / x[2] + CX + 0.5), math.floor(FY * x[1] / x[2] + CY + 0.5)
                    if 0 <= uu < W and 0 <= vv < H:
                        d = float(depth[b, vv, uu])
                vals.append(min(max(d - x[2], -0.4), 0.4))
            assert float(got[b, f]) == pytest.approx(vals[0] - vals[1], abs=1e-12)


@pytest.mark.parametrize("name", ["probe_offsets", "probe_matrix", "anchor_rows", "transform_probes", "probe_points",
                                  "project_probes", "project_folded", "gather_depth", "read_image", "relative_depth",
                                  "combine_probes", "features_from_image"])
def test_kernels_script(name):
    R, p, ja, jb, oa, ob = _problem(B=2, F=12, seed=7)
    R, p = R.float(), p.float()
    anchors, A = probe_matrix(ja, jb, oa, ob)
    depth = 1.5 + torch.rand(2, H, W, generator=torch.Generator().manual_seed(8))
    intr = torch.tensor([FX, FY, CX, CY])
    X = probe_points(R, p, anchors, A)
    u, v, inside = project_probes(X, intr, H, W)
    d = read_image(depth, u, v, inside)
    args = {
        "probe_offsets": (torch.tensor([0, 1, 1]), oa[:3], 2),
        "probe_matrix": (ja, jb, oa, ob),
        "anchor_rows": (R, p, anchors),
        "transform_probes": (anchor_rows(R, p, anchors), A),
        "probe_points": (R, p, anchors, A),
        "project_probes": (X, intr, H, W),
        "project_folded": (X.clone(), H, W),
        "gather_depth": (depth.view(2, -1), v * W + u, inside, 100.0),
        "read_image": (depth, u, v, inside),
        "relative_depth": (d, X[2], 0.3),
        "combine_probes": (d, X[2], 1, 0.3),
        "features_from_image": (depth, R, p, anchors, A, intr, 1, 0.3),
    }[name]
    fn = getattr(probes, name)
    eager, scripted = fn(*args), torch.jit.script(fn)(*args)
    for a, b in zip(eager if isinstance(eager, tuple) else (eager,), scripted if isinstance(scripted, tuple) else (scripted,)):
        assert torch.equal(a, b)
