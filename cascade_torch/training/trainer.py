"""A stage-wise trainer that speaks PyTorch Lightning's language without depending on it.

The cascade of the paper is not trained by epochs and mini-batches but stage by
stage (Algorithm 1): each stage fits one forest and one step size and is never
revisited. `Trainer` therefore loops over *stages*: `fit(module, datamodule)`
asks the module for one stage at a time (`module.training_stage()`), hands the
stage's logs to the logger and to the callbacks, and checkpoints after every
stage so that a run killed at any moment resumes from the last completed stage
and ends with the same bytes as an uninterrupted run (`ModelCheckpoint`, the
trainer state and every callback's `state_dict` go into one file written
atomically). `validate` and `test` evaluate a fitted module on the datamodule's
splits. Callbacks (`Callback`) hook into the loop the way Lightning's do; the
built-in ones are `ModelCheckpoint`, `ProgressBar` (tqdm), `EarlyStopping` (of a
stage group) and `PoseImageLogger`; `TensorBoardLogger` writes scalars, images,
text and the HParams-plugin summary through `torch.utils.tensorboard`.

The module contract (what `CascadeModule` in `module.py` implements):
`setup(datamodule, stage)`, `n_stages`, `stages_done`, `done`, `next_stage_info()`
-> {"stage", "group"}, `training_stage()` -> logs, `skip_group(group)`,
`evaluate(dataset)` -> metrics, `state_dict()`, `load_state_dict()`,
`save_model(path)`, `hparams()` -> flat dict.
"""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import torch

from ..io.atomic import atomic_torch_save

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "cascade_torch.trainer/1"
"""Value of the "format" key of every trainer checkpoint (`last.ckpt`)."""

PathLike = Union[str, os.PathLike]


class CheckpointError(ValueError):
    """A trainer checkpoint is missing, unreadable, or belongs to another run or skeleton."""


# ---------------------------------------------------------------------------- helpers


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def flatten_logs(logs: Mapping[str, Any], prefix: str = "", sep: str = "/") -> Dict[str, float]:
    """Flatten nested stage logs to `{"a/b": float}`, keeping only finite-able numbers.

    Strings and other non-numeric entries are dropped (they are kept, unflattened,
    in the trainer's history); tensors with one element become floats.
    """
    out: Dict[str, float] = {}
    for k, v in logs.items():
        key = f"{prefix}{sep}{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten_logs(v, key, sep))
        elif isinstance(v, bool):
            out[key] = float(v)
        elif isinstance(v, (int, float)):
            out[key] = float(v)
        elif isinstance(v, torch.Tensor) and v.numel() == 1:
            out[key] = float(v.item())
    return out


def _plain(obj: Any) -> Any:
    """Convert logs to JSON/`weights_only`-safe containers (floats, ints, str, lists, dicts)."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.item() if obj.numel() == 1 else obj.tolist()
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "ndim", None) == 0:
        return obj.item()  # numpy scalar
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


def load_checkpoint(path: PathLike) -> Dict[str, Any]:
    """Read a trainer checkpoint safely (`weights_only=True`: no arbitrary unpickling).

    Raises:
        CheckpointError: the file is missing, is not a trainer checkpoint, or cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the path and the reason
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read safely: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{str(path)!r} is not a trainer checkpoint (expected format {CHECKPOINT_FORMAT!r})"
        )
    return ckpt


# -------------------------------------------------------------------------- callbacks
class Callback:
    """Base class of trainer callbacks; every hook is a no-op by default.

    Hooks receive the trainer and the module. A callback that keeps state across
    stages returns it from `state_dict` (plain containers and tensors only) so
    that it survives a resume; `state_key` names it inside the checkpoint.
    """

    @property
    def state_key(self) -> str:
        return type(self).__name__

    def on_fit_start(self, trainer: "Trainer", module: Any) -> None:
        """Called once per `fit`, after setup and after a checkpoint has been restored."""

    def on_fit_end(self, trainer: "Trainer", module: Any) -> None:
        """Called once the last stage is done (also when nothing was left to fit)."""

    def on_stage_start(self, trainer: "Trainer", module: Any, info: Dict[str, Any]) -> None:
        """Called before fitting a stage; `info` holds at least "stage" (0-based) and "group"."""

    def on_stage_end(self, trainer: "Trainer", module: Any, logs: Dict[str, Any]) -> None:
        """Called after a stage was fitted, with the stage's logs."""

    def on_stage_progress(self, trainer: "Trainer", module: Any, step: str, done: int, total: int) -> None:
        """Called from inside a stage when the module reports a step (e.g. trees fitted)."""

    def on_validation_end(self, trainer: "Trainer", module: Any, metrics: Dict[str, Any]) -> None:
        """Called with validation metrics: after each stage during fit, and by `validate`."""

    def on_test_end(self, trainer: "Trainer", module: Any, metrics: Dict[str, Any]) -> None:
        """Called by `test` with the test metrics."""

    def on_exception(self, trainer: "Trainer", module: Any, exception: BaseException) -> None:
        """Called when `fit`, `validate` or `test` raises (including KeyboardInterrupt)."""

    def state_dict(self) -> Dict[str, Any]:
        return {}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        pass


class ModelCheckpoint(Callback):
    """Checkpoint after every stage and write the final model file at the end of fit.

    `last.ckpt` (in `dirpath`, default `<default_root_dir>/checkpoints`) holds the
    module state (the fitter: model so far, training poses, RNG), the trainer's
    stage history and every callback's state; it is replaced atomically after
    each stage, so only the newest is kept. At the end of fit the model alone is
    saved by the module's `save_model` to `<default_root_dir>/<final_name>`
    (atomically too). `every_n_stages` thins the checkpoints out for long runs.

    Args:
        dirpath: folder of `last.ckpt`; None = `<default_root_dir>/checkpoints`.
        filename: checkpoint file name.
        final_name: file name of the final model (its suffix picks the format the
            model's `save` writes, e.g. `.safetensors` or `.pt`); None = no final file.
        every_n_stages: write a checkpoint after every n-th stage (and the last one).
        save_last_on_exception: also write one when the run fails between stages.
    """

    def __init__(
        self,
        dirpath: Optional[PathLike] = None,
        filename: str = "last.ckpt",
        final_name: Optional[str] = "model.safetensors",
        every_n_stages: int = 1,
        save_last_on_exception: bool = False,
    ) -> None:
        if int(every_n_stages) < 1:
            raise ValueError(f"every_n_stages must be >= 1, got {every_n_stages}")
        self.dirpath = Path(dirpath) if dirpath is not None else None
        self.filename = filename
        self.final_name = final_name
        self.every_n_stages = int(every_n_stages)
        self.save_last_on_exception = save_last_on_exception
        self.last_model_path: Optional[Path] = None
        self.final_model_path: Optional[Path] = None
        self._trainer: Optional["Trainer"] = None

    def _dir(self, trainer: "Trainer") -> Path:
        return self.dirpath if self.dirpath is not None else Path(trainer.default_root_dir) / "checkpoints"

    def last_path(self, trainer: "Trainer") -> Path:
        return self._dir(trainer) / self.filename

    def on_stage_end(self, trainer: "Trainer", module: Any, logs: Dict[str, Any]) -> None:
        if module.done or module.stages_done % self.every_n_stages == 0:
            self.last_model_path = self.last_path(trainer)
            trainer.save_checkpoint(self.last_model_path)

    def on_fit_end(self, trainer: "Trainer", module: Any) -> None:
        if self.final_name:
            self.final_model_path = Path(trainer.default_root_dir) / self.final_name
            module.save_model(self.final_model_path)
            log.info("final model: %s", self.final_model_path)

    def on_exception(self, trainer: "Trainer", module: Any, exception: BaseException) -> None:
        if self.save_last_on_exception and trainer.between_stages and module is not None:
            trainer.save_checkpoint(self.last_path(trainer))


class ProgressBar(Callback):
    """tqdm bars: one over the stages (with time left) and one over a stage's steps.

    The stage bar shows the next stage's group, the last train/val error and β;
    the inner bar shows what the module reports from inside a stage (features,
    forest fit, line search), when it reports anything. Writes to stderr; by
    default (`disable=None`) only on a terminal, since the trainer also logs one
    line per stage with the time left.
    """

    def __init__(self, leave: bool = True, mininterval: float = 0.5, disable: Optional[bool] = None) -> None:
        self.leave = leave
        self.mininterval = mininterval
        self.disable = disable
        self._bar = None
        self._inner = None
        self._inner_step: Optional[str] = None

    def on_fit_start(self, trainer: "Trainer", module: Any) -> None:
        from tqdm.auto import tqdm

        self._bar = tqdm(
            total=module.n_stages, initial=module.stages_done, desc="stages", unit="stage",
            leave=self.leave, mininterval=self.mininterval, disable=self.disable, dynamic_ncols=True,
        )

    def on_stage_start(self, trainer: "Trainer", module: Any, info: Dict[str, Any]) -> None:
        if self._bar is not None:
            self._bar.set_description(f"stage {info['stage'] + 1}/{module.n_stages} {info.get('group', '')}")

    def on_stage_progress(self, trainer: "Trainer", module: Any, step: str, done: int, total: int) -> None:
        from tqdm.auto import tqdm

        if self._bar is None or self._bar.disable:
            return
        if self._inner is None or self._inner_step != step:
            if self._inner is not None:
                self._inner.close()
            self._inner = tqdm(total=total, desc=f"  {step}", leave=False, position=1,
                               mininterval=self.mininterval, dynamic_ncols=True)
            self._inner_step = step
        self._inner.n = done
        self._inner.refresh()

    def _close_inner(self) -> None:
        if self._inner is not None:
            self._inner.close()
            self._inner, self._inner_step = None, None

    def on_stage_end(self, trainer: "Trainer", module: Any, logs: Dict[str, Any]) -> None:
        self._close_inner()
        if self._bar is None:
            return
        post = {}
        for key, short in (("train_error_cm", "train"), ("val_error_cm", "val"), ("beta", "beta")):
            if isinstance(logs.get(key), (int, float)):
                post[short] = f"{logs[key]:.3g}"
        self._bar.set_postfix(post, refresh=False)
        self._bar.total = module.n_stages  # early stopping may have shortened the plan
        self._bar.update(1)

    def on_fit_end(self, trainer: "Trainer", module: Any) -> None:
        self._close()

    def on_exception(self, trainer: "Trainer", module: Any, exception: BaseException) -> None:
        self._close()

    def _close(self) -> None:
        self._close_inner()
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class EarlyStopping(Callback):
    """Stop fitting the current stage group when its validation error stops improving.

    After every stage the monitored value (default: the validation mean joint
    error of the stage's own group, `val_group_error_cm`, falling back to the
    overall `val_error_cm`) is compared with the best value seen in that group;
    after `patience` stages without an improvement of at least `min_delta`
    the module drops the group's remaining stages (`module.skip_group(group)`)
    and the cascade goes on with the other groups. Its counters are part of the
    checkpoint (and the module's shortened plan part of the module state).

    Args:
        monitor: key of the stage logs to watch (lower is better).
        patience: stages without improvement before the group is cut short.
        min_delta: smallest decrease that counts as an improvement (cm).
    """

    def __init__(self, monitor: str = "val_group_error_cm", patience: int = 2, min_delta: float = 0.0) -> None:
        if int(patience) < 1:
            raise ValueError(f"patience must be >= 1, got {patience}")
        if float(min_delta) < 0:
            raise ValueError(f"min_delta must be >= 0, got {min_delta}")
        self.monitor = monitor
        self.patience = int(patience)
        self.min_delta = float(min_delta)
        self.best: Dict[str, float] = {}
        self.wait: Dict[str, int] = {}
        self.stopped: List[str] = []

    def on_stage_end(self, trainer: "Trainer", module: Any, logs: Dict[str, Any]) -> None:
        group = str(logs.get("group", ""))
        value = logs.get(self.monitor, logs.get("val_error_cm"))
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            return
        best = self.best.get(group)
        if best is None or value < best - self.min_delta:
            self.best[group], self.wait[group] = float(value), 0
            return
        self.wait[group] = self.wait.get(group, 0) + 1
        if self.wait[group] >= self.patience and group not in self.stopped and not module.done:
            skipped = module.skip_group(group)
            self.stopped.append(group)
            log.info("early stopping: group %s did not improve for %d stages; skipped its %d remaining stage(s)",
                     group, self.wait[group], skipped)

    def state_dict(self) -> Dict[str, Any]:
        return {"best": dict(self.best), "wait": dict(self.wait), "stopped": list(self.stopped)}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.best = {str(k): float(v) for k, v in state.get("best", {}).items()}
        self.wait = {str(k): int(v) for k, v in state.get("wait", {}).items()}
        self.stopped = [str(g) for g in state.get("stopped", [])]


class PoseImageLogger(Callback):
    """Log validation depth frames with the predicted and the true skeleton drawn on them.

    After every `every_n_stages`-th stage (and after `validate`/`test`) it asks
    the module for `n_images` fixed validation frames drawn by
    `module.overlay_images` and sends them to the logger's `log_image`.
    """

    def __init__(self, n_images: int = 4, every_n_stages: int = 1) -> None:
        self.n_images = int(n_images)
        self.every_n_stages = max(1, int(every_n_stages))

    def _log(self, trainer: "Trainer", module: Any, split: str, tag: str) -> None:
        if trainer.logger is None or self.n_images <= 0 or trainer.datamodule is None:
            return
        dataset = trainer.datamodule.dataset(split)
        if dataset is None:
            return
        img = module.overlay_images(dataset, self.n_images)
        if img is not None:
            trainer.logger.log_image(tag, img, step=trainer.global_step)

    def on_validation_end(self, trainer: "Trainer", module: Any, metrics: Dict[str, Any]) -> None:
        if trainer.fitting and module.stages_done % self.every_n_stages and not module.done:
            return
        self._log(trainer, module, "val", "val/poses")

    def on_test_end(self, trainer: "Trainer", module: Any, metrics: Dict[str, Any]) -> None:
        self._log(trainer, module, "test", "test/poses")


# ----------------------------------------------------------------------------- logger
class TensorBoardLogger:
    """TensorBoard event files through `torch.utils.tensorboard.SummaryWriter`.

    Scalars go under their flattened log keys (e.g. `train/error_cm/torso`);
    `log_hyperparams` writes the HParams plugin's experiment and session
    summaries into this run's own folder so that the runs of a sweep line up in
    one table next to their scalars. On resume the writer purges events logged
    at or after `purge_step` by the killed process (TensorBoard's own rule).

    Args:
        save_dir: the run folder; events go to `<save_dir>/<name>`.
        name: sub-folder of the event files.
        flush_secs: how often the writer flushes to disk.
    """

    def __init__(self, save_dir: PathLike, name: str = "tensorboard", flush_secs: int = 10) -> None:
        self.save_dir = Path(save_dir)
        self.name = name
        self.flush_secs = int(flush_secs)
        self._writer = None
        self._purge_step: Optional[int] = None

    @property
    def log_dir(self) -> Path:
        return self.save_dir / self.name if self.name else self.save_dir

    def set_purge_step(self, step: Optional[int]) -> None:
        """Purge events at steps >= `step` when the writer opens (used on resume)."""
        self._purge_step = step

    @property
    def experiment(self):
        """The underlying `SummaryWriter` (opened on first use)."""
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self.log_dir.mkdir(parents=True, exist_ok=True)
            self._writer = SummaryWriter(str(self.log_dir), flush_secs=self.flush_secs,
                                         purge_step=self._purge_step)
        return self._writer

    def log_metrics(self, metrics: Mapping[str, Any], step: int) -> None:
        for k, v in flatten_logs(metrics).items():
            if math.isfinite(v):
                self.experiment.add_scalar(k, v, global_step=step)

    def log_text(self, tag: str, text: str, step: int = 0) -> None:
        # Indented by four spaces TensorBoard's markdown shows it verbatim (YAML keeps its shape).
        self.experiment.add_text(tag, "\n".join("    " + line for line in text.splitlines()), global_step=step)

    def log_image(self, tag: str, image, step: int) -> None:
        """`image`: (H, W, 3) uint8 RGB array or tensor."""
        import numpy as np

        arr = np.asarray(image)
        self.experiment.add_image(tag, arr, global_step=step, dataformats="HWC")

    def log_hyperparams(self, params: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        """Record `params` (flat) with the final `metrics` for the HParams dashboard."""
        from torch.utils.tensorboard.summary import hparams

        clean: Dict[str, Union[int, float, str, bool]] = {}
        for k, v in params.items():
            if isinstance(v, (bool, int, float, str)):
                clean[k] = v
            elif v is None:
                clean[k] = "null"
            else:
                clean[k] = str(v)
        finite = {f"hparams/{k}": float(v) for k, v in metrics.items()
                  if isinstance(v, (int, float)) and math.isfinite(float(v))}
        exp, ssi, sei = hparams(clean, finite)
        w = self.experiment.file_writer
        w.add_summary(exp)
        w.add_summary(ssi)
        w.add_summary(sei)
        for k, v in finite.items():
            self.experiment.add_scalar(k, v, global_step=0)

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def finalize(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


# ---------------------------------------------------------------------------- trainer
class Trainer:
    """Fit a stage-wise module, checkpointing after every stage; validate and test it.

    Args:
        callbacks: callbacks called in order; a `ProgressBar` is added when
            `enable_progress_bar` and none is given.
        logger: a `TensorBoardLogger` (or anything with `log_metrics`,
            `log_hyperparams`, `log_text`, `log_image`, `finalize`), or None.
        default_root_dir: the run folder (checkpoints, final model, events).
        max_stages: stop `fit` after this many stages *in total* (counting those
            restored from a checkpoint); None = all of the module's stages.
        enable_progress_bar: add a tqdm `ProgressBar`.
        enable_checkpointing: add a `ModelCheckpoint` when none is given.
    """

    def __init__(
        self,
        callbacks: Optional[Sequence[Callback]] = None,
        logger: Optional[TensorBoardLogger] = None,
        default_root_dir: PathLike = ".",
        max_stages: Optional[int] = None,
        enable_progress_bar: bool = True,
        enable_checkpointing: bool = True,
    ) -> None:
        if max_stages is not None and int(max_stages) < 0:
            raise ValueError(f"max_stages must be >= 0 or None, got {max_stages}")
        self.callbacks: List[Callback] = list(callbacks or [])
        if enable_progress_bar and not any(isinstance(c, ProgressBar) for c in self.callbacks):
            self.callbacks.append(ProgressBar())
        if not enable_progress_bar:
            self.callbacks = [c for c in self.callbacks if not isinstance(c, ProgressBar)]
        if enable_checkpointing and not any(isinstance(c, ModelCheckpoint) for c in self.callbacks):
            self.callbacks.append(ModelCheckpoint())
        # Checkpoints go last (as in Lightning): a stage's checkpoint must hold what the other
        # callbacks decided after it (e.g. early stopping's shortened plan), or a resume diverges.
        self.callbacks = ([c for c in self.callbacks if not isinstance(c, ModelCheckpoint)]
                          + [c for c in self.callbacks if isinstance(c, ModelCheckpoint)])
        self.logger = logger
        self.default_root_dir = Path(default_root_dir)
        self.max_stages = None if max_stages is None else int(max_stages)
        self.history: List[Dict[str, Any]] = []
        self.callback_metrics: Dict[str, Any] = {}
        self.fit_time_s: float = 0.0
        self.fitting = False
        self.between_stages = True
        self.state = "initialized"
        self.datamodule = None
        self.module = None
        self.config_text: Optional[str] = None

    # ------------------------------------------------------------------ properties
    @property
    def checkpoint_callback(self) -> Optional[ModelCheckpoint]:
        return next((c for c in self.callbacks if isinstance(c, ModelCheckpoint)), None)

    @property
    def global_step(self) -> int:
        """Stages completed so far (the x axis of every per-stage scalar)."""
        return len(self.history)

    def _call(self, hook: str, *args: Any) -> None:
        for cb in self.callbacks:
            getattr(cb, hook)(self, self.module, *args)

    def _progress(self, step: str, done: int, total: int) -> None:
        self._call("on_stage_progress", step, done, total)

    # -------------------------------------------------------------- checkpointing
    def save_checkpoint(self, path: PathLike) -> None:
        """Write module, trainer and callback state to `path` atomically."""
        module = self.module
        ckpt = {
            "format": CHECKPOINT_FORMAT,
            "stages_done": int(module.stages_done),
            "n_stages": int(module.n_stages),
            "module": module.state_dict(),
            "skeleton": module.skeleton_signature(),
            "trainer": {"history": _plain(self.history), "fit_time_s": float(self.fit_time_s)},
            "callbacks": {cb.state_key: cb.state_dict() for cb in self.callbacks},
            "config": self.config_text or "",
        }
        atomic_torch_save(ckpt, path)

    def _restore(self, ckpt_path: PathLike) -> None:
        ckpt = load_checkpoint(ckpt_path)
        module = self.module
        mine = module.skeleton_signature()
        if ckpt.get("skeleton") != mine:
            raise CheckpointError(f"checkpoint {str(ckpt_path)!r} was written for another skeleton")
        module.load_state_dict(ckpt["module"])
        if int(module.stages_done) != int(ckpt["stages_done"]):
            raise CheckpointError(
                f"checkpoint {str(ckpt_path)!r} records {ckpt['stages_done']} stages but the module "
                f"restored {module.stages_done}"
            )
        tr = ckpt.get("trainer", {})
        self.history = list(tr.get("history", []))
        self.fit_time_s = float(tr.get("fit_time_s", 0.0))
        states = ckpt.get("callbacks", {})
        for cb in self.callbacks:
            if cb.state_key in states:
                cb.load_state_dict(states[cb.state_key])
        log.info("resumed from %s after stage %d of %d", ckpt_path, module.stages_done, module.n_stages)

    # ----------------------------------------------------------------- the loops
    def fit(self, module: Any, datamodule: Any, ckpt_path: Optional[PathLike] = None) -> None:
        """Fit `module` on `datamodule`, stage by stage, from scratch or from `ckpt_path`.

        Raises:
            CheckpointError: `ckpt_path` is not a checkpoint of this module's skeleton.
        """
        self.module, self.datamodule = module, datamodule
        self.fitting, self.state = True, "fitting"
        try:
            datamodule.prepare_data()
            datamodule.setup("fit")
            module.setup(datamodule, "fit")
            if ckpt_path is not None:
                self._restore(ckpt_path)
            if self.logger is not None:
                # Stage k logs at step k; a killed process may have logged stage k + 1 without
                # checkpointing it: TensorBoard drops those events of the old file.
                self.logger.set_purge_step(self.global_step + 1 if ckpt_path is not None else None)
                if self.config_text:
                    self.logger.log_text("config", self.config_text)
            if hasattr(module, "set_progress_hook"):
                module.set_progress_hook(self._progress)
            self._call("on_fit_start")
            while not module.done and (self.max_stages is None or module.stages_done < self.max_stages):
                info = module.next_stage_info()
                self._call("on_stage_start", info)
                t0 = time.perf_counter()
                self.between_stages = False
                logs = module.training_stage()
                self.between_stages = True
                dt = time.perf_counter() - t0
                self.fit_time_s += dt
                logs = dict(logs)
                logs.setdefault("stage", info.get("stage"))
                logs.setdefault("group", info.get("group"))
                logs["stage_time_s"] = dt
                self.history.append(_plain(logs))
                self.callback_metrics = logs
                if self.logger is not None:
                    self.logger.log_metrics(self._scalars(logs), step=self.global_step)
                left = module.n_stages - module.stages_done
                eta = self.fit_time_s / max(1, len(self.history)) * left
                log.info("stage %d/%d %s: %s; about %s left", self.global_step, module.n_stages, logs.get("group"),
                         ", ".join(f"{k}={v:.4g}" for k, v in logs.items()
                                   if isinstance(v, float) and not k.startswith("time")), _duration(eta))
                self._call("on_stage_end", logs)
                self._call("on_validation_end", {k: v for k, v in logs.items() if k.startswith("val")})
            if module.done:
                self._call("on_fit_end")
            self.state = "finished" if module.done else "stopped"
        except BaseException as e:
            self.state = "interrupted"
            self._call("on_exception", e)
            raise
        finally:
            self.fitting = False
            self.between_stages = True
            if self.logger is not None:
                self.logger.flush()

    @staticmethod
    def _scalars(logs: Mapping[str, Any]) -> Dict[str, float]:
        """Per-stage logs as TensorBoard tags: `train/...`, `val/...`, `stage/...`."""
        out: Dict[str, float] = {}
        for k, v in flatten_logs(logs).items():
            if k in ("stage",):
                continue
            head = k.split("/", 1)[0]
            if head.startswith("train_") or head.startswith("val_"):
                split, rest = head.split("_", 1)
                tail = k[len(head):]
                out[f"{split}/{rest}{tail}"] = v
            else:
                out[f"stage/{k}"] = v
        return out

    def _evaluate(self, module: Any, datamodule: Any, split: str, hook: str) -> Dict[str, Any]:
        self.module, self.datamodule = module, datamodule
        try:
            datamodule.prepare_data()
            datamodule.setup(split)
            dataset = datamodule.dataset(split)
            if dataset is None:
                raise ValueError(f"the datamodule has no {split!r} split")
            metrics = module.evaluate(dataset)
            if self.logger is not None:
                # "final/<split>/...": apart from the per-stage "val/..." curves of fit.
                scal = {f"final/{split}/{k}": v for k, v in metrics.items()
                        if isinstance(v, (int, float, Mapping)) and k not in ("accuracy_curve", "seconds")}
                self.logger.log_metrics(scal, step=self.global_step)
            self._call(hook, metrics)
            return metrics
        except BaseException as e:
            self._call("on_exception", e)
            raise
        finally:
            if self.logger is not None:
                self.logger.flush()

    def validate(self, module: Any, datamodule: Any) -> Dict[str, Any]:
        """Metrics of `module` on the datamodule's validation split."""
        return self._evaluate(module, datamodule, "val", "on_validation_end")

    def test(self, module: Any, datamodule: Any) -> Dict[str, Any]:
        """Metrics of `module` on the datamodule's test split."""
        return self._evaluate(module, datamodule, "test", "on_test_end")
