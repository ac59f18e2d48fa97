"""Trainer callbacks in Lightning's vocabulary: checkpoints, progress bar, early stopping, pose images."""
import logging
import math
from pathlib import Path
from typing import Any, Dict, List, Optional

from ..io.atomic import PathLike

log = logging.getLogger("cascade_torch.trainer")


class Callback:
    """Base class of trainer callbacks; every hook is a no-op by default.

    Hooks receive the trainer and the module. A callback that keeps state across
    stages returns it from `state_dict` (plain containers and tensors only) so
    that it survives a resume; `state_key` names it inside the checkpoint.
    """

    @property
    def state_key(self) -> str:
        return type(self).__name__

    def on_fit_start(self, trainer: Any, module: Any) -> None:
        """Called once per `fit`, after setup and after a checkpoint has been restored."""

    def on_fit_end(self, trainer: Any, module: Any) -> None:
        """Called once the last stage is done (also when nothing was left to fit)."""

    def on_stage_start(self, trainer: Any, module: Any, info: Dict[str, Any]) -> None:
        """Called before fitting a stage; `info` holds at least "stage" (0-based) and "group"."""

    def on_stage_end(self, trainer: Any, module: Any, logs: Dict[str, Any]) -> None:
        """Called after a stage was fitted, with the stage's logs."""

    def on_stage_progress(self, trainer: Any, module: Any, step: str, done: int, total: int) -> None:
        """Called from inside a stage when the module reports a step (e.g. trees fitted)."""

    def on_validation_end(self, trainer: Any, module: Any, metrics: Dict[str, Any]) -> None:
        """Called with validation metrics: after each stage during fit, and by `validate`."""

    def on_test_end(self, trainer: Any, module: Any, metrics: Dict[str, Any]) -> None:
        """Called by `test` with the test metrics."""

    def on_exception(self, trainer: Any, module: Any, exception: BaseException) -> None:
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
        self._trainer: Optional[Any] = None

    def _dir(self, trainer: Any) -> Path:
        return self.dirpath if self.dirpath is not None else Path(trainer.default_root_dir) / "checkpoints"

    def last_path(self, trainer: Any) -> Path:
        return self._dir(trainer) / self.filename

    def on_stage_end(self, trainer: Any, module: Any, logs: Dict[str, Any]) -> None:
        if module.done or module.stages_done % self.every_n_stages == 0:
            self.last_model_path = self.last_path(trainer)
            trainer.save_checkpoint(self.last_model_path)

    def on_fit_end(self, trainer: Any, module: Any) -> None:
        if self.final_name:
            self.final_model_path = Path(trainer.default_root_dir) / self.final_name
            module.save_model(self.final_model_path)
            log.info("final model: %s", self.final_model_path)

    def on_exception(self, trainer: Any, module: Any, exception: BaseException) -> None:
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

    def on_fit_start(self, trainer: Any, module: Any) -> None:
        from tqdm.auto import tqdm

        self._bar = tqdm(
            total=module.n_stages, initial=module.stages_done, desc="stages", unit="stage",
            leave=self.leave, mininterval=self.mininterval, disable=self.disable, dynamic_ncols=True,
        )

    def on_stage_start(self, trainer: Any, module: Any, info: Dict[str, Any]) -> None:
        if self._bar is not None:
            self._bar.set_description(f"stage {info['stage'] + 1}/{module.n_stages} {info.get('group', '')}")

    def on_stage_progress(self, trainer: Any, module: Any, step: str, done: int, total: int) -> None:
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

    def on_stage_end(self, trainer: Any, module: Any, logs: Dict[str, Any]) -> None:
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

    def on_fit_end(self, trainer: Any, module: Any) -> None:
        self._close()

    def on_exception(self, trainer: Any, module: Any, exception: BaseException) -> None:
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

    def on_stage_end(self, trainer: Any, module: Any, logs: Dict[str, Any]) -> None:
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

    def _log(self, trainer: Any, module: Any, split: str, tag: str) -> None:
        if trainer.logger is None or self.n_images <= 0 or trainer.datamodule is None:
            return
        dataset = trainer.datamodule.dataset(split)
        if dataset is None:
            return
        img = module.overlay_images(dataset, self.n_images)
        if img is not None:
            trainer.logger.log_image(tag, img, step=trainer.global_step)

    def on_validation_end(self, trainer: Any, module: Any, metrics: Dict[str, Any]) -> None:
        if trainer.fitting and module.stages_done % self.every_n_stages and not module.done:
            return
        self._log(trainer, module, "val", "val/poses")

    def on_test_end(self, trainer: Any, module: Any, metrics: Dict[str, Any]) -> None:
        self._log(trainer, module, "test", "test/poses")


class Backfit(Callback):
    """Back-fitting: once every stage is fitted, fine-tune all stages' leaf values together.

    At the end of fit (before `ModelCheckpoint` writes the final model) it calls the
    module's `backfit` (`model.backfit`: every stage's leaves on the final joint loss of the
    training frames, routing held fixed, the epoch with the lowest validation error kept),
    shows a tqdm bar over the epochs, logs every epoch's scalars (`backfit/train_loss`,
    `backfit/train_error_cm`, `backfit/val_loss`, `backfit/val_error_cm_fixed`,
    `backfit/val_error_cm`) at the steps after the last stage's, and then rewrites
    `last.ckpt` with the back-fitted model and `done` in its own state, so a resumed run does
    not back-fit twice. A run killed while back-fitting keeps the last stage's checkpoint
    and redoes the back-fit from it on resume: the same bytes (the back-fit is
    deterministic from that checkpoint). Resuming a finished run with this callback enabled
    back-fits it then. Off by default (conf/trainer/default.yaml: `enabled: false`).

    Args:
        epochs, lr, batch_size, patience, reroute_every: `model.backfit.BackfitConfig` (None: its default).
        disable: the bar's tqdm `disable` (None: only on a terminal).
    """

    def __init__(self, epochs: Optional[int] = None, lr: Optional[float] = None, batch_size: Optional[int] = None,
                 patience: Optional[int] = None, reroute_every: Optional[int] = None,
                 disable: Optional[bool] = None) -> None:
        from ..model.backfit import BackfitConfig

        given = {"epochs": epochs, "lr": lr, "batch_size": batch_size, "patience": patience,
                 "reroute_every": reroute_every}
        self.config = BackfitConfig(**{k: v for k, v in given.items() if v is not None})
        self.disable = disable
        self.done = False
        self.summary: Optional[Dict[str, Any]] = None

    def _log_epoch(self, trainer: Any, base: int, logs: Dict[str, Any]) -> None:
        if trainer.logger is None:
            return
        scalars = {f"backfit/{k}": v for k, v in logs.items() if k not in ("epoch", "seconds")}
        # after the stages' steps: a resume purges steps after its checkpoint, these included
        trainer.logger.log_metrics(scalars, step=base + 1 + int(logs["epoch"]))

    def on_fit_end(self, trainer: Any, module: Any) -> None:
        base = int(trainer.global_step)
        if self.done:
            # a resume of a back-fitted run: its curve was purged with the steps after the checkpoint
            for logs in (self.summary or {}).get("curve", []):
                self._log_epoch(trainer, base, logs)
            return
        if not hasattr(module, "backfit"):
            raise TypeError(f"Backfit needs a module with backfit(cfg, on_epoch); {type(module).__name__} has none")
        from tqdm.auto import tqdm

        bar = tqdm(total=self.config.epochs, desc="back-fitting", unit="epoch", leave=True, disable=self.disable,
                   dynamic_ncols=True)

        def on_epoch(logs: Dict[str, Any]) -> None:
            self._log_epoch(trainer, base, logs)
            log.info("back-fitting epoch %d/%d: %s", logs["epoch"], self.config.epochs,
                     ", ".join(f"{k}={v:.4g}" for k, v in logs.items() if k != "epoch"))
            if logs["epoch"]:
                post = {k: f"{logs[k]:.3g}" for k in ("train_error_cm", "val_error_cm") if k in logs}
                bar.set_postfix(post, refresh=False)
                bar.update(1)

        # the model's leaves change from here on: no checkpoint of a half-done back-fit
        trainer.between_stages = False
        try:
            summary = module.backfit(self.config, on_epoch=on_epoch)
        finally:
            bar.close()
        from ..io.checkpoint import plain_data

        self.summary = plain_data(summary)
        self.done = True
        trainer.between_stages = True
        log.info("back-fitting: kept epoch %d of %d; train %.3f -> %.3f cm (routing fixed), val %s cm, %.1f s",
                 summary["best_epoch"], summary["epochs_run"], summary["train_error_cm_before"],
                 summary["train_error_cm_after"],
                 f"{summary['val_error_cm_before']:.3f} -> {summary['val_error_cm_after']:.3f}"
                 if "val_error_cm_before" in summary else "-", summary["seconds"])
        ck = trainer.checkpoint_callback
        if ck is not None:
            ck.last_model_path = ck.last_path(trainer)
            trainer.save_checkpoint(ck.last_model_path)

    def state_dict(self) -> Dict[str, Any]:
        return {"done": bool(self.done), "summary": self.summary}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.done = bool(state.get("done", False))
        self.summary = state.get("summary")

