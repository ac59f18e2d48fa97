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
stage group), `PoseImageLogger` and `Backfit` (all stages' leaves once more, after the last); `TensorBoardLogger` writes scalars, images,
text and the HParams-plugin summary through `torch.utils.tensorboard`.

The module contract (what `CascadeModule` in `module.py` implements; callbacks are in
`callbacks.py`, the logger in `loggers.py`):
`setup(datamodule, stage)`, `n_stages`, `stages_done`, `done`, `next_stage_info()`
-> {"stage", "group"}, `training_stage()` -> logs, `skip_group(group)`,
`evaluate(dataset)` -> metrics, `state_dict()`, `load_state_dict()`,
`save_model(path)`, `hparams()` -> flat dict; `backfit(cfg, on_epoch)` -> summary for the
`Backfit` callback.
"""

from __future__ import annotations

import inspect
import logging
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

from ..cluster.backend import ComputeBackend, compute_backend
from ..io.atomic import PathLike
from ..io.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint, plain_data, save_checkpoint
from .callbacks import Callback, ModelCheckpoint, ProgressBar
from .loggers import LEARNER_CURVE_TAG, TensorBoardLogger, flatten_logs, learner_curve_points

log = logging.getLogger(__name__)


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _module_state(module: Any) -> Dict[str, Any]:
    """The module's state for a checkpoint written at once: without copies of its tensors
    where the module offers that (`CascadeModule.state_dict(copy=False)`), so that saving a
    paper-size cascade does not hold its forests (about 2 GB) twice."""
    fn = module.state_dict
    try:
        takes_copy = "copy" in inspect.signature(fn).parameters
    except (TypeError, ValueError):  # a callable without a signature
        takes_copy = False
    return fn(copy=False) if takes_copy else fn()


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
        backend: where `fit` builds the dataset and fits the forests: "local" or "dask"
            (`cluster.backend.compute_backend`); None: conf/trainer/default.yaml's value.
        scheduler: address of a running Dask scheduler, or None for a `LocalCluster` the
            fit starts and closes (backend "dask" only).
        n_workers: worker processes of that LocalCluster; None: the YAML's value.
    """

    def __init__(
        self,
        callbacks: Optional[Sequence[Callback]] = None,
        logger: Optional[TensorBoardLogger] = None,
        default_root_dir: PathLike = ".",
        max_stages: Optional[int] = None,
        enable_progress_bar: bool = True,
        enable_checkpointing: bool = True,
        backend: Optional[str] = None,
        scheduler: Optional[str] = None,
        n_workers: Optional[int] = None,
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
        if backend is None or n_workers is None:
            from ..config.defaults import composed_defaults

            # only these keys: the node's paths resolve in a Hydra run alone
            yaml = composed_defaults("train").trainer
            backend = yaml.backend if backend is None else backend
            n_workers = yaml.n_workers if n_workers is None else n_workers
        self.backend, self.scheduler, self.n_workers = str(backend), scheduler, int(n_workers)
        self.default_root_dir = Path(default_root_dir)
        self.max_stages = None if max_stages is None else int(max_stages)
        self.history: List[Dict[str, Any]] = []
        self.callback_metrics: Dict[str, Any] = {}
        self.fit_time_s: float = 0.0
        self.resumed_fit_time_s: float = 0.0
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
            "module": _module_state(module),
            "skeleton": module.skeleton_signature(),
            "trainer": {"history": plain_data(self.history), "fit_time_s": float(self.fit_time_s)},
            "callbacks": {cb.state_key: cb.state_dict() for cb in self.callbacks},
            "config": self.config_text or "",
        }
        save_checkpoint(ckpt, path)  # with its content checksum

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
        # fitting time of the processes before this one (the run summary adds it to this one's wall time)
        self.resumed_fit_time_s = self.fit_time_s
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
            with compute_backend(self.backend, self.scheduler, self.n_workers) as backend:
                self._fit(module, datamodule, ckpt_path, backend)
        except BaseException as e:
            self.state = "interrupted"
            self._call("on_exception", e)
            raise
        finally:
            self.fitting = False
            self.between_stages = True
            if self.logger is not None:
                self.logger.flush()

    def _fit(self, module: Any, datamodule: Any, ckpt_path: Optional[PathLike], backend: ComputeBackend) -> None:
        """The body of `fit`, on `backend` (its Dask client builds the dataset, its joblib fits the forests)."""
        if backend.client is not None:
            datamodule.prepare_data(client=backend.client)
        else:
            datamodule.prepare_data()
        datamodule.setup("fit")
        module.setup(datamodule, "fit")
        if ckpt_path is not None:
            self._restore(ckpt_path)
        if self.logger is not None:
            # Stage k logs at step k; a killed process may have logged stage k + 1 without
            # checkpointing it: TensorBoard drops those events of the old file.
            self.logger.set_purge_step(self.global_step + 1 if ckpt_path is not None else None)
            if self.config_text and ckpt_path is None:  # a resumed run's config is already there
                self.logger.log_text("config", self.config_text)
            if ckpt_path is not None:
                # the restored stages' learner curves reach past the purge step: log those points again
                for i, past in enumerate(self.history):
                    self._log_learner_curve(past, i + 1, since=self.global_step + 1)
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
            self.history.append(plain_data(logs))
            self.callback_metrics = logs
            if self.logger is not None:
                self.logger.log_metrics(self._scalars(logs), step=self.global_step)
                self._log_learner_curve(logs, self.global_step)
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

    def _log_learner_curve(self, logs: Mapping[str, Any], stage_step: int, since: int = 0) -> None:
        """The stage's learner curve (`learner_curve` of its logs, soft trees) under `LEARNER_CURVE_TAG`,
        its points at TensorBoard steps >= `since` (`loggers.learner_curve_points`)."""
        curve = logs.get("learner_curve")
        if self.logger is None or not isinstance(curve, Mapping):
            return
        for step, loss in learner_curve_points(curve, stage_step):
            if step >= since:
                self.logger.log_metrics({LEARNER_CURVE_TAG: loss}, step=step)

    @staticmethod
    def _scalars(logs: Mapping[str, Any]) -> Dict[str, float]:
        """Per-stage logs as TensorBoard tags: `train/...`, `val/...`, `stage/...`."""
        out: Dict[str, float] = {}
        for k, v in flatten_logs({k: v for k, v in logs.items() if k != "learner_curve"}).items():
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
