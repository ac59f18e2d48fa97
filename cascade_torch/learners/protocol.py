"""What a weak learner is, and what its fitted stage regressor hands to the cascade and the runtime.

A **learner** fits one cascade stage: ``fit(X (N, F) float32, Y (N, D) float32, seed)``
returns a fitted **stage regressor**. A learner that can also predict every training
row with only the members that did not see it (a bootstrap forest) implements
``fit_oob`` too (``OOBLearner``); the cascade's ``state_update="oob"`` needs one.
A learner that minimises the stage's joint loss itself, through forward kinematics,
instead of a squared error on ``Y`` (the soft trees of ``soft.py``) implements
``fit_stage(X, Y, seed, context)`` (``StageLearner``): the cascade then hands it a
``StageContext`` (the rows' current poses, the stage's DOF, bodies, the joints the
stage aims at and the skeleton's kinematics). Learners without it (hard forests,
ridge) are called exactly as before. A stage learner that can also give out-of-bag
predictions (soft trees with ``bootstrap: true``) implements
``fit_stage_oob(X, Y, seed, context)`` (``StageOOBLearner``), which the cascade's
``state_update="oob"`` calls instead of ``fit_oob`` for it.

A **stage regressor** is an ``nn.Module`` that scripts with ``torch.jit.script`` and
whose ``forward(x (B, F) float32) -> (B, D) float32`` is the stage's direction. It
declares three more things, so that neither the cascade nor the runtime reads its
private state:

- ``scale_outputs_(scale (D,))``: multiply every output column in place (a fit on
  column-weighted targets is turned back into the stage's units);
- ``runtime_tables()``: a typed record of what it computes, in a form the runtime
  can pack (``ForestTables``: trees whose weighted leaf values are summed;
  ``LinearTables``: ``clamp(x) @ W + b``);
- its checkpoint: ``state_dict()`` tensors plus JSON ``checkpoint_meta()``, rebuilt by
  the class method ``from_checkpoint(tensors, meta)``; classes are found by name
  through ``register_stage_regressor``.

A new learner therefore needs only a class implementing these, registered once; the
cascade and the runtime stay as they are.
"""

from dataclasses import dataclass
from typing import Any, Callable, Dict, Optional, Protocol, Tuple, Type, TypeVar, Union, runtime_checkable

import numpy as np
from torch import Tensor

from ..ops.trees import TreeArrays

__all__ = ["ForestTables", "LinearTables", "RuntimeTables", "StageRegressor", "Learner", "OOBLearner",
           "PartitionLearner", "supports_partition", "supports_oob", "Kinematics", "StageContext", "StageLearner",
           "supports_stage_context", "StageOOBLearner", "supports_stage_oob", "register_stage_regressor", "stage_regressor_class", "stage_regressor_kinds"]

ArrayLike = Union[np.ndarray, Tensor]


@dataclass(frozen=True)
class ForestTables:
    """A fitted forest for the runtime: ``out(x) = sum_t tree_weight[t] * value_t(leaf_t(x))``.

    Attributes:
        trees: per-tree scikit-learn arrays (``TreeArrays``): thresholds float32
            (``x <= t`` goes left), values (n_nodes, D) float32 (leaf rows meaningful).
        tree_weight: (T,) factor on each tree's leaf value (1 / T for a mean).
        n_features: F, input columns the feature indices refer to.
    """

    trees: TreeArrays
    tree_weight: Tuple[float, ...]
    n_features: int

    @property
    def out_dim(self) -> int:
        return int(self.trees.value[0].shape[1])


@dataclass(frozen=True)
class LinearTables:
    """A fitted linear regressor for the runtime: ``out(x) = clamp(x, -clip, clip) @ weight + bias``.

    Attributes:
        weight: (F, D) float32.
        bias: (D,) float32.
        clip: features are clamped to ``[-clip, clip]`` first.
    """

    weight: Tensor
    bias: Tensor
    clip: float


RuntimeTables = Union[ForestTables, LinearTables]


@runtime_checkable
class StageRegressor(Protocol):
    """A fitted weak learner of one stage (an ``nn.Module``; see the module docstring)."""

    def __call__(self, x: Tensor) -> Tensor:
        """(B, F) float32 features -> (B, D) float32 direction."""
        ...

    def scale_outputs_(self, scale: Tensor) -> "StageRegressor":
        """Multiply every output column by ``scale`` (D,) in place; returns self."""
        ...

    def runtime_tables(self) -> RuntimeTables:
        """What the regressor computes, as a record the runtime packs."""
        ...

    def checkpoint_meta(self) -> Dict[str, Any]:
        """JSON-able keywords ``from_checkpoint`` needs besides ``state_dict()``."""
        ...


@runtime_checkable
class Learner(Protocol):
    """What the cascade trainer calls once per stage."""

    def fit(self, X: ArrayLike, Y: ArrayLike, seed: int) -> StageRegressor:
        """Fit on (N, F) features and (N, D) targets with this stage's seed."""
        ...


@runtime_checkable
class OOBLearner(Learner, Protocol):
    """A learner that also returns out-of-bag predictions of its training rows."""

    def fit_oob(self, X: ArrayLike, Y: ArrayLike, seed: int) -> Tuple[StageRegressor, Tensor]:
        """Like ``fit``, plus (N, D) float32 predictions of each row by the members that did not see it."""
        ...


@runtime_checkable
class PartitionLearner(Learner, Protocol):
    """A learner whose fitted regressor is a partition with leaf values (a forest): it says
    which rows each member drew, and the regressor takes new leaf values
    (``leaf_ids(x) -> (B * T,)``, ``set_leaf_values_(values)``), so the cascade can refit
    the leaves on its own loss (``model.leaves``)."""

    def fit_partition(self, X: ArrayLike, Y: ArrayLike, seed: int) -> Tuple[StageRegressor, Tensor]:
        """Like ``fit``, plus (N, T) int32 counts of how often member t drew row i."""
        ...


def supports_partition(learner: Any) -> bool:
    """Whether ``learner`` implements ``fit_partition`` (``PartitionLearner``)."""
    return callable(getattr(learner, "fit_partition", None))


def supports_oob(learner: Any) -> bool:
    """Whether ``learner`` implements ``fit_oob`` (``OOBLearner``)."""
    return callable(getattr(learner, "fit_oob", None))


@runtime_checkable
class Kinematics(Protocol):
    """Forward kinematics as a stage context hands it out (``skeleton.definition.Skeleton`` is one)."""

    def joints(self, q: Tensor, bones: Tensor) -> Tensor:
        """(B, 38) poses, (B, n_bones) bodies -> (B, J, 3) joint positions, metres (differentiable in q)."""
        ...

    def joints_and_jacobian(self, q: Tensor, bones: Tensor, out: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        """(B, J, 3) joints and the (B, 3 J, 38) Jacobian dJ/dq from one pass."""
        ...


@dataclass(frozen=True)
class StageContext:
    """What one cascade stage fits against, for a learner that minimises its joint loss itself.

    The stage's loss of a direction ``T(x)`` is ``sum_i ||J(q_i + dq_i) - J*_i||^2`` with
    ``dq_i[dofs] = output_scale * T(x_i)`` (the other DOF unchanged): the learner's outputs
    keep the units of ``Y`` (the cascade scales them back with ``scale_outputs_`` as for any
    learner), ``output_scale`` turns them into DOF steps.

    Attributes:
        q: (N, 38) float32 current poses of the rows of ``X``.
        dofs: (D,) long DOF indices the stage moves (the columns of ``Y``).
        bones: (N, n_bones) float32 bodies of those rows.
        target_joints: (N, J, 3) float32 joints the stage aims at (the objective's own
            ground truth of the stage, see ``Objective.stage_joints``).
        output_scale: (D,) float32 DOF step per unit of each output column.
        kinematics: forward kinematics of the skeleton (``Kinematics``).
        progress: optional ``progress(step, done, total)`` hook of the trainer's progress bar.
    """

    q: Tensor
    dofs: Tensor
    bones: Tensor
    target_joints: Tensor
    output_scale: Tensor
    kinematics: Kinematics
    progress: Optional[Callable[[str, int, int], None]] = None


@runtime_checkable
class StageLearner(Learner, Protocol):
    """A learner fitted on the stage's joint loss through forward kinematics (see ``StageContext``)."""

    def fit_stage(self, X: ArrayLike, Y: ArrayLike, seed: int, context: StageContext) -> StageRegressor:
        """Fit on (N, F) features against ``context`` (``Y`` (N, D): the objective's target, e.g. for a warm start)."""
        ...


def supports_stage_context(learner: Any) -> bool:
    """Whether ``learner`` implements ``fit_stage`` (``StageLearner``)."""
    return callable(getattr(learner, "fit_stage", None))


@runtime_checkable
class StageOOBLearner(StageLearner, Protocol):
    """A ``StageLearner`` that also returns out-of-bag predictions of its training rows."""

    def fit_stage_oob(self, X: ArrayLike, Y: ArrayLike, seed: int, context: StageContext
                      ) -> Tuple[StageRegressor, Tensor]:
        """Like ``fit_stage``, plus (N, D) float32 predictions of each row by the members that did not see it
        (in the units of ``Y``, like the regressor's outputs)."""
        ...


def supports_stage_oob(learner: Any) -> bool:
    """Whether ``learner`` implements ``fit_stage_oob`` (``StageOOBLearner``)."""
    return callable(getattr(learner, "fit_stage_oob", None))


# --------------------------------------------------------------------------- checkpoint kinds

_KINDS: Dict[str, Type[Any]] = {}
_T = TypeVar("_T", bound=type)


def register_stage_regressor(cls: _T) -> _T:
    """Class decorator: checkpoints name the regressor by ``cls.__name__`` and rebuild it with
    ``cls.from_checkpoint(tensors, meta)``."""
    if not callable(getattr(cls, "from_checkpoint", None)):
        raise TypeError(f"{cls.__name__} has no from_checkpoint(tensors, meta) class method")
    _KINDS[cls.__name__] = cls
    return cls


def stage_regressor_class(kind: str) -> Type[Any]:
    """The registered class of checkpoint kind ``kind``.

    Raises:
        KeyError: no class of that name is registered.
    """
    return _KINDS[kind]


def stage_regressor_kinds() -> Tuple[str, ...]:
    """Names of the registered stage regressor classes."""
    return tuple(_KINDS)
