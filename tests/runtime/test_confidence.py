"""Per-frame quality (depth agreement of the fitted body) and per-joint in_view."""

import numpy as np
import torch

from cascade_torch import BACKGROUND
from cascade_torch.render.truncate import blank_below
from cascade_torch.runtime.confidence import BodyAgreement, joints_in_view
from cascade_torch.skeleton.definition import Skeleton

CAM = {"width": 256, "height": 212, "fx": 182.75, "fy": 182.75, "cx": 127.5, "cy": 105.5, "near": 0.5, "far": 4.5}
LEGS = ["ltibia", "lfoot", "ltoes", "ltoes_end", "rtibia", "rfoot", "rtoes", "rtoes_end"]


def _pose(n=1):
    sk = Skeleton.default()
    q = sk.a_pose().expand(n, -1).clone()
    q[:, 1], q[:, 2] = 0.2, 3.0
    return sk, q


def test_quality_is_one_for_the_true_body_and_drops_with_the_error():
    sk, q = _pose(3)
    qa = BodyAgreement(CAM)
    obs = qa.render(q[:1])
    moved = q.clone()
    moved[1, 0] += 0.1  # 10 cm sideways
    moved[2, 0] += 0.4
    vals = qa(moved, np.repeat(obs, 3, 0))
    assert vals[0] == 1.0 and 0.0 < vals[2] < vals[1] < 0.9
    # nothing observed and no body in view: 0, not a division by zero
    away = q[:1].clone()
    away[0, 2] = -3.0
    assert qa(away, np.full((1, 212, 256), BACKGROUND, np.float32)) == [0.0]


def test_quality_does_not_count_a_body_hidden_behind_the_scene():
    sk, q = _pose()
    qa = BodyAgreement(CAM)
    obs = qa.render(q)[0]
    person = obs.copy()
    person[120:] = BACKGROUND  # a desk hides the lower body...
    scene = person.copy()
    scene[120:] = 2.0  # ...in front of it
    with_desk = qa(q, person[None], scene[None])[0]
    no_desk = qa(q, person[None], person[None])[0]
    assert with_desk == 1.0 and no_desk < 0.8


def test_no_leg_in_view_with_the_lower_body_blanked():
    sk, q = _pose()
    qa = BodyAgreement(CAM)
    depth = torch.from_numpy(qa.render(q))
    J = sk.joints(q.double(), sk.default_bones().double())[0]
    names = sk.joint_names
    parents = [int(v) for v in sk.parents.tolist()]
    full = joints_in_view(J.numpy(), depth[0].numpy(), CAM, parents)
    assert full.all()
    root = J[names.index("root")]
    row = torch.ceil(CAM["fy"] * root[1] / root[2] + CAM["cy"]).long().view(1)
    cut = blank_below(depth, torch.zeros_like(depth, dtype=torch.uint8), row)[0][0].numpy()
    upper = joints_in_view(J.numpy(), cut, CAM, parents)
    assert not upper[[names.index(n) for n in LEGS]].any()
    assert upper[[names.index(n) for n in ("head", "upperback", "lhumerus", "rhumerus")]].all()
    # outside the image or behind the camera: never in view
    far = J.numpy().copy()
    far[:, 0] += 10.0
    assert not joints_in_view(far, depth[0].numpy(), CAM).any()
    behind = J.numpy().copy()
    behind[:, 2] = -1.0
    assert not joints_in_view(behind, depth[0].numpy(), CAM).any()
