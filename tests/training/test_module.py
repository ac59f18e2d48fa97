"""DepthDataModule (build / reuse / given folder) and CascadeModule (stages, state, evaluation, drawing)."""


import numpy as np
import pytest
import torch

from cascade_torch.evaluation.draw import draw_pose_overlay, tile_images
from cascade_torch.evaluation.scoring import evaluate_model, overlay_grid, thresholds_from
from cascade_torch.training.datamodule import DepthDataModule, data_spec, spec_hash
from cascade_torch.training.loading import load_model
from cascade_torch.training.module import CascadeModule, normalise_stage_logs

# 64 x 53 pixels: the Kinect v2 field of view at 1/8 of its resolution.
CAMERA = {"_target_": "cascade_torch.camera.pinhole.Camera", "width": 64, "height": 53, "fx": 45.6875, "fy": 45.6875,
          "cx": 31.5, "cy": 26.0, "near": 0.5, "far": 4.5}
BODY = {"_target_": "cascade_torch.skeleton.body.BodySampler", "seed": 0}
DATA = {"name": "procedural", "source": {"kind": "procedural", "n_clips": 6, "frames_per_clip": 40, "seed": None},
        "max_frames": 90, "min_joint_motion": 0.02, "views_per_pose": 1, "batch_size": 64,
        "split": {"train": 0.6, "val": 0.2, "test": 0.2}, "path": None, "protocol": "random_frame"}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One torch thread, as the train config does (OpenMP spin-waits on a busy machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def dm(tmp_path_factory):
    cache = tmp_path_factory.mktemp("datasets")
    d = DepthDataModule(DATA, CAMERA, BODY, seed=3, cache_dir=cache)
    d.prepare_data()
    d.setup("fit")
    return d


def _module(stages=(1, 1, 1)):
    from cascade_torch.model.cascade import CascadeConfig
    from cascade_torch.learners.linear import LinearLearner

    # ridge regression has no out-of-bag predictions: in-sample updates (conf/'s default is oob)
    cfg = CascadeConfig(root_stages=stages[0], torso_stages=stages[1], limb_stages=stages[2], n_features=24,
                        seed=1, init_points=256, init_bandwidth=0.1, init_stride=4, state_update="in_sample")
    return CascadeModule(cfg, LinearLearner(), eval_batch_size=16)


def test_spec_hash_ignores_where_the_data_goes_but_not_what_it_is():
    a = spec_hash(data_spec(DATA, CAMERA, BODY, 3))
    assert a == spec_hash(data_spec({**DATA, "output": "x", "path": None, "protocol": "clip", "workers": 2}, CAMERA,
                                    BODY, 3))
    assert a != spec_hash(data_spec(DATA, CAMERA, BODY, 4))
    assert a != spec_hash(data_spec({**DATA, "max_frames": 91}, CAMERA, BODY, 3))
    assert a != spec_hash(data_spec(DATA, {**CAMERA, "fx": 46.0}, BODY, 3))
    assert len(a) == 16


def test_datamodule_builds_once_then_reuses_and_serves_splits(dm):
    assert dm.built_now and dm.path.parent == dm.cache_dir and dm.path.name == dm.hash
    train, val = dm.dataset("train"), dm.dataset("val")
    assert len(train) > len(val) > 0 and train.protocol == "random_frame"
    again = DepthDataModule(DATA, CAMERA, BODY, seed=3, cache_dir=dm.cache_dir)
    again.prepare_data()
    assert not again.built_now and again.path == dm.path
    given = DepthDataModule({**DATA, "path": str(dm.path), "max_frames": 5}, CAMERA, BODY, seed=9,
                            cache_dir="/nonexistent")
    given.prepare_data()
    given.setup("test")
    assert len(given.dataset("test")) == len(dm.dataset("test"))
    assert given.describe()["path"] == str(dm.path)


def test_datamodule_refuses_a_folder_that_is_no_dataset(tmp_path):
    d = DepthDataModule({**DATA, "path": str(tmp_path)}, CAMERA, BODY, seed=0, cache_dir=tmp_path)
    with pytest.raises(FileNotFoundError, match="data.path"):
        d.prepare_data()


def test_module_fits_stages_resumes_exactly_and_evaluates(dm, tmp_path):
    m = _module((1, 1, 0))
    m.setup(dm, "fit")
    assert m.n_stages == 2 and m.stages_done == 0 and m.next_stage_info() == {"stage": 0, "group": "root"}
    logs = m.training_stage()
    assert logs["group"] == "root" and logs["loss_after"] <= logs["loss_before"]
    assert set(logs["val_error_cm_by_group"]) == {"root", "torso", "left_arm", "right_arm", "left_leg", "right_leg",
                                                  "body"}
    assert logs["val_group_error_cm"] == logs["val_error_cm_by_group"]["root"]
    state = m.state_dict()
    while not m.done:
        m.training_stage()
    m.save_model(tmp_path / "a.safetensors")

    r = _module((1, 1, 0))
    r.setup(dm, "fit")
    r.load_state_dict(state)
    assert r.stages_done == 1
    while not r.done:
        r.training_stage()
    r.save_model(tmp_path / "b.safetensors")
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()

    model = load_model(tmp_path / "a.safetensors")
    test = dm.dataset("test")
    res = evaluate_model(model, test, batch_size=7, thresholds_cm=[0.0, 5.0, 50.0, 500.0])
    for k in ("mean_joint_error_cm", "per_joint_rmse_cm", "frac_under_4cm", "frac_under_6cm",
              "bone_length_error_cm", "n_frames", "group_error_cm"):
        assert k in res
    assert res["n_frames"] == len(test) and len(res["per_joint_rmse_cm"]) == 24
    frac = res["accuracy_curve"]["fraction"]
    assert frac[0] == 0.0 and frac == sorted(frac) and frac[-1] == 1.0
    # The kinematic model keeps bone lengths (float64 FK of the predicted q).
    assert res["bone_length_error_cm"] < 1e-4
    # Same numbers in one batch or many.
    assert evaluate_model(model, test, batch_size=1000)["mean_joint_error_cm"] == pytest.approx(
        res["mean_joint_error_cm"], rel=1e-6)


def test_skip_group_shortens_the_plan_and_survives_state_dict(dm):
    m = _module((1, 2, 2))
    m.setup(dm, "fit")
    m.training_stage()
    assert m.skip_group("left_arm") == 2
    assert m.n_stages == 1 + 2 + 4 * 2 - 2 and "left_arm" not in m.fitter.groups
    state = m.state_dict()
    r = _module((1, 2, 2))
    r.setup(dm, "fit")
    r.load_state_dict(state)
    assert r.fitter.groups == m.fitter.groups


def test_load_model_reads_trainer_checkpoints(dm, tmp_path):
    from cascade_torch.training.trainer import Trainer

    m = _module()
    tr = Trainer(default_root_dir=tmp_path, max_stages=2, enable_progress_bar=False)
    tr.fit(m, dm)
    from_ckpt = load_model(tmp_path / "checkpoints" / "last.ckpt")
    assert len(from_ckpt.stages) == 2
    depth = dm.dataset("val").batch([0, 1])["depth"]
    assert torch.equal(from_ckpt(depth)[1], m.model(depth)[1])


def test_overlay_draws_both_skeletons(dm):
    from cascade_torch.skeleton.definition import Skeleton

    ds = dm.dataset("val")
    b = ds.batch([0])
    sk = Skeleton.default()
    gt = b["joints"][0]
    pred = gt + torch.tensor([0.1, 0.0, 0.0])
    img = draw_pose_overlay(b["depth"][0], gt, pred, sk.parents.tolist(), ds.camera, size=128, caption="x")
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    green = (img[..., 1] > 200) & (img[..., 0] < 100)
    magenta = (img[..., 0] > 200) & (img[..., 2] > 150) & (img[..., 1] < 100)
    assert green.sum() > 50 and magenta.sum() > 50
    full = draw_pose_overlay(b["depth"][0], gt, None, sk.parents.tolist(), ds.camera, size=None)
    assert full.shape == (53, 64, 3)
    m = _module()
    m.setup(dm, "fit")
    grid = overlay_grid(m.model, ds, 3, cols=2)
    assert grid.shape == (2 * 256 + 4, 2 * 256 + 4, 3)
    assert tile_images([img]).shape == img.shape


def test_normalise_stage_logs_and_thresholds():
    logs = {"stage": 3, "group": "torso", "beta": 0.5, "loss_before": 2.0, "loss_after": 1.0,
            "train": {"mean_joint_error_cm": 9.0, "group_error_cm": {"torso": 7.0, "root": 3.0}},
            "val": {"mean_joint_error_cm": 10.0, "group_error_cm": {"torso": 8.0}}, "seconds": {"fit": 1.5},
            "n_features": 24, "learner_curve": {"step": [0, 80], "loss": [2.0, 1.0]}}
    out = normalise_stage_logs(logs)
    assert out["learner_curve"] == {"step": [0, 80], "loss": [2.0, 1.0]}  # for the trainer's learner/loss
    assert out["train_error_cm"] == 9.0 and out["val_error_cm"] == 10.0
    assert out["train_group_error_cm"] == 7.0 and out["val_group_error_cm"] == 8.0
    assert out["train_error_cm_by_group"] == {"torso": 7.0, "root": 3.0}
    assert out["time_fit_s"] == 1.5 and out["n_features"] == 24 and "train" not in out
    assert thresholds_from({"start": 0, "stop": 1, "step": 0.25}) == [0.0, 0.25, 0.5, 0.75, 1.0]


def test_reporting_learner_forwards_out_of_bag_fits():
    from cascade_torch.learners.forest import ForestLearner
    from cascade_torch.learners.linear import LinearLearner
    from cascade_torch.training.module import _ReportingLearner

    seen = []
    x, y = torch.randn(64, 5), torch.randn(64, 2)
    wrapped = _ReportingLearner(ForestLearner(n_trees=3, max_depth=3, n_jobs=1), lambda *a: seen.append(a))
    reg, oob = wrapped.fit_oob(x, y, seed=1)
    assert oob.shape == (64, 2) and reg(x).shape == (64, 2) and len(seen) == 2
    assert not hasattr(_ReportingLearner(LinearLearner(), lambda *a: None), "fit_oob")


def test_reporting_learner_keeps_a_soft_learners_stage_fits():
    """Soft trees have fit_oob too: the wrapper must still offer fit_stage and fit_stage_oob, or the
    cascade would fit them on the target instead of the joint loss."""
    from cascade_torch.learners import SoftTreeLearner, supports_oob, supports_stage_context, supports_stage_oob
    from cascade_torch.training.module import _ReportingLearner

    for bootstrap in (False, True):
        wrapped = _ReportingLearner(SoftTreeLearner(bootstrap=bootstrap), lambda *a: None)
        assert supports_stage_context(wrapped) and supports_stage_oob(wrapped) and supports_oob(wrapped)


def test_spec_hash_leaves_out_truncate_while_it_is_off():
    # data.truncate came after datasets were cached: off (null), the caches keep their names
    a = spec_hash(data_spec(DATA, CAMERA, BODY, 3))
    assert a == spec_hash(data_spec({**DATA, "truncate": None}, CAMERA, BODY, 3))
    assert a != spec_hash(data_spec({**DATA, "truncate": 0.5}, CAMERA, BODY, 3))
