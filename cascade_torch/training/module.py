"""The project's LightningModule for `trainer.Trainer`: the cascade, fitted one stage per call.

`CascadeModule` owns the model: it wraps the cascade's `CascadeFitter` (one
`training_stage()` = one `fit_stage()`), normalises the stage logs for the
logger, and scores and draws a split through `evaluation.scoring`. The data side
is `datamodule.DepthDataModule`; loading a finished model is `loading.load_model`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np
from torch import Tensor

from ..evaluation.scoring import evaluate_model, overlay_grid, thresholds_from
from ..io.atomic import PathLike
from ..learners.protocol import (Learner, OOBLearner, StageContext, StageLearner, StageRegressor, supports_oob,
                                 supports_partition, supports_stage_context, supports_stage_oob)

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------ module
class CascadeModule:
    """The cascade as a stage-wise LightningModule: builds the fitter, fits one stage per call.

    Args:
        cascade: a `CascadeConfig` (or its kwargs) for `CascadeFitter`.
        learner: the weak learner (`ForestLearner`), anything with `fit(X, Y)`.
        eval_batch_size: frames per forward pass when evaluating.
        thresholds_cm: thresholds D of the accuracy curve.
        model: an already fitted `CascadedPoseRegressor` (evaluation only).
        depth_store: where the fitter keeps the splits' depth crops, "memory" or "file"
            (`model.cascade.CascadeFitter`; the same model either way).
        spill_dir: folder of the temporary crop files of "file" (None: the system's).
    """

    def __init__(self, cascade: Any = None, learner: Any = None, eval_batch_size: int = 256,
                 thresholds_cm: Optional[Sequence[float]] = None, model: Any = None,
                 depth_store: str = "memory", spill_dir: Optional[str] = None) -> None:
        from ..skeleton.definition import Skeleton

        if isinstance(cascade, Mapping):
            from ..model.cascade import CascadeConfig

            cascade = CascadeConfig(**{k: v for k, v in cascade.items() if k != "_target_"})
        self.cfg = cascade
        self.learner = learner
        self.eval_batch_size = int(eval_batch_size)
        self.thresholds_cm = list(thresholds_cm) if thresholds_cm is not None else thresholds_from(None)
        self.skeleton = Skeleton.default()
        self.fitter = None
        self._model = model
        self.depth_store = str(depth_store)
        self.spill_dir = None if spill_dir is None else str(spill_dir)
        self._progress: Optional[Callable[[str, int, int], None]] = None

    # ------------------------------------------------------------- construction
    def setup(self, datamodule: Any, stage: str) -> None:
        """For "fit": build the `CascadeFitter` on the datamodule's train and val splits."""
        if stage != "fit" or self.fitter is not None:
            return
        from ..model.cascade import CascadeFitter

        train, val = datamodule.dataset("train"), datamodule.dataset("val")
        if train is None:
            raise ValueError("data.split.train: the training split is empty (raise data.max_frames or the fraction)")
        learner = _ReportingLearner(self.learner, self._report) if self.learner is not None else None
        self.fitter = CascadeFitter(self.cfg, learner, train, val, skeleton=self.skeleton,
                                    depth_store=self.depth_store, spill_dir=self.spill_dir)

    def set_progress_hook(self, hook: Callable[[str, int, int], None]) -> None:
        """Where steps inside a stage are reported (the trainer's progress bar)."""
        self._progress = hook

    def _report(self, step: str, done: int, total: int) -> None:
        if self._progress is not None:
            self._progress(step, done, total)

    @property
    def model(self):
        if self.fitter is not None:
            return self.fitter.model
        return self._model

    # ----------------------------------------------------------------- stages
    @property
    def n_stages(self) -> int:
        return int(self.fitter.n_stages)

    @property
    def stages_done(self) -> int:
        return int(self.fitter.stage_index)

    @property
    def done(self) -> bool:
        return bool(self.fitter.done)

    def next_stage_info(self) -> Dict[str, Any]:
        h = self.stages_done
        return {"stage": h, "group": self.fitter.groups[h] if h < self.n_stages else None}

    def training_stage(self) -> Dict[str, Any]:
        """Fit the next stage; returns its logs in the trainer's vocabulary."""
        self._report("targets + features", 0, 3)
        logs = normalise_stage_logs(self.fitter.fit_stage())
        return logs

    def skip_group(self, group: str) -> int:
        """Drop the remaining stages of `group` from the plan (early stopping); returns how many.

        The plan (the fitter's `groups`) is part of `state_dict`, so a resumed
        run skips the same stages.
        """
        h = self.stages_done
        groups = list(self.fitter.groups)
        keep = groups[:h] + [g for g in groups[h:] if g != group]
        self.fitter.groups = keep
        return len(groups) - len(keep)

    def backfit(self, cfg: Any, on_epoch: Optional[Callable[[Dict[str, Any]], None]] = None) -> Dict[str, Any]:
        """Back-fit every stage's leaves once the cascade is fitted (`CascadeFitter.backfit`).

        Args:
            cfg: a `model.backfit.BackfitConfig`.
            on_epoch: called with each epoch's logs.

        Returns:
            the back-fit's summary (`model.backfit.backfit`).
        """
        return self.fitter.backfit(cfg, on_epoch=on_epoch)

    # ------------------------------------------------------------------- state
    def state_dict(self, copy: bool = True) -> Dict[str, Any]:
        """The fitter's state and the stage plan (`CascadeFitter.state_dict`; `copy=False`:
        the model's own tensors, for a checkpoint written right away)."""
        return {"fitter": self.fitter.state_dict(copy=copy), "groups": list(self.fitter.groups)}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.fitter.groups = [str(g) for g in state["groups"]]
        self.fitter.load_state_dict(state["fitter"])

    @staticmethod
    def model_from_state(state: Dict[str, Any]):
        """The model held in a fitter state (as saved in `last.ckpt`), without any data."""
        from ..model.cascade import CascadedPoseRegressor
        from ..skeleton.definition import Skeleton

        sd = state.get("fitter", state)
        return CascadedPoseRegressor.from_parts(json.loads(sd["model_header"]), sd["model_tensors"],
                                                Skeleton.default())

    def save_model(self, path: PathLike) -> None:
        """The model alone, in the cascade's safe format, written atomically."""
        self.model.save(path)

    @staticmethod
    def skeleton_signature() -> Dict[str, Any]:
        from ..skeleton.definition import skeleton_signature

        return skeleton_signature()

    def hparams(self) -> Dict[str, Any]:
        """The cascade and learner settings as a flat dict (HParams table)."""
        out: Dict[str, Any] = {}
        cfg = self.cfg
        if cfg is not None:
            items = cfg.items() if isinstance(cfg, Mapping) else vars(cfg).items()
            out.update({f"cascade.{k}": v for k, v in items if not k.startswith("_")})
        if self.learner is not None:
            out.update({f"learner.{k}": v for k, v in vars(self.learner).items() if not k.startswith("_")})
        return {k: v for k, v in out.items() if isinstance(v, (int, float, str, bool)) or v is None}

    # -------------------------------------------------------------- evaluation
    def evaluate(self, dataset: Any) -> Dict[str, Any]:
        return evaluate_model(self.model, dataset, self.skeleton, self.eval_batch_size, self.thresholds_cm)

    def overlay_images(self, dataset: Any, n: int) -> Optional[np.ndarray]:
        return overlay_grid(self.model, dataset, n, self.skeleton)


class _ReportingLearner:
    """The learner, reporting to the progress bar when a stage's forest fit starts and ends.

    It forwards `fit(X, Y, seed)`; wrapping an `OOBLearner` gives a `_ReportingOOBLearner`,
    which forwards `fit_oob` too, and a `StageLearner` a `_ReportingStageLearner`, which
    forwards `fit_stage` with the progress bar as the context's `progress` hook (a
    `StageOOBLearner`: `_ReportingStageOOBLearner`, `fit_stage_oob` and `fit_oob` as well), so
    the wrapper implements exactly the protocols of the learner it wraps. Results are the
    wrapped learner's own.
    """

    def __new__(cls, learner: Learner, report: Callable[[str, int, int], None]) -> "_ReportingLearner":
        if cls is _ReportingLearner and supports_stage_context(learner):
            # checked first: the cascade must still see fit_stage on a stage learner that has fit_oob too
            cls = _ReportingStageOOBLearner if supports_stage_oob(learner) else _ReportingStageLearner
        elif cls is _ReportingLearner and supports_oob(learner):
            cls = _ReportingPartitionLearner if supports_partition(learner) else _ReportingOOBLearner
        return super().__new__(cls)

    def __init__(self, learner: Learner, report: Callable[[str, int, int], None]) -> None:
        self.learner = learner
        self.report = report

    @property
    def last_fit(self) -> Optional[Dict[str, Any]]:
        """The wrapped learner's report on its last fit, where it keeps one."""
        return getattr(self.learner, "last_fit", None)

    def _reported(self, fit: Callable[[], Any], X: Tensor, Y: Tensor) -> Any:
        self.report(f"fit {type(self.learner).__name__} on {X.shape[0]}x{X.shape[1]} -> {Y.shape[1]}", 1, 3)
        out = fit()
        self.report("line search + validation", 2, 3)
        return out

    def fit(self, X: Tensor, Y: Tensor, seed: int = 0) -> StageRegressor:
        return self._reported(lambda: self.learner.fit(X, Y, seed=seed), X, Y)


class _ReportingOOBLearner(_ReportingLearner):
    """`_ReportingLearner` of an `OOBLearner`."""

    learner: OOBLearner

    def fit_oob(self, X: Tensor, Y: Tensor, seed: int = 0) -> Tuple[StageRegressor, Tensor]:
        return self._reported(lambda: self.learner.fit_oob(X, Y, seed=seed), X, Y)


class _ReportingPartitionLearner(_ReportingOOBLearner):
    """`_ReportingLearner` of an `OOBLearner` that is also a `PartitionLearner` (a forest)."""

    learner: Any

    def fit_partition(self, X: Tensor, Y: Tensor, seed: int = 0) -> Tuple[StageRegressor, Tensor]:
        return self._reported(lambda: self.learner.fit_partition(X, Y, seed=seed), X, Y)


class _ReportingStageLearner(_ReportingLearner):
    """`_ReportingLearner` of a `StageLearner`."""

    learner: StageLearner

    def fit_stage(self, X: Tensor, Y: Tensor, seed: int, context: StageContext) -> StageRegressor:
        ctx = dataclasses.replace(context, progress=self.report)
        return self._reported(lambda: self.learner.fit_stage(X, Y, seed=seed, context=ctx), X, Y)


class _ReportingStageOOBLearner(_ReportingStageLearner, _ReportingOOBLearner):
    """`_ReportingLearner` of a `StageOOBLearner` (soft trees, which have `fit_oob` too)."""

    learner: Any

    def fit_stage_oob(self, X: Tensor, Y: Tensor, seed: int, context: StageContext
                      ) -> Tuple[StageRegressor, Tensor]:
        ctx = dataclasses.replace(context, progress=self.report)
        return self._reported(lambda: self.learner.fit_stage_oob(X, Y, seed=seed, context=ctx), X, Y)


def normalise_stage_logs(logs: Mapping[str, Any]) -> Dict[str, Any]:
    """The fitter's stage logs in the trainer's vocabulary (see `trainer.Trainer._scalars`).

    Output keys: stage, group, beta, loss_before, loss_after (mean Eq. 2 loss,
    m^2), train_error_cm / val_error_cm (mean joint error), train_group_error_cm
    / val_group_error_cm (error of the stage's own group), train_error_cm_by_group
    / val_error_cm_by_group (group -> cm), line_search_evals, time_<phase>_s, and for a learner
    that reports its fit's loss curve (soft trees) learner_curve (`step`, `loss` lists).
    """
    out: Dict[str, Any] = {}
    group = logs.get("group")
    for k in ("stage", "group", "beta", "loss_before", "loss_after", "line_search_evals"):
        if k in logs:
            out[k] = logs[k]
    for split in ("train", "val"):
        m = logs.get(split)
        if not isinstance(m, Mapping):
            continue
        out[f"{split}_error_cm"] = m.get("mean_joint_error_cm")
        by_group = m.get("group_error_cm") or {}
        if group in by_group:
            out[f"{split}_group_error_cm"] = by_group[group]
        out[f"{split}_error_cm_by_group"] = dict(by_group)
    for phase, sec in (logs.get("seconds") or {}).items():
        out[f"time_{phase}_s"] = sec
    if isinstance(logs.get("learner_curve"), Mapping):
        # kept whole: the trainer logs it point by point (`learner/loss`) and re-logs it on resume
        out["learner_curve"] = {k: list(v) for k, v in logs["learner_curve"].items()}
    for k, v in logs.items():
        if k not in out and k not in ("train", "val", "seconds") and isinstance(v, (int, float, str)):
            out[k] = v
    return out
