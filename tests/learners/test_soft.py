"""learners.soft: soft trees fit the joint loss through FK, harden exactly, bag for out-of-bag
predictions, and are deterministic."""

import dataclasses

import numpy as np
import pytest
import torch

from cascade_torch.camera.pinhole import Camera
from cascade_torch.learners import (SoftTreeLearner, StageContext, StageLearner, StageOOBLearner,
                                    supports_stage_context, supports_stage_oob)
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


def _at_one_and_two_threads(fit):
    """`fit()` run with torch at 1 and then 2 threads (the caller's count restored): both results."""
    n = torch.get_num_threads()
    out = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        try:
            out.append(fit())
        finally:
            torch.set_num_threads(n)
    return out


def test_same_bits_whatever_the_thread_count():
    X, Y, ctx = _stage(seed=3)
    out = _at_one_and_two_threads(lambda: SoftTreeLearner(**SMALL).fit_stage(X, Y, 7, ctx).state_dict())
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


def _frames(seed: int, n: int = 60):
    """n rendered frames of perturbed A-poses 2-3 m from the camera: depth, q, bones."""
    sk = Skeleton.default()
    g = torch.Generator().manual_seed(seed)
    q = sk.a_pose().expand(n, -1).clone()
    q[:, 6:] += 0.2 * torch.randn(n, 32, generator=g)
    q[:, 2] = 2.0 + torch.rand(n, generator=g)
    bones = sk.default_bones().expand(n, -1).clone()
    depth, _ = render(q, bones, CAM)
    return depth, q, bones


def test_a_soft_cascade_trains_saves_and_compiles(tmp_path):
    """The cascade hands the learner its stage context; the model saves, loads and packs like a forest's."""
    depth, q, bones = _frames(seed=0)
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


BAGGED = dict(SMALL, bootstrap=True, max_samples=0.6)


def _one_tree(forest: FlatForest, t: int, n_features: int) -> FlatForest:
    """Tree t of a fitted forest, alone (its deployed arrays)."""
    trees = forest.runtime_tables().trees
    return FlatForest(trees.left[t:t + 1], trees.right[t:t + 1], trees.feature[t:t + 1],
                      trees.threshold[t:t + 1], trees.value[t:t + 1], n_features)


def test_oob_predictions_are_the_mean_of_the_trees_that_missed_the_row():
    X, Y, ctx = _stage(seed=4)
    learner = SoftTreeLearner(**BAGGED)
    assert supports_stage_oob(learner) and isinstance(learner, StageOOBLearner)
    reg, oob = learner.fit_stage_oob(X, Y, 3, ctx)
    inbag = learner.last_fit["inbag"]
    N, T = inbag.shape
    assert (N, T) == (X.shape[0], 3) and oob.shape == Y.shape and oob.dtype == torch.float32
    assert (inbag.sum(0) == round(0.6 * N)).all()  # max_samples rows per tree, with replacement
    with torch.no_grad():
        per_tree = torch.stack([_one_tree(reg, t, X.shape[1])(X) for t in range(T)], 1).double()  # (N, T, D)
        assert torch.allclose(per_tree.mean(1).float(), reg(X), atol=1e-6)  # the forest is the trees' mean
    missed = inbag == 0
    assert missed.any(1).float().mean() > 0.7 and not missed.all()
    for i in range(N):
        trees = per_tree[i, missed[i]] if missed[i].any() else per_tree[i]  # every sample drew it: all trees
        assert torch.allclose(oob[i].double(), trees.mean(0), atol=1e-6), i
    fit = learner.last_fit
    assert fit["oob_error_cm"] > fit["final_error_cm"]  # in-sample looks better than it is
    assert fit["loss_curve_steps"] == [0, 10, 20, 30, 40] and len(fit["loss_curve"]) == 5


def test_no_tree_that_makes_a_rows_oob_prediction_saw_the_row():
    """Move one row's target: its out-of-bag prediction keeps its bits, the in-sample one does not."""
    X, Y, ctx = _stage(seed=5)
    learner = SoftTreeLearner(**BAGGED)
    reg, oob = learner.fit_stage_oob(X, Y, 9, ctx)
    inbag = learner.last_fit["inbag"]
    r = int(torch.nonzero((inbag > 0).any(1) & (inbag == 0).any(1))[0])
    target = ctx.target_joints.clone()
    target[r] += 0.3
    Y2 = Y.clone()
    Y2[r] += 1.0
    moved = dataclasses.replace(ctx, target_joints=target)
    reg2, oob2 = SoftTreeLearner(**BAGGED).fit_stage_oob(X, Y2, 9, moved)
    assert torch.equal(oob2[r], oob[r])
    with torch.no_grad():
        assert not torch.equal(reg2(X[r:r + 1]), reg(X[r:r + 1]))


def test_bagged_fits_same_bits_whatever_the_thread_count():
    X, Y, ctx = _stage(seed=6)

    def fit():
        reg, oob = SoftTreeLearner(**BAGGED).fit_stage_oob(X, Y, 7, ctx)
        return reg.state_dict(), oob

    out = _at_one_and_two_threads(fit)
    assert torch.equal(out[0][1], out[1][1])
    assert all(torch.equal(out[0][0][k], out[1][0][k]) for k in out[0][0])
    # fit_stage with bootstrap is the same forest, without the out-of-bag pass
    plain = SoftTreeLearner(**BAGGED).fit_stage(X, Y, 7, ctx).state_dict()
    assert all(torch.equal(plain[k], out[0][0][k]) for k in plain)


def test_fit_oob_on_a_squared_error_and_the_bootstrap_it_needs():
    X, Y = _regression(300)
    reg, oob = SoftTreeLearner(**BAGGED).fit_oob(X, Y, 2)
    with torch.no_grad():
        inside, outside = float(((reg(X) - Y) ** 2).mean()), float(((oob - Y) ** 2).mean())
    assert inside < outside < float(((Y - Y.mean(0)) ** 2).mean())
    with pytest.raises(ForestError, match="bootstrap"):
        SoftTreeLearner(**SMALL).fit_oob(X, Y, 2)
    with pytest.raises(ForestError, match="max_samples"):
        SoftTreeLearner(max_samples=0.5)
    with pytest.raises(ForestError, match="max_samples"):
        SoftTreeLearner(**dict(BAGGED, max_samples=301)).fit(X, Y, 0)


def test_a_soft_cascade_with_out_of_bag_updates_trains():
    """state_update=oob with bagged soft trees: the cascade moves its training poses by the out-of-bag means."""
    depth, q, bones = _frames(seed=1)
    cfg = CascadeConfig(root_stages=1, torso_stages=1, limb_stages=1, n_features=20, seed=2, init_points=256,
                        state_update="oob")
    fitter = CascadeFitter(cfg, SoftTreeLearner(**dict(BAGGED, max_samples=None)), FrameSet(depth, q, bones, CAM))
    logs = [fitter.fit_stage() for _ in range(fitter.n_stages)]
    assert all(lg["learner_oob_error_cm"] > 0 and lg["learner_curve"]["step"][-1] == 40 for lg in logs)
    assert logs[-1]["loss_after"] < logs[0]["loss_before"]
    # the training poses moved by the out-of-bag predictions: worse than the model's own in-sample ones
    with torch.no_grad():
        _, J = fitter.model.eval()(depth, bones)
    in_sample = float((J - fitter._train.gt).norm(dim=-1).mean()) * 100
    assert logs[-1]["train"]["mean_joint_error_cm"] > in_sample
    with pytest.raises(ValueError, match="fit_stage_oob"):
        CascadeFitter(cfg, _NoOOBStageLearner(**SMALL), FrameSet(depth, q, bones, CAM)).fit_stage()


class _NoOOBStageLearner(SoftTreeLearner):
    """A stage learner without fit_stage_oob (the cascade must say so, not fall back to fit_oob)."""

    fit_stage_oob = None


def test_the_hydra_config_builds_the_learner():
    from cascade_torch.config.defaults import learner_defaults

    d = learner_defaults("soft")
    learner = SoftTreeLearner()
    assert learner.depth == d["depth"] and learner.steps == d["steps"]
