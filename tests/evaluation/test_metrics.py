"""Tests of cascade_torch.metrics on cases with known answers."""

import pytest
import torch

from cascade_torch.evaluation.metrics import METRIC_KEYS, accuracy_curve, group_errors_cm, per_frame_errors, pose_metrics
from cascade_torch.skeleton.definition import Skeleton


@pytest.fixture(scope="module")
def skel():
    return Skeleton.default()


def _gt(skel, n=4):
    q = skel.a_pose().expand(n, -1).clone()
    q[:, 2] = 2.5
    q[:, 6:] += 0.2 * torch.randn(n, 32, generator=torch.Generator().manual_seed(0))
    return q, skel.joints(q, skel.default_bones())


def test_translation_error(skel):
    _, gt = _gt(skel)
    pred = gt + torch.tensor([0.03, 0.0, 0.0])
    pred[1] += torch.tensor([0.0, 0.04, 0.0])  # frame 1: 5 cm
    m = pose_metrics(pred, gt, skel)
    assert set(m) == set(METRIC_KEYS)
    assert m["mean_joint_error_cm"] == pytest.approx((3 * 3 + 5) / 4, rel=1e-5)
    assert m["per_joint_rmse_cm"]["lhand"] == pytest.approx(((3 * 9 + 25) / 4) ** 0.5, rel=1e-5)
    assert m["frac_under_4cm"] == pytest.approx(0.75) and m["frac_under_6cm"] == 1.0
    assert m["bone_length_error_cm"] == pytest.approx(0.0, abs=1e-4)  # a shift keeps bone lengths
    assert m["n_frames"] == 4
    assert list(m["per_joint_rmse_cm"]) == skel.joint_names


def test_bone_length_error_of_scaled_skeleton(skel):
    _, gt = _gt(skel, 2)
    root = gt[:, :1]
    pred = root + 1.1 * (gt - root)  # every bone 10 % longer
    m = pose_metrics(pred, gt, skel)
    child = torch.nonzero(skel.parents >= 0).flatten()
    true = (gt[:, child] - gt[:, skel.parents[child]]).norm(dim=-1)
    assert m["bone_length_error_cm"] == pytest.approx(float(0.1 * true.mean() * 100), rel=1e-4)


def test_bone_length_from_q_is_exact(skel):
    q, gt = _gt(skel, 3)
    q2 = q.clone()
    q2[:, 6:] += 0.1
    pred = skel.joints(q2, skel.default_bones())
    m = pose_metrics(pred, gt, skel, pred_q=q2, bones=skel.default_bones())
    assert m["bone_length_error_cm"] < 1e-4
    assert m["mean_joint_error_cm"] > 1.0
    with pytest.raises(ValueError, match="bones"):
        pose_metrics(pred, gt, skel, pred_q=q2)
    # joints that do not come from pred_q (joint-position regression): measured as they are
    root = gt[:, :1]
    stretched = root + 1.1 * (gt - root)
    m2 = pose_metrics(stretched, gt, skel, pred_q=q, bones=skel.default_bones())
    assert m2["bone_length_error_cm"] > 1.0


def test_shapes_are_checked(skel):
    _, gt = _gt(skel, 2)
    with pytest.raises(ValueError, match="pred_joints"):
        pose_metrics(gt[:, :5], gt, skel)
    with pytest.raises(ValueError, match="frames"):
        pose_metrics(gt[:1], gt, skel)


def test_accuracy_curve():
    e = torch.tensor([1.0, 2.0, 3.0, 10.0])
    assert accuracy_curve(e, [0.5, 2.5, 4.0, 100.0]).tolist() == [0.0, 0.5, 0.75, 1.0]
    with pytest.raises(ValueError):
        accuracy_curve(torch.zeros(0), [1.0])


def test_group_errors(skel):
    _, gt = _gt(skel, 2)
    pred = gt.clone()
    la = skel.joint_names.index("lhand")
    pred[:, la] += torch.tensor([0.0, 0.0, 0.06])
    g = group_errors_cm(pred, gt, skel)
    assert g["right_arm"] == 0.0 and g["left_arm"] > 0.0
    assert per_frame_errors(pred, gt).shape == (2,)


def test_bone_length_error_against_the_bones_the_model_was_given():
    from cascade_torch.evaluation.metrics import pose_metrics
    from cascade_torch.skeleton.body import BodySampler
    from cascade_torch.skeleton.definition import Skeleton

    sk = Skeleton.default()
    true_b, given = BodySampler(seed=1).sample(4), BodySampler(seed=2).sample(4)
    q = torch.randn(4, 38) * 0.2
    gt = sk.joints(q.double(), true_b.double()).float()
    pred = sk.joints(q.double(), given.double()).float()
    vs_truth = pose_metrics(pred, gt, sk, pred_q=q, bones=given)["bone_length_error_cm"]
    vs_given = pose_metrics(pred, gt, sk, pred_q=q, bones=given, ref_bones=given)["bone_length_error_cm"]
    # the prediction keeps the given (estimated) bones exactly; against the truth it is off
    assert vs_given < 1e-9 < 0.1 < vs_truth
