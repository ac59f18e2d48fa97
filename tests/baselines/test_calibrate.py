"""Tests of the §3 automatic subject calibration."""

import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.baselines.body_parts import BodyPartPoseEstimator, fit_part_classifier
from cascade_torch.skeleton.body import BodyModel, BodySampler
from cascade_torch.baselines.calibrate import (
    CalibrationError,
    bones_from_height,
    bones_from_joints,
    calibrate,
    calibrate_from_height,
    default_height,
    fit_height_model,
    fit_length_model,
    foreground_height,
    length_coefficients,
    length_errors_cm,
    tpose_frames,
)
from cascade_torch.camera.pinhole import Camera
from cascade_torch.skeleton.definition import LENGTH_NAMES, Skeleton, tpose_poses

NL = len(LENGTH_NAMES)


def test_length_coefficients_follow_the_skeleton():
    c = length_coefficients(Skeleton.default())
    # pelvis: hip to hip = 2 pelvis; clavicle: shoulder to shoulder = 2 (0.15 + 1) clavicle
    assert c[0].item() == pytest.approx(2.0) and c[4].item() == pytest.approx(2.3)
    others = torch.cat([c[1:4], c[5:]])
    assert torch.allclose(others, torch.ones_like(others))


def test_bones_from_true_joints():
    sk = Skeleton.default()
    bones = BodySampler(seed=3).sample(5)
    for jitter, tol in ((0.0, 1e-5), (3.0, 2e-3)):
        q = tpose_poses(5, torch.Generator().manual_seed(1), jitter_deg=jitter)
        J = sk.joints(q.double(), bones.double())
        for i in range(5):
            est = bones_from_joints(J[i], sk)
            # exact without jitter; with it only the shoulder span (clavicle angles) moves
            assert torch.allclose(est[:NL], bones[i, :NL], atol=tol), (jitter, (est[:NL] - bones[i, :NL]).abs().max())
    # with the height given the lengths stay exact and the radii scale with it
    q = tpose_poses(1, jitter_deg=0.0)
    J = sk.joints(q.double(), bones[:1].double())[0]
    h = float(BodyModel(sk).height(bones[:1].double())[0])
    est = bones_from_joints(J, sk, height=h)
    assert torch.allclose(est[:NL], bones[0, :NL], atol=1e-5)
    assert torch.allclose(est[NL:], sk.default_bones()[NL:] * h / default_height(sk), atol=1e-6)


def test_median_over_frames_ignores_a_bad_frame():
    sk = Skeleton.default()
    b = sk.default_bones()
    J = sk.joints(tpose_poses(3, jitter_deg=0.0).double(), b.double())
    J[2] += torch.randn(J[2].shape, generator=torch.Generator().manual_seed(0)) * 0.2
    assert torch.allclose(bones_from_joints(J, sk)[:NL], b[:NL], atol=1e-5)


@pytest.fixture(scope="module")
def tpose_model():
    sk, cam = Skeleton.default(), Camera.kinect_v2()
    tr = tpose_frames(12, seed=21)
    clf = fit_part_classifier(tr["depth"], tr["labels"], n_per_image=300, n_features=120, n_trees=4, max_depth=16,
                              seed=1)
    est = BodyPartPoseEstimator(clf, cam, sk, n_points=768, smooth_sources=256, max_votes=192)
    fitted = est.fit_offsets(tr["depth"], tr["joints"])
    model = fit_length_model(est, tr["depth"], tr["bones"], sk, cam, joints=fitted["joints"])
    assert torch.allclose(fitted["joints"][:2], est(tr["depth"][:2]))
    return sk, cam, est, model


def test_foreground_height_of_rendered_tposes():
    cam = Camera.kinect_v2()
    te = tpose_frames(4, seed=33)
    h = foreground_height(te["depth"], cam)
    true = BodyModel().height(te["bones"].double()).float()
    # the lowest visible point lies a little above the sole and the head top is sampled at
    # the pixel pitch (~1 cm at 3.5 m): a short bias of 0-4 cm is expected
    assert bool(((true - h) > -0.01).all()) and bool(((true - h) < 0.05).all()), (true - h).tolist()


def test_calibration_recovers_bone_lengths_of_rendered_tposes(tpose_model):
    sk, cam, est, model = tpose_model
    short = tpose_frames(1, seed=41, sampler=BodySampler(height=(1.52, 1.52), seed=5))
    tall = tpose_frames(1, seed=42, sampler=BodySampler(height=(1.93, 1.93), seed=6))
    for te in (short, tall):
        truth = te["bones"][0]
        got = calibrate(te["depth"][0], cam, est, sk, model=model)
        err = length_errors_cm(got, truth)
        base = length_errors_cm(sk.default_bones(), truth)
        # Tolerance: the height alone predicts each length to the +-5 % spread of body
        # proportions (~2.5 % of a length, ~0.6 cm on average); a 12-frame forest adds
        # noise, so 1.2 cm mean and 4 cm worst; the default bones are 2-3 cm off for
        # these short and tall subjects. Radii only follow the height (girth varies by
        # +-20 % on its own), so they get a loose bound only.
        assert err["length_error_cm"] < 1.2 and err["max_length_error_cm"] < 4.0, err
        assert err["length_error_cm"] < 0.6 * base["length_error_cm"], (err, base)
        assert err["radius_error_cm"] < 2.0, err
        # the joint-distance measurement alone (no height) is noisier but still sane
        raw = length_errors_cm(bones_from_joints(est(te["depth"]), sk), truth)
        assert raw["length_error_cm"] < 4.0, raw
    # deterministic
    assert torch.equal(got, calibrate(tall["depth"], cam, est, sk, model=model))


def test_calibration_validation(tpose_model):
    sk, cam, est, model = tpose_model
    with pytest.raises(CalibrationError, match="camera"):
        calibrate(torch.ones(212, 256), Camera(256, 212, 182.75, 182.75, 127.5, 105.5), est, sk)
    with pytest.raises(CalibrationError, match="no foreground"):
        calibrate(torch.full((cam.height, cam.width), BACKGROUND), cam, est, sk)
    with pytest.raises(CalibrationError, match="depth_tpose"):
        calibrate(torch.ones(3, 4, 5, 6), cam, est, sk)
    with pytest.raises(CalibrationError, match="height"):
        bones_from_joints(torch.zeros(len(sk.joint_names), 3), sk, model=model)
    with pytest.raises(CalibrationError, match="joints"):
        bones_from_joints(torch.zeros(5, 3), sk)


def test_tpose_frames_are_seeded():
    a, b = tpose_frames(2, seed=7), tpose_frames(2, seed=7)
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["bones"], b["bones"])
    assert not torch.equal(a["depth"], tpose_frames(2, seed=8)["depth"])


def test_fit_height_model_recovers_a_linear_body():
    sk = Skeleton.default()
    h = torch.linspace(1.4, 1.9, 9, dtype=torch.float64)
    a, b = torch.rand(24, dtype=torch.float64) * 0.2, torch.rand(24, dtype=torch.float64) * 0.05
    bones = h.unsqueeze(1) * a + b
    m = fit_height_model(h, bones.float())
    assert m.shape == (24, 2) and torch.allclose(m[:, 0].double(), a, atol=1e-4)
    assert torch.allclose(bones_from_height(h, sk, m).double(), bones, atol=1e-5)
    # without a model: the default body scaled by height / default height
    got = bones_from_height(torch.tensor([default_height(sk)]), sk)
    assert torch.allclose(got[0], sk.default_bones(), atol=1e-6)
    with pytest.raises(CalibrationError, match="at least 2 subjects"):
        fit_height_model(h[:1], bones[:1].float())
    with pytest.raises(CalibrationError, match="positive and finite"):
        fit_height_model(torch.tensor([1.5, float("nan")]), bones[:2].float())
    with pytest.raises(CalibrationError, match=r"height model must be \(24, 2\)"):
        bones_from_height(h, sk, m[:3])


def test_height_calibration_of_new_bodies_from_rendered_t_poses():
    sk = Skeleton.default()
    cam = Camera.kinect_v2()
    tr = tpose_frames(24, seed=51, camera=cam)
    te = tpose_frames(6, seed=52, camera=cam)
    m = fit_height_model(foreground_height(tr["depth"], cam), tr["bones"])
    got = torch.stack([calibrate_from_height(te["depth"][i], cam, sk, m)[0] for i in range(6)])
    raw = torch.stack([calibrate_from_height(te["depth"][i], cam, sk)[0] for i in range(6)])
    e, e_raw = length_errors_cm(got, te["bones"]), length_errors_cm(raw, te["bones"])
    default = length_errors_cm(sk.default_bones().expand(6, -1), te["bones"])
    # the fitted model removes the measured height's bias; both beat the default body
    assert e["length_error_cm"] < 1.0 and e["length_error_cm"] < e_raw["length_error_cm"] < default["length_error_cm"]
    bones, h = calibrate_from_height(te["depth"][:2], cam, sk, m)
    assert 1.3 < h < 2.0 and bones.shape == (24,)
    with pytest.raises(CalibrationError, match="must be"):
        calibrate_from_height(te["depth"][:, :10], cam, sk)
    with pytest.raises(CalibrationError, match="no foreground"):
        calibrate_from_height(torch.full((cam.height, cam.width), BACKGROUND), cam, sk)
