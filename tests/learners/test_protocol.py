"""learners.protocol: a learner written outside the cascade and the runtime trains, saves, loads and compiles."""

from typing import Any, Dict, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from cascade_torch.camera.pinhole import Camera
from cascade_torch.learners import (FlatForest, ForestLearner, ForestTables, Learner, LinearLearner, LinearTables,
                                    OOBLearner, SoftTreeLearner, StageLearner, StageRegressor,
                                    register_stage_regressor, supports_oob, supports_stage_context)
from cascade_torch.model.cascade import CascadeConfig, CascadedPoseRegressor, CascadeFitter, FrameSet
from cascade_torch.ops.trees import TreeArrays
from cascade_torch.render.raster import render
from cascade_torch.runtime.compile import FastCascade
from cascade_torch.skeleton.definition import Skeleton

CAM = Camera(width=64, height=53, fx=45.6875, fy=45.6875, cx=31.5, cy=26.0)


@register_stage_regressor
class StumpRegressor(nn.Module):
    """One split on one feature: left mean / right mean (a depth-1 tree)."""

    def __init__(self, feature: int, threshold: float, left: Tensor, right: Tensor) -> None:
        super().__init__()
        self.feature = int(feature)
        self.register_buffer("threshold", torch.tensor(float(threshold), dtype=torch.float32))
        self.register_buffer("left", left.float().contiguous())
        self.register_buffer("right", right.float().contiguous())

    def forward(self, x: Tensor) -> Tensor:
        go_left = (x[:, self.feature] <= self.threshold).unsqueeze(1)
        return torch.where(go_left, self.left, self.right)

    @torch.jit.unused
    def scale_outputs_(self, scale: Tensor) -> "StumpRegressor":
        self.left.mul_(scale)
        self.right.mul_(scale)
        return self

    @torch.jit.unused
    def runtime_tables(self) -> ForestTables:
        value = torch.stack([torch.zeros_like(self.left), self.left, self.right]).double().numpy()
        trees = TreeArrays([np.array([1, -1, -1])], [np.array([2, -1, -1])], [np.array([self.feature, -2, -2])],
                           [np.array([float(self.threshold), -2.0, -2.0], dtype=np.float32)], [value])
        return ForestTables(trees, (1.0,), 0)

    @torch.jit.unused
    def checkpoint_meta(self) -> Dict[str, Any]:
        return {"feature": self.feature}

    @classmethod
    def from_checkpoint(cls, tensors: Mapping[str, Tensor], meta: Mapping[str, Any]) -> "StumpRegressor":
        return cls(meta["feature"], float(tensors["threshold"]), tensors["left"], tensors["right"])


class StumpLearner:
    def fit(self, X: Tensor, Y: Tensor, seed: int) -> StumpRegressor:
        j = int(seed) % X.shape[1]
        t = float(X[:, j].median())
        m = X[:, j] <= t
        left = Y[m].mean(0) if m.any() else Y.mean(0)
        right = Y[~m].mean(0) if (~m).any() else Y.mean(0)
        return StumpRegressor(j, t, left, right)


def test_protocols_describe_the_learners():
    assert isinstance(ForestLearner(), OOBLearner) and supports_oob(ForestLearner())
    assert isinstance(LinearLearner(), Learner) and not supports_oob(LinearLearner())
    assert isinstance(StumpLearner(), Learner) and not isinstance(StumpLearner(), OOBLearner)
    # only the soft trees take the stage context; the forests and ridge are called as before
    assert isinstance(SoftTreeLearner(), StageLearner) and supports_stage_context(SoftTreeLearner())
    assert not any(supports_stage_context(lr) for lr in (ForestLearner(), LinearLearner(), StumpLearner()))
    x, y = torch.randn(50, 4), torch.randn(50, 2)
    for reg in (ForestLearner(n_trees=2, max_depth=3).fit(x, y, seed=0), LinearLearner().fit(x, y, seed=0)):
        assert isinstance(reg, StageRegressor)
    assert isinstance(ForestLearner(n_trees=2, max_depth=3).fit(x, y, seed=0).runtime_tables(), ForestTables)
    assert isinstance(LinearLearner().fit(x, y, seed=0).runtime_tables(), LinearTables)
    assert isinstance(FlatForest.from_checkpoint(ForestLearner(n_trees=2).fit(x, y, seed=0).state_dict(), {}),
                      FlatForest)


def test_a_new_learner_needs_no_change_to_cascade_or_runtime(tmp_path):
    sk = Skeleton.default()
    g = torch.Generator().manual_seed(0)
    n = 60
    q = sk.a_pose().expand(n, -1).clone()
    q[:, 6:] += 0.2 * torch.randn(n, 32, generator=g)
    q[:, 2] = 2.0 + torch.rand(n, generator=g)
    bones = sk.default_bones().expand(n, -1).clone()
    depth, _ = render(q, bones, CAM)
    cfg = CascadeConfig(root_stages=1, torso_stages=1, limb_stages=1, n_features=20, seed=2, init_points=256,
                        state_update="in_sample",
                        target_weight="joint_metric")
    fitter = CascadeFitter(cfg, StumpLearner(), FrameSet(depth, q, bones, CAM))
    while not fitter.done:
        fitter.fit_stage()
    model = fitter.model.eval()
    path = tmp_path / "stump.safetensors"
    model.save(path)
    loaded = CascadedPoseRegressor.load(path)
    fast = torch.jit.script(FastCascade.from_model(model))
    with torch.no_grad():
        q1, _ = model(depth[:5])
        assert torch.equal(loaded(depth[:5])[0], q1)
        assert (fast(depth[:5])[0] - q1).abs().max() < 1e-5
        assert (fast(depth[:1])[0] - q1[:1]).abs().max() < 1e-5
