"""Back-fitting (cascade_torch.model.backfit): every stage's leaves on the final joint loss."""

import json

import pytest
import torch

from cascade_torch.config.constraints import ConfigError
from cascade_torch.evaluation.metrics import pose_metrics
from cascade_torch.learners.forest import ForestLearner
from cascade_torch.learners.linear import LinearLearner
from cascade_torch.model.backfit import BackfitConfig, final_states, replay, route
from cascade_torch.model.cascade import CascadeConfig, CascadedPoseRegressor, CascadeFitter, FrameSet

from .test_cascade import CAM, _frames

SMALL = dict(epochs=4, lr=1e-3, batch_size=64, patience=4)


@pytest.fixture(scope="module")
def data():
    d, q, b = _frames(200, 3)
    return FrameSet(d[:160], q[:160], b[:160], CAM), FrameSet(d[160:], q[160:], b[160:], CAM)


def _cfg(**kw):
    base = dict(root_stages=2, torso_stages=1, limb_stages=1, n_features=80, seed=7, state_update="in_sample",
                init_bandwidth=0.1, init_stride=4, init_points=256)
    base.update(kw)
    return CascadeConfig(**base)


@pytest.fixture(scope="module")
def fitted(data):
    """A fitted fitter and its model's (header, tensors) as fitted, to start every back-fit from."""
    train, val = data
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fitter = CascadeFitter(_cfg(), ForestLearner(n_trees=4, max_depth=6, max_features=0.5, min_samples_leaf=1,
                                                     n_jobs=1), train, val)
        while not fitter.done:
            fitter.fit_stage()
    finally:
        torch.set_num_threads(n)
    return fitter, (json.dumps(fitter.model.header()), fitter.model.tensors())


def _fresh(fitted) -> CascadeFitter:
    """The fitter with its model as fitted (a back-fit changes the model in place)."""
    fitter, (header, tensors) = fitted
    fitter.model = CascadedPoseRegressor.from_parts(json.loads(header), tensors, fitter.skeleton)
    return fitter


def _bytes(model, path) -> bytes:
    model.save(path)
    return path.read_bytes()


def test_config_defaults_come_from_conf_and_bad_values_are_named():
    from cascade_torch.config.defaults import node_defaults

    yaml = node_defaults("trainer.callbacks.backfit")
    assert yaml["enabled"] is False  # off by default
    cfg = BackfitConfig()
    assert (cfg.epochs, cfg.lr, cfg.batch_size, cfg.patience) == (yaml["epochs"], yaml["lr"], yaml["batch_size"],
                                                                   yaml["patience"])
    with pytest.raises(ConfigError, match="trainer.callbacks.backfit.lr"):
        BackfitConfig(lr=0.0)
    with pytest.raises(ConfigError, match="trainer.callbacks.backfit.epochs"):
        BackfitConfig(epochs=-1)


def test_routing_reproduces_the_fitted_cascade(fitted):
    """Replayed from the initial poses, the stages move the frames as the fitter did; the
    linear step model with the routing fixed gives the same final poses."""
    fitter = _fresh(fitted)
    stages, obj = list(fitter.model.stages), fitter.objective
    v = fitter._val
    state, _ = replay(obj, stages, v.state0, v.frames, fitter.camera)
    assert torch.equal(state, v.state)  # the fitter's own validation states, bit for bit
    tr = fitter._train
    routing = route(obj, stages, tr.state0, tr.frames, fitter.camera, tr.gt)
    assert [ids.shape for ids in routing.leaves] == [(len(tr.frames), 4)] * len(stages)
    values = [st.regressor.leaf_value.double() for st in stages]
    assert (final_states(stages, values, routing) - tr.state.double()).abs().max() < 1e-5


def test_backfit_lowers_the_training_loss_keeps_bones_exact_and_only_moves_leaves(fitted, tmp_path):
    fitter = _fresh(fitted)
    before = fitter.model.tensors()
    out = fitter.backfit(BackfitConfig(**SMALL))
    assert out["train_loss_after"] < out["train_loss_before"]
    curve = out["curve"]
    assert [c["epoch"] for c in curve] == list(range(out["epochs_run"] + 1))
    assert curve[-1]["train_loss"] < 0.9 * curve[0]["train_loss"]
    # the fitted cascade's own training loss is where it starts
    assert curve[0]["train_loss"] == pytest.approx(fitter._loss(fitter._train), rel=1e-5)
    # the kept epoch is the one with the lowest replayed validation error, the fitted cascade included
    assert out["val_error_cm_after"] == min(c["val_error_cm"] for c in curve)
    after = fitter.model.tensors()
    changed = sorted(k for k in before if not torch.equal(before[k], after[k]))
    if out["best_epoch"] > 0:
        assert changed and all(k.endswith("regressor.leaf_value") for k in changed)
    else:
        assert changed == []
    # bone lengths stay exact: the leaves are angles and the joints come from FK
    model = fitter.model.eval()
    val = fitter._val.frames
    with torch.no_grad():
        q, J = model(val.depth, val.bones)
    m = pose_metrics(J, fitter._val.gt, model.skeleton, pred_q=q, bones=val.bones)
    assert m["bone_length_error_cm"] < 1e-4
    # saved and loaded, the model predicts the same bits
    path = tmp_path / "bf.safetensors"
    model.save(path)
    with torch.no_grad():
        assert torch.equal(CascadedPoseRegressor.load(path)(val.depth, val.bones)[0], q)


def test_same_bytes_at_one_and_two_threads(fitted, tmp_path):
    n = torch.get_num_threads()
    files = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            fitter = _fresh(fitted)
            fitter.backfit(BackfitConfig(**SMALL))
            files.append(_bytes(fitter.model, tmp_path / f"t{threads}.safetensors"))
            assert torch.get_num_threads() == threads  # the caller's count is given back
    finally:
        torch.set_num_threads(n)
    assert files[0] == files[1]


def test_rerouting_follows_the_new_poses(fitted):
    fitter = _fresh(fitted)
    fixed = fitter.backfit(BackfitConfig(**SMALL))
    fitter = _fresh(fitted)
    out = fitter.backfit(BackfitConfig(**{**SMALL, "reroute_every": 1}))
    a, b = fixed["curve"], out["curve"]
    # the same first epoch; from the second on, the routing of the new poses (on which the
    # training frames' loss is far higher than with the routing held: in-sample trees fit
    # the frames they were grown on closely only along the path the fit took)
    assert a[1]["train_loss"] == b[1]["train_loss"] and a[2]["train_loss"] != b[2]["train_loss"]
    assert out["val_error_cm_after"] <= out["val_error_cm_before"]


def test_zero_epochs_leave_the_model_bytes_unchanged(fitted, tmp_path):
    fitter = _fresh(fitted)
    original = _bytes(fitter.model, tmp_path / "a.safetensors")
    out = fitter.backfit(BackfitConfig(**{**SMALL, "epochs": 0}))
    assert out["best_epoch"] == 0 and out["epochs_run"] == 0
    assert _bytes(fitter.model, tmp_path / "b.safetensors") == original


def test_the_backfitted_model_exports_and_passes_the_parity_check(fitted, tmp_path):
    from cascade_torch.cli.export import main
    from cascade_torch.runtime.export import read_metadata

    fitter = _fresh(fitted)
    fitter.backfit(BackfitConfig(**SMALL))
    ck = tmp_path / "bf.safetensors"
    fitter.model.save(ck)
    out = tmp_path / "bf.ts"
    assert main([f"checkpoint={ck}", f"out={out}"]) == 0  # refuses to write on a failed parity check
    assert read_metadata(out)["parity"]["max_abs_joints_m"] <= 1e-5
    ts = torch.jit.load(str(out))
    val = fitter._val.frames
    with torch.no_grad():
        _, J = fitter.model.eval()(val.depth[:6])
        _, Jt = ts(val.depth[:6])
    assert (J - Jt).abs().max() < 1e-5


def test_needs_the_whole_cascade_and_forest_stages(fitted, data):
    train, val = data
    fitter = _fresh(fitted)
    partial = CascadeFitter(_cfg(), ForestLearner(n_trees=2, max_depth=3, n_jobs=1), train, val)
    with pytest.raises(RuntimeError, match="whole cascade"):
        partial.backfit(BackfitConfig(**SMALL))
    linear = CascadeFitter(_cfg(root_stages=1, torso_stages=0, limb_stages=0), LinearLearner(), train, val)
    linear.fit_stage()
    with pytest.raises(ValueError, match="forest stages"):
        linear.backfit(BackfitConfig(**SMALL))
    assert fitter.done
