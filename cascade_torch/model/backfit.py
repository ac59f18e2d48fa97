"""Back-fitting: every stage's leaf values fine-tuned together on the final joint loss.

The cascade is fitted greedily: stage s is fitted on the residuals the stages before it
left and is never revisited. Once the cascade is built, `backfit` revisits all of them
at once. Held at the features the model computes on each training frame (nearest-pixel
probes have no gradient), every stage routes every frame to one leaf per tree, so the
stage's step is linear in its leaf values,

    step_s(i) = beta_s / T_s * sum_t L_s[leaf_{s,t}(i)]              (D_s DOF of stage s)

and the final state is the initial one plus every stage's step on its DOF, composed as
the model composes them (`index_add` on the stage's DOF, `CascadedPoseRegressor.forward`):

    q_final(i) = q_0(i) + sum_s scatter_{dofs_s}(step_s(i)).

Back-fitting minimises the mean Eq. 2 loss `sum_j ||J(q_final(i))_j - J*_ij||^2` over
the training frames with respect to all leaf values `L_s` jointly (Adam on seeded
minibatches, float64, gradients through the skeleton's forward kinematics), then writes
the chosen values into the forests (`FlatForest.set_leaf_values_`). Only leaf values
change: the trees, the features, the checkpoint layout, the runtime packer and the
exported file are those of the forests as fitted. Bone lengths stay exact: the leaves are
still angles (for the angle objectives) and the joints come from FK.

The approximation (the issue's): the features of stage s are computed under the pose after
stage s - 1, so new leaves in earlier stages would move later stages' probes and change
their routing. The routing is held at the one of the cascade as fitted. Every epoch is
therefore also judged honestly on the validation frames by running the stages again with
the new leaves (features recomputed from the new poses, `replay`), and the epoch with the
lowest such validation error is kept - the cascade as fitted (epoch 0) included, so
back-fitting never makes the validation error worse. The test split is never looked at.
`reroute_every = k > 0` lifts the approximation every k epochs: the training frames are
routed again through the stages with the current leaves, features recomputed.

Routing of the training frames comes from `replay` of the stages on the training frames
from their initial poses, the path the model itself takes on them: for
`state_update="in_sample"` the fitter's own trajectory, for `"oob"` the in-sample one
(which the out-of-bag fit never followed; its leaves fit their own frames closely there).

Determinism: one intra-op thread throughout (`learners.soft.single_thread`), float64
sums, minibatches from a generator seeded by the cascade's seed, and means over all
frames as exact sums (`evaluation.metrics.exact_mean`), so the same cascade and settings
give the same leaf bits at any caller's thread count; run after the last stage's
checkpoint, a killed back-fit redone from it ends with the same bytes.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from ..config.constraints import BACKFIT, ConfigError, check
from ..config.defaults import node_defaults
from ..evaluation.metrics import exact_mean
from ..learners.soft import Adam, single_thread
from .features import stage_features
from .objectives import Objective

__all__ = ["BackfitConfig", "Routing", "backfit", "replay", "route", "final_states", "check_stages"]

BACKFIT_NODE = "trainer.callbacks.backfit"
"""Where the settings live in the train config (conf/trainer/default.yaml)."""


def _default(name: str) -> Any:
    """A field whose default is `trainer.callbacks.backfit.<name>` of the default train config."""
    return dataclasses.field(default_factory=lambda: node_defaults(BACKFIT_NODE)[name])


def _config_error(key: str, message: str) -> ConfigError:
    return ConfigError(f"{BACKFIT_NODE}.{key}", message)


@dataclass
class BackfitConfig:
    """Settings of `backfit` (defaults: conf/trainer/default.yaml, `trainer.callbacks.backfit`).

    Attributes:
        epochs: passes over the training frames (0: nothing changes).
        lr: Adam's step on the leaf values, in the DOF's units (radians; metres for a
            translation), before the stage's `beta / T` scaling.
        batch_size: training frames per Adam step.
        patience: epochs without a lower replayed validation error before stopping.
        reroute_every: 0 holds every frame's routing where the fitted cascade sends it
            throughout (the issue's approximation); k > 0 routes the frames again through
            the stages with the current leaves (features recomputed) before every k-th
            epoch after the first, so the fit follows the poses the model now produces.
    """

    epochs: int = _default("epochs")
    lr: float = _default("lr")
    batch_size: int = _default("batch_size")
    patience: int = _default("patience")
    reroute_every: int = _default("reroute_every")

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise `ConfigError` (a ValueError) naming the first bad key (`config.constraints.BACKFIT`)."""
        check(BACKFIT, dataclasses.asdict(self), error=_config_error)


@dataclass
class Routing:
    """Where each frame of a frame set lands in every stage's trees, with the rest fixed.

    Attributes:
        state0: (N, ...) float64 initial states (the objective's state layout).
        leaves: per stage (N, T_s) long rows of the stage's `leaf_value` each frame reaches.
        gt: (N, J, 3) float64 true joints.
        bones: (N, n_bones) float64 bodies.
    """

    state0: Tensor
    leaves: List[Tensor]
    gt: Tensor
    bones: Tensor

    def __len__(self) -> int:
        return int(self.state0.shape[0])


def check_stages(stages: Sequence[nn.Module]) -> None:
    """Refuse stages whose regressor has no leaves to back-fit (only flat forests have them).

    Raises:
        ValueError: naming the first such stage and its regressor.
    """
    for i, st in enumerate(stages):
        reg = st.regressor
        if not (hasattr(reg, "leaf_ids") and hasattr(reg, "set_leaf_values_") and hasattr(reg, "leaf_value")):
            raise ValueError(f"back-fitting needs forest stages (hard forests or soft trees, both deployed as "
                             f"FlatForest); stage {i} has a {type(reg).__name__}: set "
                             f"{BACKFIT_NODE}.enabled=false or use another learner")


def replay(objective: Objective, stages: Sequence[nn.Module], state0: Tensor, frames: Any, camera: Any,
           collect: bool = False) -> Tuple[Tensor, List[Tensor]]:
    """Run the stages on `frames` as the fitter moves its states: features under the current
    state (recomputed at every stage), the regressor's step times beta on the stage's DOF.

    Args:
        objective: the cascade's objective (frames, state update).
        stages: the model's `Stage`s, in order.
        state0: (N, ...) float32 initial states.
        frames: a `FrameSet` (depth, bones).
        camera: the frames' camera.
        collect: also return the leaf rows every frame reaches in every stage's trees.

    Returns:
        (N, ...) float32 final states, and per stage (N, T_s) long leaf rows (empty
        unless `collect`).
    """
    state, leaves = state0, []
    for st in stages:
        X = stage_features(objective, st.spec(), state, frames.bones, frames.depth, camera,
                           mode=st.feature_mode_name(), clip=st.feature_clip)
        with torch.no_grad():
            G = st.regressor(X).float()
            if collect:
                leaves.append(st.regressor.leaf_ids(X).view(X.shape[0], -1).long())
        state = objective.apply(state, st.dofs, float(st.beta) * G)
    return state, leaves


def route(objective: Objective, stages: Sequence[nn.Module], state0: Tensor, frames: Any, camera: Any,
          gt: Tensor) -> Routing:
    """The `Routing` of `frames` through the stages as they are (see `replay`)."""
    _, leaves = replay(objective, stages, state0, frames, camera, collect=True)
    bones = frames.bones if frames.bones.dim() == 2 else frames.bones.expand(state0.shape[0], -1)
    return Routing(state0.double(), leaves, gt.double(), bones.double())


def final_states(stages: Sequence[nn.Module], values: Sequence[Tensor], routing: Routing,
                 rows: Optional[Tensor] = None) -> Tensor:
    """q_final of the module docstring: (B, ...) float64 final states of the routed frames `rows`.

    Differentiable in `values` (index_select's backward is an index_add, whose CPU sums run
    in index order).

    Args:
        stages: the model's stages (their `dofs` and `beta`).
        values: per stage (L_s, D_s) float64 leaf values.
        routing: the frames' routing.
        rows: (B,) long frames; None = all.
    """
    s0 = routing.state0 if rows is None else routing.state0[rows]
    B = s0.shape[0]
    flat = s0.reshape(B, -1)
    for st, v, ids in zip(stages, values, routing.leaves):
        ids = ids if rows is None else ids[rows]
        T = ids.shape[1]
        step = v.index_select(0, ids.reshape(-1)).view(B, T, -1).mean(1)  # the forest's mean over trees
        flat = flat.index_add(1, st.dofs, float(st.beta) * step)
    return flat.reshape(s0.shape)


def _frame_losses(objective: Objective, stages: Sequence[nn.Module], values: Sequence[Tensor], routing: Routing,
                  rows: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """(B,) Eq. 2 losses (m^2) and (B, J) joint errors (m) of the routed frames `rows`."""
    state = final_states(stages, values, routing, rows)
    gt = routing.gt if rows is None else routing.gt[rows]
    bones = routing.bones if rows is None else routing.bones[rows]
    d = objective.joints(state, bones) - gt
    return (d * d).sum((1, 2)), d.detach().norm(dim=-1)


def _evaluate(objective: Objective, stages: Sequence[nn.Module], values: Sequence[Tensor], routing: Routing,
              chunk: int = 2048) -> Dict[str, float]:
    """Mean Eq. 2 loss (m^2) and mean joint error (cm) of all routed frames, routing fixed."""
    losses, errs = [], []
    with torch.no_grad():
        for s in range(0, len(routing), chunk):
            rows = torch.arange(s, min(len(routing), s + chunk))
            loss, err = _frame_losses(objective, stages, values, routing, rows)
            losses.append(loss)
            errs.append(err)
    return {"loss": exact_mean(torch.cat(losses)), "error_cm": exact_mean(torch.cat(errs)) * 100.0}


def backfit(objective: Objective, stages: Sequence[nn.Module], train: Routing, cfg: BackfitConfig, seed: int,
            validate: Optional[Callable[[], float]] = None, val: Optional[Routing] = None,
            reroute: Optional[Callable[[], Tuple[Routing, Optional[Routing]]]] = None,
            on_epoch: Optional[Callable[[Dict[str, Any]], None]] = None) -> Dict[str, Any]:
    """Fine-tune every stage's leaf values on the final joint loss of the training frames; in place.

    Args:
        objective: the cascade's objective (its `joints`: FK for the angle objectives).
        stages: the model's stages; their regressors' leaf values are replaced by the
            chosen epoch's (the trees stay).
        train: the training frames' `Routing`.
        cfg: the settings.
        seed: seeds the minibatch order.
        validate: the validation error (cm) of the stages as they are now, features
            recomputed (`replay`); called once before the first epoch and after every
            epoch with that epoch's leaves in the stages; picks the epoch kept. None: the
            last epoch is kept.
        val: the validation frames' `Routing`, for their loss with the routing held
            fixed (`val_loss`, `val_error_cm_fixed`: how far the approximation is off
            from `val_error_cm`); None: not computed.
        reroute: the training and validation frames' routing through the stages as they
            are now (`cfg.reroute_every > 0`; called with the current leaves in the stages).
        on_epoch: called with each epoch's logs (epoch 0 = the cascade as fitted).

    Returns:
        dict: `epochs_run`, `best_epoch`, `curve` (per epoch: `epoch`, `train_loss` (m^2)
        and `train_error_cm` with the routing fixed, `val_loss` and `val_error_cm_fixed`
        likewise, `val_error_cm` replayed, `seconds`), and the first and kept epochs'
        figures: `train_loss_before/after`, `train_error_cm_before/after`,
        `val_error_cm_before/after`, `seconds`.
    """
    check_stages(stages)
    t_start = time.perf_counter()
    with single_thread():
        start = [st.regressor.leaf_value.detach().double().clone() for st in stages]
        params = [v.clone().requires_grad_(True) for v in start]
        opt = Adam([(p, float(cfg.lr)) for p in params])
        gen = torch.Generator().manual_seed(int(seed))
        N = len(train)

        def record(epoch: int, t0: float) -> Dict[str, Any]:
            fixed = _evaluate(objective, stages, params, train)
            logs: Dict[str, Any] = {"epoch": epoch, "train_loss": fixed["loss"], "train_error_cm": fixed["error_cm"]}
            if val is not None:
                vf = _evaluate(objective, stages, params, val)
                logs["val_loss"], logs["val_error_cm_fixed"] = vf["loss"], vf["error_cm"]
            if validate is not None:
                _write(stages, params)
                logs["val_error_cm"] = float(validate())
            logs["seconds"] = time.perf_counter() - t0
            if on_epoch is not None:
                on_epoch(dict(logs))
            return logs

        curve = [record(0, t_start)]
        best_epoch, best_val = 0, curve[0].get("val_error_cm", math.inf)
        best = [v.clone() for v in start]
        wait = 0
        every = int(cfg.reroute_every)
        for epoch in range(1, int(cfg.epochs) + 1):
            t0 = time.perf_counter()
            if every and reroute is not None and epoch > 1 and (epoch - 1) % every == 0:
                _write(stages, params)
                train, val = reroute()
            perm = torch.randperm(N, generator=gen)
            for s in range(0, N, int(cfg.batch_size)):
                rows = perm[s: s + int(cfg.batch_size)]
                for p in params:
                    p.grad = None
                loss, _ = _frame_losses(objective, stages, params, train, rows)
                loss.mean().backward()
                opt.step()
            logs = record(epoch, t0)
            curve.append(logs)
            if validate is None:
                best_epoch, best = epoch, [p.detach().clone() for p in params]
                continue
            if logs["val_error_cm"] < best_val:
                best_epoch, best_val, wait = epoch, logs["val_error_cm"], 0
                best = [p.detach().clone() for p in params]
            else:
                wait += 1
                if wait >= int(cfg.patience):
                    break
        _write(stages, best)
    kept = curve[best_epoch]
    out: Dict[str, Any] = {"epochs_run": len(curve) - 1, "best_epoch": best_epoch, "curve": curve,
                           "train_loss_before": curve[0]["train_loss"], "train_loss_after": kept["train_loss"],
                           "train_error_cm_before": curve[0]["train_error_cm"],
                           "train_error_cm_after": kept["train_error_cm"],
                           "seconds": time.perf_counter() - t_start}
    if validate is not None:
        out["val_error_cm_before"] = curve[0]["val_error_cm"]
        out["val_error_cm_after"] = kept["val_error_cm"]
    return out


def _write(stages: Sequence[nn.Module], values: Sequence[Tensor]) -> None:
    """Put `values` into the stages' forests (rounded to their leaf dtype)."""
    for st, v in zip(stages, values):
        st.regressor.set_leaf_values_(v.detach())
