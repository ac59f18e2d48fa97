"""Tests of cascade_torch.cascade: config, a tiny end-to-end fit, TorchScript, checkpoints, resume."""

import json

import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.camera.pinhole import Camera
from cascade_torch.data.compact import CompactDepth
from cascade_torch.evaluation.metrics import pose_metrics
from cascade_torch.io.checkpoint import CheckpointError
from cascade_torch.learners.forest import ForestLearner
from cascade_torch.model.cascade import CascadeConfig, CascadedPoseRegressor, CascadeFitter, FrameSet, fit_cascade
from cascade_torch.learners.linear import LinearLearner
from cascade_torch.render.raster import render
from cascade_torch.skeleton.definition import Skeleton

CAM = Camera(width=128, height=106, fx=91.375, fy=91.375, cx=63.5, cy=52.5)  # Kinect v2 at quarter size


def _frames(n, seed):
    sk = Skeleton.default()
    g = torch.Generator().manual_seed(seed)
    q = sk.a_pose().expand(n, -1).clone()
    q[:, 6:] += 0.25 * torch.randn(n, 32, generator=g)
    lim = sk.limits.float()
    q = torch.max(torch.min(q, lim[:, 1]), lim[:, 0])
    q[:, 0] = 0.3 * (torch.rand(n, generator=g) - 0.5)
    q[:, 1] = 0.1 + 0.05 * torch.randn(n, generator=g)
    q[:, 2] = 2.0 + 1.0 * torch.rand(n, generator=g)
    q[:, 3] = 0.05 * torch.randn(n, generator=g)
    q[:, 4] = 0.8 * (torch.rand(n, generator=g) - 0.5)
    bones = sk.default_bones() * (1 + 0.04 * torch.randn(n, 24, generator=g))
    depth, _ = render(q, bones, CAM)
    return depth, q, bones


@pytest.fixture(scope="module")
def data():
    d, q, b = _frames(260, 0)
    train = FrameSet(d[:220], q[:220], b[:220], CAM)
    val = FrameSet(d[220:], q[220:], b[220:], CAM)
    return train, val


def _cfg(**kw):
    # in-sample updates and the light initialisation these tests were written with (not the conf/ defaults)
    base = dict(root_stages=2, torso_stages=2, limb_stages=1, n_features=120, seed=5, state_update="in_sample",
                init_bandwidth=0.1, init_stride=4, init_points=256)
    base.update(kw)
    return CascadeConfig(**base)


def _learner():
    return ForestLearner(n_trees=4, max_depth=6, max_features=0.5, min_samples_leaf=1, n_jobs=1)


@pytest.fixture(scope="module")
def fitted(data):
    train, val = data
    fitter = CascadeFitter(_cfg(), _learner(), train, val)
    init_train = fitter._errors(fitter._train)["mean_joint_error_cm"]
    init_val = fitter._errors(fitter._val)["mean_joint_error_cm"]
    logs = []
    while not fitter.done:
        logs.append(fitter.fit_stage())
    return fitter, logs, init_train, init_val


# ------------------------------------------------------------------------ config
def test_config_validation_names_the_key():
    with pytest.raises(ValueError, match="root_stages"):
        CascadeConfig(root_stages=-1)
    with pytest.raises(ValueError, match="objective"):
        CascadeConfig(objective="quaternion")
    with pytest.raises(ValueError, match="probe_radius"):
        CascadeConfig(probe_radius=0.0)
    with pytest.raises(ValueError, match="n_features"):
        CascadeConfig(n_features=0)
    with pytest.raises(ValueError, match="unknown keys"):
        CascadeConfig.from_dict({"n_stages": 3})
    with pytest.raises(ValueError, match="root_stages"):
        CascadeConfig(root_stages=0, torso_stages=0, limb_stages=0)
    with pytest.raises(ValueError, match="target_weight"):
        CascadeConfig(target_weight="std")
    with pytest.raises(ValueError, match="state_update"):
        CascadeConfig(state_update="oof")
    with pytest.raises(ValueError, match="gn_iters"):
        CascadeConfig(gn_iters=0)
    with pytest.raises(ValueError, match="feature_frame"):
        CascadeConfig(feature_frame="limb")


def test_stage_order_is_algorithm_2():
    g = CascadeConfig(root_stages=1, torso_stages=2, limb_stages=2).stage_groups()
    assert g == ["root", "torso", "torso"] + ["left_arm", "right_arm", "left_leg", "right_leg"] * 2
    assert len(CascadeConfig().stage_groups()) == 5 + 10 + 20


# ------------------------------------------------------------------------ fitting
def test_fit_reduces_error_and_loss_never_increases(fitted):
    fitter, logs, init_train, init_val = fitted
    assert [l["group"] for l in logs] == fitter.groups
    for a, b in zip(logs, logs[1:]):
        assert b["loss_before"] == pytest.approx(a["loss_after"], rel=1e-12)
    for l in logs:
        assert l["loss_after"] <= l["loss_before"]
        assert l["beta"] >= 0.0
        assert set(l["train"]["group_error_cm"]) == {"root", "torso", "left_arm", "right_arm", "left_leg",
                                                     "right_leg", "body"}
    final_train = logs[-1]["train"]["mean_joint_error_cm"]
    final_val = logs[-1]["val"]["mean_joint_error_cm"]
    assert final_train < 0.75 * init_train, (init_train, final_train)
    assert final_val < 0.9 * init_val, (init_val, final_val)


def test_model_reproduces_fitter_and_keeps_bone_lengths(fitted, data):
    fitter, _, _, _ = fitted
    _, val = data
    model = fitter.model.eval()
    q, J = model(val.depth, val.bones)
    assert torch.allclose(J, fitter.joints("val"), atol=1e-5)
    m = pose_metrics(J, fitter._val.gt, model.skeleton, pred_q=q, bones=val.bones)
    assert m["bone_length_error_cm"] < 1e-4
    q_default, _ = model(val.depth)  # default bones
    assert q_default.shape == (40, 38)


def test_torchscript_gives_identical_output(fitted, data):
    fitter, _, _, _ = fitted
    _, val = data
    model = fitter.model.eval()
    sm = torch.jit.script(model)
    q, J = model(val.depth[:7])
    qs, Js = sm(val.depth[:7])
    assert torch.equal(q, qs) and torch.equal(J, Js)
    _, _, valid = sm.forward_with_valid(val.depth[:2], None)
    assert valid.all()


def test_no_foreground_returns_initial_pose(fitted, data):
    fitter, _, _, _ = fitted
    _, val = data
    model = fitter.model.eval()
    d = val.depth[:3].clone()
    d[1] = BACKGROUND
    for m in (model, torch.jit.script(model)):
        q, J, valid = m.forward_with_valid(d, None)
        assert valid.tolist() == [True, False, True]
        assert torch.isfinite(q).all() and torch.isfinite(J).all()
        q0, _ = model.initial(d)
        assert torch.equal(q[1], q0[1])
        assert q[1, :3].tolist() == [0.0, 0.0, 2.5]
    with pytest.raises(ValueError, match="shape"):
        model(d[:, :10])


def test_save_load_round_trip(fitted, data, tmp_path):
    fitter, _, _, _ = fitted
    _, val = data
    model = fitter.model.eval()
    path = tmp_path / "model.safetensors"
    model.save(path)
    assert not list(tmp_path.glob("*.tmp*"))
    loaded = CascadedPoseRegressor.load(path).eval()
    q, J = model(val.depth)
    q2, J2 = loaded(val.depth)
    assert torch.equal(q, q2) and torch.equal(J, J2)
    assert len(loaded.stages) == len(model.stages)
    assert loaded.header()["stages"] == model.header()["stages"]
    # another skeleton's checkpoint is refused with a clear message
    header = model.header()
    header["skeleton"]["dof_names"] = header["skeleton"]["dof_names"][::-1]
    with pytest.raises(CheckpointError, match="another skeleton"):
        CascadedPoseRegressor.from_parts(header, model.tensors())
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        CascadedPoseRegressor.load(bad)
    with pytest.raises(FileNotFoundError):
        CascadedPoseRegressor.load(tmp_path / "missing.safetensors")


def test_resume_is_bit_identical(data, tmp_path):
    train, val = data
    cfg = _cfg(root_stages=2, torso_stages=1, limb_stages=0, n_features=60, max_train_samples=150)
    full = CascadeFitter(cfg, _learner(), train, val)
    while not full.done:
        full.fit_stage()
    first = CascadeFitter(cfg, _learner(), train, val)
    first.fit_stage()
    torch.save(first.state_dict(), tmp_path / "fit.pt")
    sd = torch.load(tmp_path / "fit.pt", weights_only=True)
    resumed = CascadeFitter(cfg, _learner(), train, val)
    resumed.load_state_dict(sd)
    assert resumed.stage_index == 1
    while not resumed.done:
        resumed.fit_stage()
    a, b = full.model.tensors(), resumed.model.tensors()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(full._train.state, resumed._train.state)
    with pytest.raises(CheckpointError, match="config"):
        CascadeFitter(_cfg(seed=6, root_stages=2, torso_stages=1, limb_stages=0, n_features=60,
                           max_train_samples=150), _learner(), train, val).load_state_dict(sd)
    # a state saved before gauss_newton had its name (pose_gradient + precondition gauss_newton)
    assert cfg.objective == "gauss_newton"
    named_then = {"objective": "pose_gradient", "precondition": "gauss_newton"}
    header = json.loads(sd["model_header"])
    header = {**header, "objective": "pose_gradient", "config": {**header["config"], **named_then}}
    old = {**sd, "config": {**sd["config"], **named_then}, "model_header": json.dumps(header)}
    again = CascadeFitter(cfg, _learner(), train, val)
    again.load_state_dict(old)
    assert again.model.objective == "gauss_newton"
    while not again.done:
        again.fit_stage()
    c = again.model.tensors()
    assert c.keys() == a.keys() and all(torch.equal(a[k], c[k]) for k in a)


@pytest.mark.parametrize("objective", ["joint_position", "euler"])
def test_other_objectives_train_and_script(data, objective):
    train, val = data
    cfg = _cfg(objective=objective, root_stages=1, torso_stages=2, limb_stages=1)
    model = fit_cascade(train, val, cfg, _learner(), progress=False)
    q, J = model(val.depth)
    J0 = model.skeleton.joints(model.initial(val.depth)[0], val.bones)
    gt = model.skeleton.joints(val.q_star, val.bones)
    err = (J - gt).norm(dim=-1).mean()
    assert err < (J0 - gt).norm(dim=-1).mean()
    qs, Js = torch.jit.script(model)(val.depth)
    assert torch.allclose(Js, J, atol=1e-6)
    if objective == "joint_position":
        assert torch.equal(q, model.initial(val.depth)[0])  # that model leaves q at the init


def test_paper_verbatim_variant(data, tmp_path):
    train, val = data
    cfg = _cfg(objective="pose_gradient", precondition="none", target="full", target_weight="none",
               feature_mode="depth_difference", init_pose="a_pose", root_stages=1, torso_stages=1, limb_stages=1)
    fitter = CascadeFitter(cfg, _learner(), train, val)
    assert torch.equal(fitter.model.a_pose, Skeleton.default().a_pose())
    e0 = fitter._errors(fitter._val)["mean_joint_error_cm"]
    logs = []
    while not fitter.done:
        logs.append(fitter.fit_stage())
    assert all(l["loss_after"] <= l["loss_before"] for l in logs)
    assert logs[-1]["val"]["mean_joint_error_cm"] < e0
    model = fitter.model.eval()
    q, J = model(val.depth, val.bones)
    assert torch.allclose(J, fitter.joints("val"), atol=1e-5)
    model.save(tmp_path / "m.safetensors")
    loaded = CascadedPoseRegressor.load(tmp_path / "m.safetensors")
    assert loaded.stages[0].feature_mode == 0
    assert torch.equal(loaded(val.depth, val.bones)[1], J)


def test_stage_line_search_variant(data):
    train, val = data
    cfg = _cfg(line_search_loss="stage", root_stages=1, torso_stages=1, limb_stages=0)
    fitter = CascadeFitter(cfg, _learner(), train, val)
    e0 = fitter._errors(fitter._val)["mean_joint_error_cm"]
    while not fitter.done:
        logs = fitter.fit_stage()
    assert logs["val"]["mean_joint_error_cm"] < e0
    assert fitter.model.stages[0].feature_mode == 1  # the default: relative features
    with pytest.raises(ValueError, match="feature_mode"):
        _cfg(feature_mode="ratio")
    with pytest.raises(ValueError, match="line_search_loss"):
        _cfg(line_search_loss="both")


@pytest.mark.parametrize("objective", ["gauss_newton", "euler"])
def test_joint_metric_weights_and_out_of_bag_updates(data, objective):
    """The learner sees targets scaled by the joint metric, the model predicts in the
    original units, and out-of-bag updates keep the loss monotone."""
    train, val = data
    cfg = _cfg(objective=objective, target_weight="joint_metric", state_update="oob", root_stages=1,
               torso_stages=1, limb_stages=0, gn_iters=2)
    fitter = CascadeFitter(cfg, _learner(), train, val)
    dims = torch.tensor(fitter.objective.dims("root"))
    w = fitter._target_weight(fitter._train, dims)
    assert w.shape == (dims.numel(),) and bool((w > 0).all())
    assert w[:3].max() > w[3:].max()  # a metre of root translation moves the joints more than a radian
    logs = [fitter.fit_stage() for _ in range(fitter.n_stages)]
    for l in logs:
        assert l["loss_after"] <= l["loss_before"]
    model = fitter.model.eval()
    _, J = model(val.depth, val.bones)
    assert torch.allclose(J, fitter.joints("val"), atol=1e-5)
    assert logs[-1]["val"]["mean_joint_error_cm"] < fitter._errors(
        CascadeFitter(cfg, _learner(), train, val)._val)["mean_joint_error_cm"]


def test_oob_needs_a_bootstrap_forest(data):
    train, _ = data
    fitter = CascadeFitter(_cfg(state_update="oob"), LinearLearner(), train)
    with pytest.raises(ValueError, match="fit_oob"):
        fitter.fit_stage()


def test_compact_training_set_and_linear_learner(data):
    train, _ = data
    compact = FrameSet(CompactDepth.from_images(train.depth), train.q_star, train.bones, CAM)
    fitter = CascadeFitter(_cfg(root_stages=1, torso_stages=1, limb_stages=0), LinearLearner(1e-1), compact)
    logs = [fitter.fit_stage(), fitter.fit_stage()]
    assert fitter.done and logs[1]["loss_after"] <= logs[0]["loss_before"]
    assert "val" not in logs[0]
    header = json.loads(json.dumps(fitter.model.header()))  # JSON-serialisable
    assert header["stages"][0]["regressor"] == "LinearStageRegressor"
    with pytest.raises(RuntimeError, match="fitted"):
        fitter.fit_stage()


def test_training_from_a_depth_dataset_matches_inference_on_decoded_frames(data, tmp_path):
    from cascade_torch.data.dataset import DatasetWriter, DepthDataset

    train, _ = data
    n = 60
    depth = train.depth[:n]
    labels = (depth < 50).to(torch.uint8)
    w = DatasetWriter(tmp_path / "ds", CAM.to_dict())
    w.add(depth, labels, train.q_star[:n], train.bones[:n], Skeleton.default().joints(train.q_star[:n],
                                                                                      train.bones[:n]),
          torch.zeros(n, dtype=torch.long), torch.arange(n), torch.zeros(n, dtype=torch.long))
    w.finish(["c0"], (1.0, 0.0, 0.0), 0)
    ds = DepthDataset(tmp_path / "ds", "train")
    fitter = CascadeFitter(_cfg(root_stages=1, torso_stages=1, limb_stages=0, n_features=50), _learner(), ds)
    fitter.fit_stage()
    fitter.fit_stage()
    b = ds.batch(range(n))
    _, J = fitter.model.eval()(b["depth"], b["bones"])
    # training read the compact crops, inference the decoded images: same millimetres, same features
    assert torch.allclose(J, fitter.joints("train"), atol=1e-5)
    sub = FrameSet.from_dataset(ds, max_frames=7)
    assert len(sub) == 7 and torch.equal(sub.q_star[-1], ds.q[n - 1])


def test_perturbed_start_trains_a_tracking_cascade(data):
    # init_pose="perturbed": every frame starts at q* plus seeded noise (what a previous
    # frame's estimate looks like), and the stages learn to refine from there
    train, val = data
    cfg = _cfg(init_pose="perturbed", init_noise=(0.05, 0.1, 0.15), root_stages=1, torso_stages=1, limb_stages=1)
    fitter = CascadeFitter(cfg, _learner(), train, val)
    d = fitter._train.state - train.q_star
    assert 0.03 < float(d[:, :3].std()) < 0.07 and 0.12 < float(d[:, 6:].std()) < 0.18
    assert torch.equal(fitter._train.state, CascadeFitter(cfg, _learner(), train, val)._train.state)
    start = fitter._errors(fitter._val)["mean_joint_error_cm"]
    while not fitter.done:
        fitter.fit_stage()
    assert fitter._errors(fitter._val)["mean_joint_error_cm"] < start
    # the exported runtime refines a given start pose the same way (tracking)
    from cascade_torch.runtime.compile import FastCascade

    q0 = fitter._perturbed(val.q_star, 1)
    with torch.no_grad():
        _, J = FastCascade.from_model(fitter.model.eval())(val.depth, val.bones, q0)
    gt = fitter.skeleton.joints(val.q_star, val.bones)
    err = float((J - gt).norm(dim=-1).mean()) * 100
    assert abs(err - fitter._errors(fitter._val)["mean_joint_error_cm"]) < 1e-3
    with pytest.raises(ValueError, match="init_noise"):
        _cfg(init_noise=(0.05, -0.1, 0.1))


def test_set_camera_runs_the_model_on_another_cameras_frames(fitted, data, tmp_path):
    # the features are metric: the same poses rendered at another camera give about the same error
    import copy

    fitter, _, _, _ = fitted
    _, val = data
    model = copy.deepcopy(fitter.model).eval()
    other = Camera(320, 240, 280.0, 282.0, 158.3, 121.7)
    d_other, _ = render(val.q_star, val.bones, other)
    truth = model.skeleton.joints(val.q_star, val.bones)

    def err(J):
        return float((J - truth).norm(dim=-1).mean()) * 100.0

    err_own = err(model(val.depth, val.bones)[1])
    model.set_camera(other.fx, other.fy, other.cx, other.cy, other.height, other.width, other.near, other.far)
    assert model.camera_dict["width"] == 320 and model.height == 240
    J = model(d_other, val.bones)[1]
    assert err(J) < err_own + 2.0
    sm = torch.jit.script(model)
    assert torch.equal(sm(d_other, val.bones)[1], J)
    model.save(tmp_path / "m.safetensors")
    back = CascadedPoseRegressor.load(tmp_path / "m.safetensors")
    assert back.camera_dict == model.camera_dict and torch.equal(back(d_other, val.bones)[1], J)
    assert model.person(d_other).all() and not model.person(torch.zeros(2, 240, 320)).any()
    with pytest.raises(ValueError, match="fx"):
        model.set_camera(-1.0, 1.0, 1.0, 1.0, 240, 320)


def test_joint_space_leaves_body_stages_and_wide_limb_probes(data, tmp_path):
    """leaf_fit="joint" with out-of-bag updates, a whole-body stage and wider first-round limb
    probes: the loss stays monotone, bones exact, the saved model predicts the fitter's poses."""
    train, val = data
    cfg = _cfg(leaf_fit="joint", state_update="oob", root_stages=1, torso_stages=1, limb_stages=1, body_stages=1,
               lead_body_stages=1, limb_probe_scale=[3.0, 1.0])
    assert cfg.stage_groups() == ["root", "torso", "body", "left_arm", "right_arm", "left_leg", "right_leg", "body"]
    assert cfg.stage_probe_radius(3) == pytest.approx(3.0 * cfg.probe_radius)
    assert cfg.stage_probe_radius(0) == cfg.probe_radius
    fitter = CascadeFitter(cfg, _learner(), train, val)
    logs = [fitter.fit_stage() for _ in range(fitter.n_stages)]
    for l in logs:
        assert l["loss_after"] <= l["loss_before"]
    assert fitter.model.stages[-1].dofs.numel() == 38 == fitter.model.stages[2].dofs.numel()
    model = fitter.model.eval()
    path = tmp_path / "m.safetensors"
    model.save(path)
    loaded = CascadedPoseRegressor.load(path).eval()
    q0, J0 = model(val.depth, val.bones)
    q1, J1 = loaded(val.depth, val.bones)
    assert torch.equal(q0, q1) and torch.equal(J0, J1)
    assert torch.allclose(J0, fitter.joints("val"), atol=1e-5)


def test_joint_space_leaves_need_an_angle_objective_and_a_forest(data):
    train, _ = data
    fitter = CascadeFitter(_cfg(leaf_fit="joint", objective="joint_position"), _learner(), train)
    with pytest.raises(ValueError, match="leaf_fit"):
        fitter.fit_stage()
    with pytest.raises(ValueError, match="leaf_fit"):
        _cfg(leaf_fit="angle")
    with pytest.raises(ValueError, match="limb_probe_scale"):
        _cfg(limb_probe_scale=[0.0])


def test_joint_position_own_joints_mirror_the_angle_hierarchy(data):
    train, val = data
    cfg = _cfg(objective="joint_position", group_joints="own", root_stages=1, torso_stages=1, limb_stages=1)
    fitter = CascadeFitter(cfg, _learner(), train, val)
    moved = CascadeFitter(_cfg(objective="joint_position"), _learner(), train, val)
    assert len(fitter.objective.dims("root")) < len(moved.objective.dims("root"))
    assert len(fitter.objective.dims("left_arm")) >= len(moved.objective.dims("left_arm"))
    logs = [fitter.fit_stage() for _ in range(fitter.n_stages)]
    assert logs[-1]["val"]["mean_joint_error_cm"] < logs[0]["val"]["mean_joint_error_cm"] + 1e-9
    with pytest.raises(ValueError, match="group_joints"):
        _cfg(group_joints="all")


def test_depth_in_a_file_fits_the_same_model_as_depth_in_memory(data, tmp_path):
    """depth_store="file" (crops spilled to a temporary file, read per chunk) changes no bit."""
    from cascade_torch.data.compact import SpilledDepth
    from cascade_torch.data.dataset import DatasetWriter, DepthDataset

    train, _ = data
    n = len(train)
    d = torch.round(train.depth * 1000) / 1000
    sk = Skeleton.default()
    with DatasetWriter(tmp_path / "ds", CAM.to_dict(), n_dof=38, n_joints=len(sk.joint_names),
                       n_bones=train.bones.shape[1]) as w:
        w.add(d, (d < 50).to(torch.uint8), train.q_star, train.bones, sk.joints(train.q_star, train.bones),
              torch.arange(n) % 4, torch.arange(n), torch.zeros(n, dtype=torch.long))
        w.finish(["c0", "c1", "c2", "c3"], (0.75, 0.25, 0.0), 0)
    tr, va = DepthDataset(tmp_path / "ds", "train"), DepthDataset(tmp_path / "ds", "val")
    cfg = _cfg(root_stages=1, torso_stages=1, limb_stages=1, state_update="oob")
    learner = ForestLearner(n_trees=4, max_depth=6, max_features=0.5, min_samples_leaf=1, n_jobs=1, bootstrap=True)
    models = []
    for store in ("memory", "file"):
        fitter = CascadeFitter(cfg, learner, tr, va, depth_store=store, spill_dir=str(tmp_path))
        assert isinstance(fitter.train.depth, SpilledDepth) == (store == "file")
        while not fitter.done:
            fitter.fit_stage()
        path = tmp_path / f"{store}.safetensors"
        fitter.model.save(path)
        models.append((fitter.model.tensors(), path.read_bytes()))
    (a, fa), (b, fb) = models
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert fa == fb
    with pytest.raises(ValueError, match="depth_store"):
        CascadeFitter(cfg, learner, tr, depth_store="disk")


def test_tensors_without_copies_are_the_same_tensors(fitted):
    fitter = fitted[0]
    a, b = fitter.model.tensors(), fitter.model.tensors(copy=False)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) and b[k].is_contiguous() for k in a)


def test_fitter_state_without_copies_holds_the_model_tensors(fitted):
    fitter = fitted[0]
    a, b = fitter.state_dict(), fitter.state_dict(copy=False)
    ta, tb = a["model_tensors"], b["model_tensors"]
    assert ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)
    own = {t.data_ptr() for t in fitter.model.tensors(copy=False).values()}
    assert all(t.data_ptr() in own for t in tb.values()) and not any(t.data_ptr() in own for t in ta.values())


def test_a_model_whose_stages_share_a_regressor_saves_without_copies(tmp_path):
    from cascade_torch.testing.synthetic import synthetic_model

    model = synthetic_model(1, 1, 1, n_trees=2, max_depth=5, n_features=16, n_samples=200, seed=7)
    t = model.tensors(copy=False)
    ptrs = [v.untyped_storage().data_ptr() for v in t.values() if v.untyped_storage().data_ptr()]
    assert len(ptrs) == len(set(ptrs))
    model.save(tmp_path / "m.safetensors")
    again = CascadedPoseRegressor.load(tmp_path / "m.safetensors")
    a, b = model.tensors(), again.tensors()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
