"""Ridge regression as the weak learner: a light stand-in for forests (tests, quick runs).

``LinearLearner.fit`` solves ridge regression on features clamped to [-10, 10] (probes
off the body read +-97.5 m, which would dominate a linear fit) and returns a
``LinearStageRegressor`` computing ``clamp(x, -10, 10) @ W + b``.
"""

from typing import Any, Dict, Mapping

import torch
from torch import Tensor, nn

from .protocol import LinearTables, register_stage_regressor

__all__ = ["LinearStageRegressor", "LinearLearner", "FEATURE_CLIP"]

# features are clamped to +-FEATURE_CLIP before the linear map
FEATURE_CLIP = 10.0


@register_stage_regressor
class LinearStageRegressor(nn.Module):
    """Ridge-regression weak learner `X W + b` (a light stand-in for forests in tests).

    Buffers: ``weight`` (F, D) float32, ``bias`` (D,) float32.
    """

    def __init__(self, weight: Tensor, bias: Tensor) -> None:
        super().__init__()
        self.register_buffer("weight", weight.float().contiguous())
        self.register_buffer("bias", bias.float().contiguous())

    def forward(self, x: Tensor) -> Tensor:
        """(B, F) float32 features -> (B, D) float32."""
        return torch.addmm(self.bias, x.clamp(-FEATURE_CLIP, FEATURE_CLIP), self.weight)

    @torch.jit.unused
    def scale_outputs_(self, scale: Tensor) -> "LinearStageRegressor":
        """Multiply every output column by `scale` (D,) in place."""
        self.weight.mul_(scale[None, :])
        self.bias.mul_(scale)
        return self

    @torch.jit.unused
    def runtime_tables(self) -> LinearTables:
        """Weight, bias and feature clip for the runtime."""
        return LinearTables(self.weight, self.bias, FEATURE_CLIP)

    @torch.jit.unused
    def checkpoint_meta(self) -> Dict[str, Any]:
        """Nothing besides the tensors."""
        return {}

    @classmethod
    def from_checkpoint(cls, tensors: Mapping[str, Tensor], meta: Mapping[str, Any]) -> "LinearStageRegressor":
        """Rebuild from the ``weight`` and ``bias`` tensors of a checkpoint."""
        return cls(tensors["weight"], tensors["bias"])


class LinearLearner:
    """Fits `LinearStageRegressor` by ridge regression on clamped features.

    Hydra: ``_target_: cascade_torch.learners.linear.LinearLearner`` (configs of older runs
    that name it by its old paths are migrated by `cascade_torch.config.migrate_targets`).
    """

    def __init__(self, ridge: float = 1e-3) -> None:
        self.ridge = float(ridge)

    def fit(self, X: Tensor, Y: Tensor, seed: int = 0) -> LinearStageRegressor:
        """Fit on (N, F) features and (N, D) targets; deterministic, so ``seed`` is unused."""
        x = X.double().clamp(-FEATURE_CLIP, FEATURE_CLIP)
        mx, my = x.mean(0), Y.double().mean(0)
        xc, yc = x - mx, Y.double() - my
        A = xc.T @ xc + self.ridge * x.shape[0] * torch.eye(x.shape[1], dtype=torch.float64)
        W = torch.linalg.solve(A, xc.T @ yc)
        return LinearStageRegressor(W, my - mx @ W)
