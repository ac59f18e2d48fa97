"""Tests of the Kinect-like baseline: features, pixel sampling, mean shift, forest, estimator."""

import numpy as np
import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.baselines.body_parts import (
    BodyPartPoseEstimator,
    BodyPartsError,
    PartClassifier,
    depth_features,
    evenly_spaced_foreground,
    fit_part_classifier,
    sample_offsets,
    sample_training_pixels,
    smooth_probabilities,
    synthetic_frames,
    weighted_mean_shift,
)
from cascade_torch.skeleton.body import N_PARTS
from cascade_torch.camera.pinhole import Camera
from cascade_torch.evaluation.metrics import pose_metrics
from cascade_torch.skeleton.definition import Skeleton

CLF = dict(n_per_image=300, n_features=120, n_trees=4, max_depth=16, seed=3)
EST = dict(n_points=768, smooth_sources=256, max_votes=192)


def _reference_feature(depth: np.ndarray, b: int, r: int, c: int, off: np.ndarray) -> np.ndarray:
    """Slow per-probe reference in float32 arithmetic (same rounding as the fast path)."""
    B, H, W = depth.shape
    d = np.float32(depth[b, r, c])
    inv = np.float32(1.0) / d
    out = []
    for f in range(off.shape[0]):
        vals = []
        for k in range(2):
            du = np.floor(np.float32(off[f, k, 0]) * inv + np.float32(0.5))
            dv = np.floor(np.float32(off[f, k, 1]) * inv + np.float32(0.5))
            cc, rr = c + int(du), r + int(dv)
            vals.append(np.float32(depth[b, rr, cc]) if 0 <= rr < H and 0 <= cc < W else np.float32(BACKGROUND))
        out.append(vals[0] - vals[1])
    return np.asarray(out, dtype=np.float32)


def test_features_match_slow_reference():
    g = torch.Generator().manual_seed(0)
    depth = 0.8 + 3.0 * torch.rand(3, 17, 23, generator=g)
    depth[torch.rand(3, 17, 23, generator=g) < 0.3] = BACKGROUND
    # radius 40 px m at ~1-4 m depth: probes of 10-50 px, many of them off the image
    off = sample_offsets(9, 40.0, 0.3, g)
    fg = (depth < BACKGROUND).nonzero()
    pick = fg[torch.randperm(fg.shape[0], generator=g)[:60]]
    fast = depth_features(depth, pick[:, 0], pick[:, 1], pick[:, 2], off, chunk=7)
    ref = np.stack([_reference_feature(depth.numpy(), int(b), int(r), int(c), off.numpy()) for b, r, c in pick])
    np.testing.assert_array_equal(fast.numpy(), ref)
    assert (fast.abs() > 50).any() and (fast.abs() < 5).any()  # both off-body and on-body probes occur


def test_feature_probe_off_image_reads_background():
    depth = torch.full((1, 10, 10), 2.0)
    off = torch.tensor([[[1000.0, 0.0], [0.0, 0.0]]])  # u far to the right, v = 0 (the pixel itself)
    f = depth_features(depth, torch.tensor([0]), torch.tensor([5]), torch.tensor([5]), off)
    assert float(f) == pytest.approx(BACKGROUND - 2.0)
    # depth invariance: the same world offset at twice the depth is half the pixels
    depth = torch.full((1, 1, 40), BACKGROUND)
    depth[0, 0, :20] = 1.0
    depth[0, 0, 20:] = 2.0
    off = torch.tensor([[[8.0, 0.0], [0.0, 0.0]]])
    f1 = depth_features(depth, torch.tensor([0]), torch.tensor([0]), torch.tensor([11]), off)  # probe col 19
    f2 = depth_features(depth, torch.tensor([0]), torch.tensor([0]), torch.tensor([16]), off)  # probe col 20
    assert float(f1) == 0.0 and float(f2) == pytest.approx(1.0)


def test_sample_offsets_radius_unary_and_seed():
    a = sample_offsets(400, 60.0, 0.25, torch.Generator().manual_seed(5))
    b = sample_offsets(400, 60.0, 0.25, torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and a.shape == (400, 2, 2)
    assert float(a.norm(dim=-1).max()) <= 60.0 + 1e-4
    assert int((a[:, 1].abs().sum(-1) == 0).sum()) == 100
    with pytest.raises(BodyPartsError, match="radius"):
        sample_offsets(10, -1.0)


def test_sample_training_pixels_foreground_unique_seeded():
    g = torch.Generator().manual_seed(1)
    labels = (torch.rand(4, 30, 40, generator=g) < 0.2).to(torch.uint8) * 3
    labels[2] = 0  # an empty frame
    labels[3, :, :] = 0
    labels[3, 0, :5] = 7  # only 5 pixels
    f, r, c = sample_training_pixels(labels, 50, torch.Generator().manual_seed(2))
    assert bool((labels[f, r, c] > 0).all())
    counts = torch.bincount(f, minlength=4)
    assert counts.tolist() == [50, 50, 0, 5]
    flat = (f * 10_000 + r * 100 + c)
    assert flat.unique().numel() == flat.numel()
    f2, r2, c2 = sample_training_pixels(labels, 50, torch.Generator().manual_seed(2))
    assert torch.equal(f, f2) and torch.equal(r, r2) and torch.equal(c, c2)


def test_evenly_spaced_foreground():
    depth = torch.full((2, 8, 8), BACKGROUND)
    depth[0].view(-1)[::2] = 1.5  # 32 foreground pixels
    depth[1, 0, :3] = 2.0  # 3 foreground pixels
    pos, valid = evenly_spaced_foreground(depth, 8)
    assert valid[0].all() and valid[1].sum() == 3
    assert bool((depth[0].view(-1)[pos[0]] < BACKGROUND).all())
    assert pos[0].tolist() == [4, 12, 20, 28, 36, 44, 52, 60]  # every 4th of the 32, centred
    assert pos[1, :3].tolist() == [0, 1, 2]


def test_mean_shift_finds_the_mode_of_a_mixture():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(600, 3, generator=g) * 0.03 + torch.tensor([0.0, 0.0, 2.0])
    b = torch.randn(300, 3, generator=g) * 0.03 + torch.tensor([0.3, -0.2, 2.5])
    pts = torch.cat([a, b]).view(1, 1, -1, 3)
    w = torch.ones(1, 1, 900)
    seeds = torch.tensor([[[[0.05, 0.0, 2.03], [0.27, -0.18, 2.45], [0.15, -0.1, 2.25]]]])
    modes, dens = weighted_mean_shift(pts, w, seeds, bandwidth=0.05, iters=30)
    best = modes[0, 0, dens[0, 0].argmax()]
    # the mode of an isotropic Gaussian cluster is its centre (sample mean within ~0.2 cm)
    assert (best - a.mean(0)).norm() < 0.005
    assert (modes[0, 0, 1] - b.mean(0)).norm() < 0.005
    # weights move the mode: the smaller cluster weighted 4x now dominates
    w2 = torch.cat([torch.ones(600), 4 * torch.ones(300)]).view(1, 1, -1)
    modes, dens = weighted_mean_shift(pts, w2, seeds, bandwidth=0.05, iters=30)
    assert (modes[0, 0, dens[0, 0].argmax()] - b.mean(0)).norm() < 0.005
    with pytest.raises(BodyPartsError, match="bandwidth"):
        weighted_mean_shift(pts, w, seeds, bandwidth=0.0)


def test_smoothing_spreads_labels_across_a_boundary():
    x = torch.linspace(-0.2, 0.2, 81)
    pts = torch.stack([x, torch.zeros_like(x), torch.full_like(x, 2.0)], -1).unsqueeze(0)
    probs = torch.zeros(1, 81, N_PARTS + 1)
    probs[0, :40, 1] = 1.0
    probs[0, 40:, 2] = 1.0
    s = smooth_probabilities(pts, torch.ones(1, 81, dtype=torch.bool), probs, sigma=0.02, n_sources=81)
    boundary = 4 * s[0, :, 1] * s[0, :, 2]
    assert int(boundary.argmax()) in (39, 40) and float(boundary.max()) > 0.9
    assert float(boundary[0]) < 1e-3 and torch.allclose(s.sum(-1), torch.ones(1, 81))


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    sk, cam = Skeleton.default(), Camera.kinect_v2()
    tr = synthetic_frames(24, seed=101)
    te = synthetic_frames(6, seed=202)
    clf = fit_part_classifier(tr["depth"], tr["labels"], **CLF)
    return sk, cam, tr, te, clf


def test_classifier_beats_chance_and_flat_forest_matches_predict_proba(tiny):
    sk, cam, tr, te, clf = tiny
    f, r, c = sample_training_pixels(te["labels"], 400, torch.Generator().manual_seed(9))
    y = te["labels"][f, r, c].long()
    p = clf(te["depth"], f, r, c)
    acc = float((p.argmax(1) == y).float().mean())
    majority = float(torch.bincount(y).max()) / y.numel()
    # 21 parts: uniform guessing is ~5 %, always guessing the largest part ~15 %; Shotton-style
    # forests on a couple of dozen frames label about half of the pixels right.
    print(f"pixel accuracy {acc:.3f}, majority class {majority:.3f}")
    assert majority < 0.2 and acc > 0.4, (acc, majority)
    assert torch.allclose(p.sum(1), torch.ones(len(y)), atol=1e-5)
    assert clf.backend == "flat"
    ref = PartClassifier(clf.offsets, clf.forest, clf.classes, estimator=clf.estimator, backend="sklearn")
    assert torch.allclose(ref(te["depth"], f, r, c), p, atol=1e-6)


def test_estimator_end_to_end_and_deterministic(tiny):
    sk, cam, tr, te, clf = tiny
    est = BodyPartPoseEstimator(clf, cam, sk, **EST)
    est.fit_offsets(tr["depth"][:10], tr["joints"][:10])
    J = est(te["depth"])
    assert J.shape == (6, len(sk.joint_names), 3) and bool(torch.isfinite(J).all())
    m = pose_metrics(J, te["joints"], sk)
    # a random placement of the same joints would be metres off; the median frame must be
    # within 15 cm on average (it is ~8 cm here), and bone lengths are not preserved
    per_frame = (J - te["joints"]).norm(dim=-1).mean(-1)
    print("per-frame mean joint error (cm)", (per_frame * 100).tolist())
    assert float(per_frame.median()) < 0.15, m["mean_joint_error_cm"]
    assert m["bone_length_error_cm"] > 0.1
    assert float(est.z_offset[sk.joint_names.index("root")]) > 0.02  # the pelvis centre lies behind its surface
    assert torch.equal(est(te["depth"][:2]), J[:2])


def test_fit_is_deterministic_with_a_seed(tiny):
    sk, cam, tr, te, _ = tiny
    few = dict(CLF, n_per_image=100, n_trees=2)
    a = fit_part_classifier(tr["depth"][:6], tr["labels"][:6], **few)
    b = fit_part_classifier(tr["depth"][:6], tr["labels"][:6], **few)
    for (n, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), n
    c = fit_part_classifier(tr["depth"][:6], tr["labels"][:6], **dict(few, seed=4))
    assert not torch.equal(a.offsets, c.offsets)


def test_estimator_handles_empty_frames(tiny):
    sk, cam, tr, te, clf = tiny
    est = BodyPartPoseEstimator(clf, cam, sk, **EST)
    empty = torch.full((1, cam.height, cam.width), BACKGROUND)
    assert torch.isfinite(est(empty)).all()


def test_synthetic_frames_seeded_and_validation():
    a = synthetic_frames(2, seed=5)
    b = synthetic_frames(2, seed=5)
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["labels"], b["labels"])
    assert bool(((a["labels"] == 0) == (a["depth"] == BACKGROUND)).all())
    with pytest.raises(BodyPartsError, match="n_frames"):
        synthetic_frames(0, seed=1)
    sk, cam = Skeleton.default(), Camera.kinect_v2()
    with pytest.raises(BodyPartsError, match="depth"):
        depth_features(torch.zeros(4, 4), torch.tensor([0]), torch.tensor([0]), torch.tensor([0]),
                       torch.zeros(1, 2, 2))
    with pytest.raises(BodyPartsError, match="offsets"):
        depth_features(torch.ones(1, 4, 4), torch.tensor([0]), torch.tensor([0]), torch.tensor([0]),
                       torch.zeros(3, 2))
