"""Weak learners of the cascade and the protocol they follow (``protocol.py``).

A learner's ``fit(X (N, F) float32, Y (N, D) float32, seed)`` returns a stage
regressor: an ``nn.Module`` whose ``forward(X (N, F))`` returns ``(N, D)``, which
scripts with ``torch.jit.script`` and declares ``scale_outputs_``,
``runtime_tables`` and its checkpoint (see ``protocol.StageRegressor``). The
paper's learner is the hard random forest of ``forest.py``; ``linear.py`` is a
light ridge-regression stand-in; ``soft.py`` fits soft decision-tree ensembles on the
stage's joint loss through forward kinematics and hands back their hard forest.
"""

from ..ops.trees import ForestError
from .forest import FlatForest, ForestLearner, fit_forest
from .linear import LinearLearner, LinearStageRegressor
from .soft import SoftTreeLearner
from .protocol import (
                       ForestTables,
                       Learner,
                       LinearTables,
                       OOBLearner,
                       RuntimeTables,
                       StageContext,
                       StageLearner,
                       StageOOBLearner,
                       StageRegressor,
                       register_stage_regressor,
                       stage_regressor_class,
                       supports_oob,
                       supports_stage_context,
                       supports_stage_oob,
)

__all__ = ["Learner", "OOBLearner", "StageRegressor", "RuntimeTables", "ForestTables", "LinearTables",
           "supports_oob", "register_stage_regressor", "stage_regressor_class", "FlatForest", "ForestError",
           "ForestLearner", "fit_forest", "LinearLearner", "LinearStageRegressor", "SoftTreeLearner", "StageContext",
           "StageLearner", "supports_stage_context", "StageOOBLearner", "supports_stage_oob"]
