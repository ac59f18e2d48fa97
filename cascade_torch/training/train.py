"""Hydra entry point: `python -m cascade_torch.train +exp=NAME [overrides]`.

Composes `conf/train.yaml` (data, model, learner, trainer, camera, body, hydra
groups, then the experiment), validates it before any work (`config.py`),
seeds everything from the top-level `seed`, builds or reuses the dataset
(`DepthDataModule`), fits the cascade stage by stage with checkpoints after
every stage (`Trainer`), evaluates the final model on the validation and test
splits, and leaves in the Hydra run dir: `checkpoints/last.ckpt`,
`model.safetensors`, `tensorboard/` (scalars, images, config text, hparams),
`run_config.yaml` (the resolved config), `per_joint_rmse.txt` and
`metrics.json`. It prints where they are.

Resume a killed run with the same command plus `resume=true` and the same
`hydra.run.dir=DIR`, or with `ckpt_path=DIR/checkpoints/last.ckpt`: fitting
continues after the last completed stage and ends with the same model bytes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import random
import time
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger("cascade_torch.train")


# Keys that may differ between a run and its resumption (where/how it runs, not what it computes).
_RESUME_FREE = ("resume", "ckpt_path", "trainer", "paths", "hydra", "test_after_fit", "n_log_images",
                "task_name", "accuracy_thresholds_cm")


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (the cascade uses its own, from the config)."""
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@contextlib.contextmanager
def torch_threads(n: Optional[int]) -> Iterator[None]:
    """Run the block with `n` torch intra-op threads (None: leave them), then restore the
    caller's count: `train` and `evaluate` also run inside other processes (tests, sweeps)."""
    import torch

    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _flat(d: Any, prefix: str = "") -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    if isinstance(d, Mapping):
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    else:
        out[prefix] = d
    return out


# Keys added to conf/ after runs were checkpointed without them, with the value those runs
# computed with (the code's default then): a checkpoint lacking one resumes as if it had it.
ADDED_KEYS: Dict[str, Any] = {
    "model.cascade.feature_mode": "relative",
    "model.cascade.feature_clip": 0.5,
    "model.cascade.target": "stage",
    "model.cascade.line_search_loss": "full",
    "model.cascade.init_height_offset": 0.14,
    "model.cascade.init_depth_offset": 0.1,
    "learner.block_depth": None,
    # the calibration frames sit beside the frames and leave their bytes and the fit unchanged
    "data.calibration": True,
}


def _config_diff(a: Mapping[str, Any], b: Mapping[str, Any]) -> List[str]:
    """Dotted keys whose values differ between two resolved configs, ignoring run-only keys.

    `a` is the older config: a key of `ADDED_KEYS` it lacks counts as its listed value, and
    its objective is named as today (`model.cascade.migrate_objective`).
    """
    from ..model.cascade import migrate_objective

    model = a.get("model")
    if isinstance(model, Mapping) and isinstance(model.get("cascade"), Mapping):
        a = {**a, "model": {**model, "cascade": migrate_objective(dict(model["cascade"]))}}
    fa = {k: v for k, v in _flat(a).items() if k.split(".")[0] not in _RESUME_FREE}
    fb_keys = _flat(b)
    fa.update({k: v for k, v in ADDED_KEYS.items() if k not in fa and k in fb_keys})
    fb = {k: v for k, v in _flat(b).items() if k.split(".")[0] not in _RESUME_FREE}
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))


def _resolve_ckpt(cfg: DictConfig, out_dir: Path) -> Optional[Path]:
    if cfg.get("ckpt_path"):
        return Path(str(cfg.ckpt_path))
    if cfg.get("resume"):
        last = Path(str(cfg.trainer.callbacks.model_checkpoint.dirpath)) / str(
            cfg.trainer.callbacks.model_checkpoint.filename)
        if last.is_file():
            return last
        log.info("resume=true but no checkpoint at %s: starting from scratch", last)
    return None


def build_callbacks(cfg: DictConfig) -> List[Any]:
    """Instantiate trainer.callbacks (entries with `enabled: false` or null are skipped)."""
    from hydra.utils import instantiate

    cbs = []
    for name, node in (cfg.trainer.get("callbacks") or {}).items():
        if node is None:
            continue
        node = OmegaConf.to_container(node, resolve=True)
        if not node.pop("enabled", True):
            continue
        if name == "progress_bar" and not cfg.trainer.get("enable_progress_bar", True):
            continue
        cbs.append(instantiate(node))
    return cbs


def _write_json(path: Path, obj: Any) -> None:
    from ..io.atomic import atomic_write_bytes

    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=False) + "\n").encode())


def per_joint_table(metrics: Mapping[str, Any], title: str = "") -> str:
    """The per-joint RMSE (cm) of `metrics` as an aligned text table."""
    rmse = metrics.get("per_joint_rmse_cm", {})
    width = max([len(k) for k in rmse] + [5])
    lines = [title] if title else []
    lines += [f"{'joint':<{width}}  rmse_cm", f"{'-' * width}  -------"]
    lines += [f"{k:<{width}}  {v:7.3f}" for k, v in rmse.items()]
    lines += [f"{'-' * width}  -------",
              f"{'mean joint error':<{width}}  {metrics.get('mean_joint_error_cm', float('nan')):7.3f}",
              f"frames under 4 cm: {metrics.get('frac_under_4cm', float('nan')):.3f}   "
              f"under 6 cm: {metrics.get('frac_under_6cm', float('nan')):.3f}   "
              f"bone length error: {metrics.get('bone_length_error_cm', float('nan')):.2e} cm   "
              f"frames: {metrics.get('n_frames')}"]
    if metrics.get("bones"):
        from ..evaluation.metrics import bones_text

        lines.append(bones_text(metrics))
    return "\n".join(lines) + "\n"


def train(cfg: DictConfig) -> Dict[str, Any]:
    """Run one training job from a composed config; returns what goes into metrics.json.

    Runs with `cfg.threads` torch threads and gives the caller its own count back.
    """
    from ..config.validate import validate_train_config

    t_start = time.perf_counter()
    out_dir = Path(str(cfg.paths.output_dir))
    ckpt = validate_train_config(cfg)  # fails here, naming the key, before any work
    resolved = OmegaConf.to_container(cfg, resolve=True)
    ckpt_path = _resolve_ckpt(cfg, out_dir)
    from ..io.atomic import clean_stale

    # temporary files a killed earlier process of this run left (dead PIDs only)
    for folder in (out_dir, out_dir / "checkpoints"):
        clean_stale(folder)
    if ckpt_path is not None and ckpt is None:
        from ..config.validate import check_trainer_checkpoint

        ckpt = check_trainer_checkpoint(ckpt_path, "resume")
    if ckpt is not None and ckpt.get("config"):
        old = OmegaConf.to_container(OmegaConf.create(ckpt["config"]), resolve=False)
        diff = _config_diff(old, resolved)
        if diff:
            from ..config.constraints import ConfigError

            raise ConfigError(diff[0], f"differs from the config of the checkpoint {ckpt_path} "
                                       f"(all differing keys: {diff}); resume with the same settings")
    seed_everything(int(cfg.seed))
    with torch_threads(cfg.get("threads")):
        return _fit_and_test(cfg, ckpt_path, out_dir, t_start)


def _fit_and_test(cfg: DictConfig, ckpt_path: Optional[Path], out_dir: Path, t_start: float) -> Dict[str, Any]:
    """The body of `train` once the config is checked: data, fit, validate, test, files."""
    from hydra.utils import instantiate

    from ..evaluation.scoring import thresholds_from
    from .datamodule import DepthDataModule
    from .module import CascadeModule
    from .trainer import Trainer

    thresholds = thresholds_from(OmegaConf.to_container(cfg.accuracy_thresholds_cm))
    datamodule = DepthDataModule.from_config(cfg)
    module = CascadeModule(cascade=instantiate(cfg.model.cascade), learner=instantiate(cfg.learner),
                           eval_batch_size=int(cfg.model.get("eval_batch_size", 256)), thresholds_cm=thresholds,
                           depth_store=str(cfg.model.get("depth_store", "file")),
                           spill_dir=cfg.model.get("spill_dir"))
    logger = instantiate(cfg.trainer.logger) if cfg.trainer.get("logger") else None
    tkw = {k: v for k, v in OmegaConf.to_container(cfg.trainer, resolve=True).items()
           if k not in ("_target_", "callbacks", "logger")}
    trainer = Trainer(callbacks=build_callbacks(cfg), logger=logger, **tkw)
    config_yaml = OmegaConf.to_yaml(cfg, resolve=True)
    trainer.config_text = config_yaml
    from ..io.atomic import atomic_write_bytes

    # Resolved (absolute paths, seeds filled in): what evaluate reads to find the run's data.
    atomic_write_bytes(out_dir / "run_config.yaml", config_yaml.encode())

    log.info("run folder: %s", out_dir)
    trainer.fit(module, datamodule, ckpt_path=ckpt_path)
    result: Dict[str, Any] = {"status": trainer.state, "stages_done": module.stages_done,
                              "n_stages": module.n_stages}
    if trainer.state != "finished":
        log.info("stopped after %d of %d stages (trainer.max_stages); resume with resume=true",
                 module.stages_done, module.n_stages)
        print(f"stopped after {module.stages_done}/{module.n_stages} stages; checkpoint: "
              f"{trainer.checkpoint_callback.last_path(trainer) if trainer.checkpoint_callback else '-'}")
        return result

    val = trainer.validate(module, datamodule) if datamodule.dataset("val") is not None else None
    test = trainer.test(module, datamodule) if cfg.get("test_after_fit", True) else None
    primary = test if test is not None else (val or {})
    from ..evaluation.metrics import BONES_KEYS, METRIC_KEYS

    result.update({k: primary[k] for k in METRIC_KEYS + BONES_KEYS if k in primary})
    result.update({
        "protocol": datamodule.protocol,
        "test": test, "val": val,
        "accuracy_curve": primary.get("accuracy_curve"),
        # both over the whole run: the stages fitted by earlier (killed) processes count in both
        "train_time_s": trainer.fit_time_s,
        "total_time_s": time.perf_counter() - t_start + trainer.resumed_fit_time_s,
        "this_process_time_s": time.perf_counter() - t_start,
        "dataset": datamodule.describe(),
        "history": trainer.history,
        "overrides": _task_overrides(),
        "seed": int(cfg.seed),
        "hparams": {**module.hparams(), "seed": int(cfg.seed), "data": str(cfg.data.get("name", "")),
                    "data.max_frames": cfg.data.get("max_frames")},
    })
    from .callbacks import Backfit

    bf = next((c for c in trainer.callbacks if isinstance(c, Backfit)), None)
    if bf is not None and bf.summary is not None:
        # apart from train_time_s (the stages): the back-fit ran after them, maybe in another process
        result["backfit"] = bf.summary
        result["backfit_time_s"] = float(bf.summary["seconds"]) + float(bf.summary.get("routing_seconds", 0.0))
    ckcb = trainer.checkpoint_callback
    files = {"run_dir": str(out_dir), "metrics": str(out_dir / "metrics.json"),
             "model": str(ckcb.final_model_path) if ckcb and ckcb.final_model_path else None,
             "checkpoint": str(ckcb.last_path(trainer)) if ckcb else None,
             "tensorboard": str(logger.log_dir) if logger is not None else None,
             "per_joint_table": str(out_dir / "per_joint_rmse.txt")}
    result["files"] = files

    if logger is not None:
        final = {f"{split}/{k}": m[k] for split, m in (("val", val), ("test", test)) if m
                 for k in ("mean_joint_error_cm", "frac_under_4cm", "frac_under_6cm", "bone_length_error_cm")}
        final["train_time_s"] = trainer.fit_time_s
        logger.log_hyperparams(result["hparams"], final)
        logger.finalize()

    table = ""
    for split, m in (("test", test), ("val", val)):
        if m:
            table += per_joint_table(m, f"{split} split ({datamodule.protocol} protocol), "
                                        f"{m['n_frames']} frames") + "\n"
    from ..io.atomic import atomic_write_bytes

    atomic_write_bytes(out_dir / "per_joint_rmse.txt", table.encode())
    _write_json(out_dir / "metrics.json", result)
    return result


def _task_overrides() -> List[str]:
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except Exception:  # noqa: BLE001 - not running under Hydra (tests)
        return []
