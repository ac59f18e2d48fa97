"""Partial views: frames cut by an image border, lower bodies out of view."""

import torch

from cascade_torch import BACKGROUND
from cascade_torch.camera.pinhole import Camera
from cascade_torch.render.raster import render
from cascade_torch.render.truncate import blank_below, truncate_views
from cascade_torch.skeleton.definition import Skeleton


def _frames(n=16):
    sk = Skeleton.default()
    cam = Camera(256, 212, 182.75, 182.75, 127.5, 105.5)
    q = sk.a_pose().expand(n, -1).clone()
    q[:, 0] = torch.linspace(-0.3, 0.3, n)
    q[:, 1] = 0.2
    q[:, 2] = torch.linspace(2.8, 3.6, n)
    bones = sk.default_bones().expand(n, -1)
    depth, labels = render(q, bones, cam)
    return sk, cam, depth, labels, sk.joints(q.double(), bones.double())


def test_truncate_views_off_all_and_deterministic():
    sk, cam, depth, labels, J = _frames()
    n = sk.joint_names
    args = (n.index("upperback"), [n.index("ltibia"), n.index("rtibia")])
    d0, l0 = truncate_views(depth, labels, J, cam, 0.0, torch.Generator().manual_seed(1), *args)
    assert torch.equal(d0, depth) and torch.equal(l0, labels)
    d1, l1 = truncate_views(depth, labels, J, cam, 1.0, torch.Generator().manual_seed(1), *args)
    d2, _ = truncate_views(depth, labels, J, cam, 1.0, torch.Generator().manual_seed(1), *args)
    assert torch.equal(d1, d2)
    person = depth < 50
    lost = (person & (d1 >= 50)).flatten(1).sum(1)
    assert bool((lost > 0).all())  # every frame loses some of the person
    assert torch.equal(l1 > 0, (d1 < 50) & (labels > 0))  # labels 0 exactly where depth is background
    assert bool(((d1 == depth) | (d1 == BACKGROUND)).all())


def test_blank_below_removes_the_rows_from_the_pelvis_down():
    sk, cam, depth, labels, J = _frames(4)
    root = J[:, sk.joint_names.index("root")]
    rows = torch.ceil(cam.fy * root[:, 1] / root[:, 2] + cam.cy).long()
    d, lab = blank_below(depth, labels, rows)
    for i in range(4):
        r = int(rows[i])
        assert bool((d[i, r:] == BACKGROUND).all()) and bool((lab[i, r:] == 0).all())
        assert torch.equal(d[i, :r], depth[i, :r])
