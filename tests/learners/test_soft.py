"""learners.soft: soft trees fit the joint loss through FK, harden exactly, and are deterministic."""

import numpy as np
import pytest
import torch

from cascade_torch.camera.pinhole import Camera
from cascade_torch.learners import SoftTreeLearner, StageContext, StageLearner, supports_stage_context
from cascade_torch.learners.forest import FlatForest, fit_forest
from cascade_torch.learners.soft import SoftEnsemble, harden, heap_from_trees
from cascade_torch.model.cascade import CascadeConfig, CascadedPoseRegressor, CascadeFitter, FrameSet
from cascade_torch.ops.trees import ForestError, soft_leaf_weights, soft_path_matrix
from cascade_torch.render.raster import render
from cascade_torch.runtime.compile import FastCascade
from cascade_torch.skeleton.definition import Skeleton

CAM = Camera(width=64, height=53, fx=45.6875, fy=45.6875, cx=31.5, cy=26.0)
SMALL = dict(n_trees=3, depth=4, steps=30, hard_steps=10, relinearize_every=10, batch_size=64, n_jobs=1)


def _regression(n: int = 400, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, 12, generator=g)
    Y = torch.stack([2.0 * X[:, 0] + X[:, 1].sign(), X[:, 2] ** 2], 1)
    return X, Y


def _stage(n: int = 300, seed: int = 0):
    """A left-arm stage: poses off their truth on the arm's DOF, features that see the error."""
    sk = Skeleton.default()
    g = torch.Generator().manual_seed(seed)
    dofs = torch.tensor(sk.groups["left_arm"])
    q_star = sk.a_pose().expand(n, -1).clone()
    q_star[:, dofs] += 0.4 * torch.randn(n, dofs.numel(), generator=g)
    q = q_star.clone()
    q[:, dofs] -= 0.3 * torch.randn(n, dofs.numel(), generator=g)
    bones = sk.default_bones().expand(n, -1).contiguous()
    X = torch.cat([(q_star - q)[:, dofs] + 0.05 * torch.randn(n, dofs.numel(), generator=g),
                   torch.randn(n, 4, generator=g)], 1)
    ctx = StageContext(q=q, dofs=dofs, bones=bones, target_joints=sk.joints(q_star, bones),
                       output_scale=torch.ones(dofs.numel()), kinematics=sk)
    return X, (q_star - q)[:, dofs], ctx


def _loss(reg, X, ctx) -> float:
    with torch.no_grad():
        q = ctx.q.index_add(1, ctx.dofs, reg(X) * ctx.output_scale)
        d = ctx.kinematics.joints(q, ctx.bones) - ctx.target_joints
    return float((d * d).sum((1, 2)).double().mean())


def test_heap_trees_harden_back_to_the_forest():
    X, Y = _regression()
    forest = fit_forest(X, Y, n_trees=3, max_depth=4, max_features=0.5, min_samples_leaf=5, seed=1)
    ens = heap_from_trees(forest.runtime_tables().trees, 5)  # one level more than the forest: padding nodes
    hard = soft_leaf_weights(X, ens.feature, ens.threshold, None, soft_path_matrix(5))
    pred = (hard.reshape(X.shape[0], -1) @ ens.leaf.reshape(-1, 2)) / 3
    assert torch.allclose(pred, forest(X), atol=1e-5)
    back = harden(ens)
    flat = FlatForest(back.left, back.right, back.feature, back.threshold, back.value, X.shape[1])
    assert torch.equal(flat(X), forest(X))  # padding nodes removed, the same trees
    assert max(len(left) for left in back.left) <= max(len(left) for left in forest.runtime_tables().trees.left)


@pytest.mark.parametrize("warm_start", [True, False])
def test_fit_lowers_the_squared_error(warm_start):
    X, Y = _regression()
    learner = SoftTreeLearner(warm_start=warm_start, **SMALL)
    reg = learner.fit(X, Y, seed=3)
    assert isinstance(reg, FlatForest)
    mse = float(((reg(X) - Y) ** 2).sum(1).mean())
    assert learner.last_fit["loss_last"] < learner.last_fit["loss_first"]
    assert mse == pytest.approx(learner.last_fit["loss_last"], rel=1e-4)  # the deployed forest is what was fitted


def test_fit_stage_minimises_the_joint_loss_through_kinematics():
    X, Y, ctx = _stage()
    learner = SoftTreeLearner(warm_start=True, **SMALL)
    assert isinstance(learner, StageLearner) and supports_stage_context(learner)
    reg = learner.fit_stage(X, Y, 5, ctx)
    # the forest it started from, fitted on the angle residual
    warm = fit_forest(X, Y, kind=learner.warm_kind, n_trees=3, max_depth=4, max_features=learner.max_features,
                      min_samples_leaf=learner.min_samples_leaf, seed=5)
    zero = _loss(lambda x: torch.zeros(x.shape[0], Y.shape[1]), X, ctx)
    assert _loss(reg, X, ctx) < _loss(warm, X, ctx) < 0.8 * zero
    fit = learner.last_fit
    assert fit["loss_last"] == pytest.approx(_loss(reg, X, ctx), rel=1e-4)
    assert fit["final_error_cm"] <= fit["hardened_error_cm"] + 1e-9
    assert np.isfinite(fit["hardening_gap_cm"])


def test_exact_and_gauss_newton_losses_agree_on_the_direction():
    X, Y, ctx = _stage(seed=1)
    gn = SoftTreeLearner(warm_start=False, fk_loss="gauss_newton", **SMALL).fit_stage(X, Y, 2, ctx)
    ex = SoftTreeLearner(warm_start=False, fk_loss="exact", **SMALL).fit_stage(X, Y, 2, ctx)
    zero = _loss(lambda x: torch.zeros(x.shape[0], Y.shape[1]), X, ctx)
    assert _loss(gn, X, ctx) < 0.7 * zero and _loss(ex, X, ctx) < 0.7 * zero


def test_output_scale_is_the_step_per_output_unit():
    """Outputs in weighted units: the fitted forest times the scale is the same step."""
    X, Y, ctx = _stage(seed=2)
    w = torch.tensor([2.0, 0.5, 1.0, 4.0])
    scaled = StageContext(q=ctx.q, dofs=ctx.dofs, bones=ctx.bones, target_joints=ctx.target_joints,
                          output_scale=1.0 / w, kinematics=ctx.kinematics)
    reg = SoftTreeLearner(**SMALL).fit_stage(X, Y * w, 4, scaled)
    assert _loss(lambda x: reg(x) / w, X, ctx) < 0.8 * _loss(lambda x: torch.zeros(x.shape[0], 4), X, ctx)


def test_same_bits_whatever_the_thread_count():
    X, Y, ctx = _stage(seed=3)
    n = torch.get_num_threads()
    out = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        try:
            out.append(SoftTreeLearner(**SMALL).fit_stage(X, Y, 7, ctx).state_dict())
        finally:
            torch.set_num_threads(n)
    assert out[0].keys() == out[1].keys()
    for k in out[0]:
        assert torch.equal(out[0][k], out[1][k]), k
    again = SoftTreeLearner(**SMALL).fit_stage(X, Y, 7, ctx).state_dict()
    assert all(torch.equal(again[k], out[0][k]) for k in again)
    other = SoftTreeLearner(**SMALL).fit_stage(X, Y, 8, ctx).state_dict()
    assert not all(torch.equal(other[k], out[0][k]) for k in other if other[k].shape == out[0][k].shape)


def test_bad_values_are_refused_by_name():
    with pytest.raises(ForestError, match="depth"):
        SoftTreeLearner(depth=0)
    with pytest.raises(ForestError, match="fk_loss"):
        SoftTreeLearner(fk_loss="newton")
    X, Y, ctx = _stage(n=50)
    with pytest.raises(ForestError, match="context.q"):
        SoftTreeLearner(**SMALL).fit_stage(X[:40], Y[:40], 0, ctx)
    with pytest.raises(ForestError, match="finite"):
        SoftTreeLearner(**SMALL).fit(X.clone().fill_(float("nan")), Y, 0)
    with pytest.raises(ForestError, match="deeper"):
        heap_from_trees(fit_forest(X, Y, n_trees=1, max_depth=4, seed=0).runtime_tables().trees, 2)
    assert isinstance(SoftEnsemble(torch.zeros(1, 1, dtype=torch.long), torch.zeros(1, 1), torch.zeros(1, 2, 1)).depth,
                      int)


def test_a_soft_cascade_trains_saves_and_compiles(tmp_path):
    """The cascade hands the learner its stage context; the model saves, loads and packs like a forest's."""
    sk = Skeleton.default()
    g = torch.Generator().manual_seed(0)
    n = 60
    q = sk.a_pose().expand(n, -1).clone()
    q[:, 6:] += 0.2 * torch.randn(n, 32, generator=g)
    q[:, 2] = 2.0 + torch.rand(n, generator=g)
    bones = sk.default_bones().expand(n, -1).clone()
    depth, _ = render(q, bones, CAM)
    cfg = CascadeConfig(root_stages=1, torso_stages=1, limb_stages=1, n_features=20, seed=2, init_points=256,
                        state_update="in_sample")
    learner = SoftTreeLearner(**SMALL)
    fitter = CascadeFitter(cfg, learner, FrameSet(depth, q, bones, CAM))
    logs = [fitter.fit_stage() for _ in range(fitter.n_stages)]
    assert all("learner_hardening_gap_cm" in lg for lg in logs)
    assert logs[-1]["loss_after"] < logs[0]["loss_before"]
    model = fitter.model.eval()
    path = tmp_path / "soft.safetensors"
    model.save(path)
    loaded = CascadedPoseRegressor.load(path)
    fast = torch.jit.script(FastCascade.from_model(model))
    with torch.no_grad():
        q1, J1 = model(depth[:5])
        assert torch.equal(loaded(depth[:5])[0], q1)
        assert (fast(depth[:5])[0] - q1).abs().max() < 1e-5
    # bone lengths stay exact: the model outputs angles
    assert all(type(st.regressor).__name__ == "FlatForest" for st in model.stages)


def test_the_hydra_config_builds_the_learner():
    from cascade_torch.config.defaults import learner_defaults

    d = learner_defaults("soft")
    learner = SoftTreeLearner()
    assert learner.depth == d["depth"] and learner.steps == d["steps"]
