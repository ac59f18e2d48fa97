"""runtime.FastCascade: the re-packed estimator equals the eager cascade."""

import numpy as np
import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.camera.pinhole import Camera
from cascade_torch.learners.linear import LinearStageRegressor
from cascade_torch.model.cascade import CascadedPoseRegressor, Stage
from cascade_torch.model.features import sample_features
from cascade_torch.model.init import foreground_points
from cascade_torch.ops.foreground import foreground_points as foreground_points_fast
from cascade_torch.ops.foreground import grid_rays, mean_shift, mean_shift_cm
from cascade_torch.ops.kinematics import compose_affine
from cascade_torch.runtime.compile import FastCascade, RuntimeBuildError, check_fk_plan, fk_plan
from cascade_torch.runtime.export import sample_frames
from cascade_torch.skeleton.definition import Skeleton
from cascade_torch.testing.synthetic import synthetic_model

TOL = 1e-5


@pytest.fixture(scope="module")
def model():
    return synthetic_model(2, 3, 2, n_trees=4, max_depth=7, n_features=48, n_samples=600, seed=3, step_scale=0.3)


@pytest.fixture(scope="module")
def frames(model):
    d = sample_frames(model.camera_dict, 6, seed=1)
    d[3] = BACKGROUND  # a frame without anybody
    return d


@pytest.fixture(scope="module")
def scripted(model):
    return torch.jit.script(FastCascade.from_model(model))


def test_eager_runtime_equals_model(model, frames):
    fc = FastCascade.from_model(model)
    with torch.no_grad():
        q0, j0 = model(frames)
        q1, j1 = fc(frames)
    moved = (q0 - model.initial(frames)[0]).abs().max()
    assert moved > 0.05  # the stages really act, so equal outputs mean equal leaves
    assert (j0 - j1).abs().max() < TOL and (q0 - q1).abs().max() < TOL


@pytest.mark.parametrize("batch", [1, 2, 6])
def test_scripted_runtime_equals_model_all_paths(model, frames, scripted, batch):
    # batch 1: padded image; larger batches mask off-image probes; all <= small_batch use the block matmul
    with torch.no_grad():
        q0, j0 = model(frames)
        for s in range(0, frames.shape[0], batch):
            q1, j1 = scripted(frames[s: s + batch])
            assert (j0[s: s + batch] - j1).abs().max() < TOL
            assert (q0[s: s + batch] - q1).abs().max() < TOL


def test_level_walk_path_equals_model(model, frames):
    # batches > 1 walk the blocks level by level, and compute the fused limb stages'
    # features limb by limb
    fc = FastCascade.from_model(model, small_batch=1)
    assert [len(st.group_A) for st in fc.stages][-2:] == [4, 4]
    s = torch.jit.script(fc)
    with torch.no_grad():
        q0, j0 = model(frames)
        q1, j1 = s(frames)
    assert (j0 - j1).abs().max() < TOL and (q0 - q1).abs().max() < TOL


def test_feature_groups_equal_one_pass(model, frames):
    fc = FastCascade.from_model(model, small_batch=1)
    st = fc.stages[-1]
    with torch.no_grad():
        q0, _ = fc.initial_pose(frames)
        zb = fc.default_bones.expand(frames.shape[0], -1)
        grouped = st.features(q0, zb, frames)
        one = st._probe_batch(st.frames(q0, zb, False), frames.reshape(frames.shape[0], -1), st.probe_rows, st.A)
    assert grouped.shape == one.shape == (frames.shape[0], st.n_feat)
    assert (grouped - one).abs().max() < 1e-6


def test_limb_stages_are_fused(model):
    fc = FastCascade.from_model(model)
    groups = fc.meta["stage_groups"]
    assert groups[:5] == [["root"], ["root"], ["torso"], ["torso"], ["torso"]]
    assert groups[5:] == [["left_arm", "right_arm", "left_leg", "right_leg"]] * 2
    unfused = FastCascade.from_model(model, fuse=False)
    assert len(unfused.stages) == len(model.stages)


def test_blank_frame_returns_initial_pose(model, scripted):
    d = torch.full((1, model.height, model.width), BACKGROUND)
    q, j = scripted(d)
    q0, valid = model.initial(d)
    assert not bool(valid[0])
    assert torch.isfinite(q).all() and torch.isfinite(j).all()
    assert torch.equal(q, q0)


def test_q_init_starts_the_stages_there(model, frames, scripted):
    d = frames[:2]
    with torch.no_grad():
        q_start = model.initial(d)[0] + 0.01
        q1, _ = scripted(d, None, q_start)
        # eager reference: run the stages from q_start
        q = q_start
        b = model.default_bones
        for st in model.stages:
            R, p = model.skeleton.frames(q, b)
            q = q.index_add(1, st.dofs, st(d, R, p, model.intrinsics))
    assert (q - q1).abs().max() < TOL
    with pytest.raises(Exception, match="q_init"):
        scripted(d, None, q_start[:1])


def test_custom_bones(model, frames, scripted):
    bones = model.default_bones * 1.05
    with torch.no_grad():
        q0, j0 = model(frames[:2], bones)
        q1, j1 = scripted(frames[:2], bones)
    assert (j0 - j1).abs().max() < TOL


def test_linear_regressor_stages():
    skel = Skeleton.default()
    m = CascadedPoseRegressor(Camera.kinect_v2(), "euler", skel)
    g = torch.Generator().manual_seed(0)
    for i, grp in enumerate(["root", "torso", "left_arm", "right_leg"]):
        spec = sample_features(skel, grp, 20, generator=g)
        D = len(skel.groups[grp])
        reg = LinearStageRegressor(torch.randn(20, D, generator=g) * 0.01, torch.randn(D, generator=g) * 0.01)
        m.stages.append(Stage(grp, torch.tensor(skel.groups[grp]), spec, reg, 0.7))
    d = sample_frames(m.camera_dict, 2)
    s = torch.jit.script(FastCascade.from_model(m))
    with torch.no_grad():
        assert (m(d)[1] - s(d)[1]).abs().max() < TOL
        assert (m(d[:1])[1] - s(d[:1])[1]).abs().max() < TOL


def test_joint_position_objective_is_refused():
    m = CascadedPoseRegressor(Camera.kinect_v2(), "joint_position")
    with pytest.raises(RuntimeBuildError, match="joint_position"):
        FastCascade.from_model(m)


def test_fk_plan_matches_skeleton_with_camera_root():
    skel = Skeleton.default()
    K = np.array([[365.5, 0, 256.0, 0], [0, 365.5, 212.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    for joints in ([0], [6, 10, 14], list(range(24))):
        check_fk_plan(skel, fk_plan(skel, joints), joints)
        check_fk_plan(skel, fk_plan(skel, joints, K), joints, root_transform=K)


def test_compose_affine_matches_4x4_products():
    g = torch.Generator().manual_seed(0)
    n, B = 5, 7
    T = torch.eye(4).repeat(2, n, B, 1, 1)
    T[:, :, :, :3, :] = torch.randn(2, n, B, 3, 4, generator=g)
    want = T[0] @ T[1]  # (n, B, 4, 4)
    got = compose_affine(T[0, :, :, :3].permute(0, 2, 3, 1), T[1, :, :, :3].permute(0, 2, 3, 1))
    assert torch.allclose(got.permute(0, 3, 1, 2), want[:, :, :3], atol=1e-5)
    assert torch.allclose(torch.jit.script(compose_affine)(T[0, :, :, :3].permute(0, 2, 3, 1),
                                                           T[1, :, :, :3].permute(0, 2, 3, 1)), got)


def test_foreground_points_fast_is_bit_identical(frames):
    intr = torch.tensor([365.5, 365.5, 255.5, 211.5])
    odd = frames.clone()
    odd[0, 200:210, 200:260] = 0.0  # missing readings inside the body
    odd[1, 100:110, 200:260] = float("nan")
    odd[2] = -1.0  # nothing valid
    odd[3] = 100.0  # empty scene
    # stride 3 does not divide the image height (and takes the compact-copy path, as does
    # the small crop); a width of 496 makes the runs 16 pixels long
    for batch, stride in ((frames, 2), (odd, 2), (odd, 3), (odd[:, :, :496].contiguous(), 2),
                          (odd[:, 150:250, 200:320].contiguous(), 2)):
        for sel in (slice(0, 1), slice(2, 3), slice(3, 4), slice(0, 6)):
            a, ca = foreground_points(batch[sel], intr, stride, 256)
            rays = grid_rays(intr, batch.shape[1], batch.shape[2], stride)
            b, cb = foreground_points_fast(batch[sel], rays, stride, 256)
            # coordinate-major homogeneous rows x, y, z, 1
            assert torch.equal(a, b[:, :3].transpose(1, 2)) and torch.equal(ca, cb)
            assert bool((b[:, 3] == 1).all())
            assert torch.equal(mean_shift(a), mean_shift_cm(b))


def test_first_stage_skips_fused_stages(model, frames, scripted):
    d = frames[:1]
    with torch.no_grad():
        q0, _ = model.initial(d)
        q_all, _ = scripted(d, None, q0)
        q_none, _ = scripted(d, None, q0, 100)
        assert torch.equal(q_none, q0)
        # the last fused stage alone, from the pose the others reached
        fc = FastCascade.from_model(model)
        n = len(fc.stages)
        q = q0
        for st in model.stages:
            R, p = model.skeleton.frames(q, model.default_bones)
            q = q.index_add(1, st.dofs, st(d, R, p, model.intrinsics))
        q_mid, _ = scripted(d, None, q0)
    assert (q_mid - q).abs().max() < TOL
    assert n == 7 and (scripted(d, None, q0, n - 1)[0] - q0).abs().max() > 0


def test_relative_feature_mode():
    m = synthetic_model(1, 1, 1, n_trees=3, max_depth=6, n_features=32, n_samples=300, seed=9, step_scale=0.3,
                        feature_mode="relative")
    assert all(st.feature_mode == 1 for st in m.stages)
    d = sample_frames(m.camera_dict, 3, seed=5)
    s = torch.jit.script(FastCascade.from_model(m))
    with torch.no_grad():
        j0 = m(d)[1]
        assert (j0 - s(d)[1]).abs().max() < TOL
        assert (j0[:1] - s(d[:1])[1]).abs().max() < TOL


def test_runtime_root_feature_frame_equals_model(frames):
    # feature_frame="root": probes turn with the root's rotation, start at their joint
    m = synthetic_model(2, 3, 2, n_trees=4, max_depth=7, n_features=48, n_samples=600, seed=3, step_scale=0.3)
    with torch.no_grad():
        q_joint, _ = m(frames)
        m.feature_frame = "root"
        q0, j0 = m(frames)
        assert (q0 - q_joint).abs().max() > 1e-3  # the frame changes the features
        s = torch.jit.script(FastCascade.from_model(m))
        for batch in (1, 6):
            for a in range(0, frames.shape[0], batch):
                q1, j1 = s(frames[a: a + batch])
                assert (j0[a: a + batch] - j1).abs().max() < TOL and (q0[a: a + batch] - q1).abs().max() < TOL
        # the large-batch path (level walk, per-limb feature passes) with root frames
        q1, j1 = torch.jit.script(FastCascade.from_model(m, small_batch=1))(frames)
        assert (j0 - j1).abs().max() < TOL and (q0 - q1).abs().max() < TOL


# ---------------------------------------------------------------------------- camera at run time
OTHER = {"fx": 290.3, "fy": 288.7, "cx": 161.2, "cy": 118.9, "height": 240, "width": 320, "near": 0.5, "far": 4.5}


def _set(m, cam):
    m.set_camera(cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["height"], cam["width"], cam["near"], cam["far"])


def test_set_camera_round_trip_keeps_bits(model, frames):
    fc = FastCascade.from_model(model)
    s = torch.jit.script(FastCascade.from_model(model))
    with torch.no_grad():
        ref = [fc(frames), fc(frames[:1]), s(frames), s(frames[:1])]
        own = dict(model.camera_dict)
        for m in (fc, s):
            _set(m, OTHER)
            _set(m, own)
        got = [fc(frames), fc(frames[:1]), s(frames), s(frames[:1])]
    for a, b in zip(ref, got):
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_set_camera_equals_a_runtime_built_at_that_camera():
    m = synthetic_model(2, 3, 2, n_trees=4, max_depth=7, n_features=48, n_samples=600, seed=3, step_scale=0.3)
    frames = sample_frames(OTHER, 5, seed=2)
    fc = FastCascade.from_model(m)  # built at Kinect v2
    frozen = torch.jit.freeze(torch.jit.script(FastCascade.from_model(m)).eval(),
                              preserved_attrs=["set_camera", "camera", "person"])
    own = dict(m.camera_dict)
    _set(fc, OTHER)
    _set(frozen, OTHER)
    _set(m, OTHER)  # the eager model at the new camera
    built = FastCascade.from_model(m)
    with torch.no_grad():
        q0, j0 = m(frames)
        for est in (fc, frozen, built):
            for s in (slice(0, 5), slice(2, 3)):
                q1, j1 = est(frames[s])
                assert (j0[s] - j1).abs().max() < TOL and (q0[s] - q1).abs().max() < TOL
        # the setter and a build at the camera give the same bits
        for s in (slice(0, 5), slice(2, 3)):
            assert torch.equal(fc(frames[s])[0], built(frames[s])[0])
        assert (q0 - m.initial(frames)[0]).abs().max() > 0.05
    assert frozen.camera()[4:6] == [240.0, 320.0]
    _set(m, own)


@pytest.mark.parametrize("bad", [{"fx": 0.0}, {"fy": float("nan")}, {"cx": 5000.0}, {"height": 0},
                                 {"near": 5.0}, {"far": 80.0}])
def test_set_camera_refuses_impossible_values(model, scripted, bad):
    cam = {**OTHER, **bad}
    for m in (FastCascade.from_model(model), scripted, model):
        with pytest.raises((ValueError, torch.jit.Error), match="camera"):
            _set(m, cam)


def test_person_flags_frames_without_a_person(model, frames, scripted):
    H, W = model.height, model.width
    bad = torch.stack([torch.zeros(H, W), torch.full((H, W), float("nan")), torch.full((H, W), float("inf")),
                       torch.full((H, W), BACKGROUND), frames[0] * 100.0, frames[0]])
    for m in (model, scripted, FastCascade.from_model(model)):
        assert m.person(bad).tolist() == [False] * 5 + [True]
