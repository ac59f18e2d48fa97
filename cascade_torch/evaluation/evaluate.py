"""Hydra entry point: `python -m cascade_torch.evaluate checkpoint=PATH [data overrides]`.

Loads a model (a `model.safetensors` written by the cascade's `save`, or a
trainer `last.ckpt`), refusing files of another skeleton before any work;
finds the data it was trained on (the run's `.hydra/config.yaml` next to or
above the checkpoint, else the config inside a trainer checkpoint, else the
`data` group of `conf/evaluate.yaml`), applies the command line's `data.*`
(`camera.*`, `body.*`) overrides or group choices on top, builds or reuses the
dataset, and evaluates the chosen split in batches. Writes `per_joint_rmse.txt`,
`evaluation.json` and, with `save_images=true`, overlay pictures into the
output folder; prints as its LAST stdout line one JSON object with
`mean_joint_error_cm`, `per_joint_rmse_cm`, `frac_under_4cm`,
`frac_under_6cm`, `bone_length_error_cm`, `n_frames` (DESIGN.md), scored with
the bones calibrated from each body's T-pose frame (`bones`, `calibration`,
`calibration_bone_error_cm`, `mean_joint_error_cm_true_bones` beside them), plus
the split, protocol, dataset and checkpoint.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from omegaconf import DictConfig, OmegaConf

from ..config import migrate_targets

log = logging.getLogger("cascade_torch.evaluate")

_SECTIONS = ("data", "camera", "body")
# frames per forward pass when neither `batch_size` nor the run's `model.eval_batch_size` says
DEFAULT_BATCH_SIZE = 256


def find_run_config(checkpoint: Path) -> Tuple[Optional[DictConfig], Optional[str]]:
    """The training config of the run that wrote `checkpoint`, and where it came from.

    Looks for `run_config.yaml` (resolved, written by train) or `.hydra/config.yaml`
    in the checkpoint's folder and up to two folders above it (`<run>/model.safetensors`, `<run>/checkpoints/last.ckpt`),
    then for the config stored inside a trainer checkpoint.
    """
    for d in [checkpoint.parent, *list(checkpoint.parents)[1:3]]:
        for f in (d / "run_config.yaml", d / ".hydra" / "config.yaml"):
            if f.is_file():
                try:
                    return migrate_targets(OmegaConf.load(f)), str(f)
                except Exception:  # noqa: BLE001 - an unreadable file is as good as none
                    log.warning("cannot read %s; ignoring it", f)
    if checkpoint.suffix == ".ckpt":
        from ..io.checkpoint import load_checkpoint

        try:
            text = load_checkpoint(checkpoint).get("config")
            if text:
                return migrate_targets(OmegaConf.create(text)), f"{checkpoint} (stored config)"
        except ValueError:
            pass
    return None, None


def _task_overrides() -> List[str]:
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except Exception:  # noqa: BLE001 - not under Hydra
        return []


def resolve_data_config(cfg: DictConfig, run_cfg: Optional[DictConfig], overrides: List[str],
                        model_camera: Optional[Dict[str, Any]] = None) -> DictConfig:
    """data / camera / body / seed / dataset cache for the evaluation.

    A section comes from the run's config unless the command line picked a group
    option for it (`data=NAME`); command-line `data.KEY=...` overrides are then
    applied on top (their values as Hydra parsed them into `cfg`). Without a run
    config the camera is the one the model was trained for (`model_camera`, the
    checkpoint's own record), so a model copied out of its run folder still gets
    frames of its size.
    """
    keys = [o.lstrip("+~").split("=", 1)[0] for o in overrides]
    out = OmegaConf.create({})
    for sec in _SECTIONS:
        picked_group = sec in keys  # "data=NAME"
        base: Any = None
        if run_cfg is not None and sec in run_cfg and not picked_group:
            base = OmegaConf.to_container(run_cfg[sec], resolve=False)
        elif sec == "camera" and model_camera and not picked_group:
            base = {"_target_": "cascade_torch.camera.pinhole.Camera", **model_camera}
        if base is not None:
            node = OmegaConf.create(base)
            for k in keys:
                if k.startswith(sec + "."):
                    OmegaConf.update(node, k[len(sec) + 1:], OmegaConf.select(cfg, k), force_add=True)
            out[sec] = node
        else:
            out[sec] = cfg[sec]
    seed_given = "seed" in keys
    out.seed = int(cfg.seed) if seed_given or run_cfg is None or "seed" not in run_cfg else int(run_cfg.seed)
    cache = str(cfg.paths.dataset_cache)
    if run_cfg is not None and "dataset_cache" not in " ".join(keys):
        try:
            run_cache = OmegaConf.select(run_cfg, "paths.dataset_cache", throw_on_resolution_failure=False)
            if run_cache and "${" not in str(run_cache) and Path(str(run_cache)).is_dir():
                cache = str(run_cache)
        except Exception:  # noqa: BLE001 - an unresolvable run path: keep ours
            pass
    out.dataset_cache = cache
    return out


def evaluate(cfg: DictConfig, overrides: Optional[List[str]] = None) -> Dict[str, Any]:
    """Evaluate `cfg.checkpoint`; returns the result printed as the JSON line.

    Args:
        cfg: the composed `evaluate` config.
        overrides: the command-line overrides (which sections the user changed);
            None = Hydra's task overrides of the running job.
    """
    import torch

    from ..config.validate import check_data, validate_evaluate_config
    from ..config.constraints import ConfigError
    from ..io.atomic import atomic_write_bytes
    from ..training.datamodule import DepthDataModule
    from ..training.train import per_joint_table, torch_threads
    from .scoring import evaluate_model, overlay_grid, thresholds_from

    t0 = time.perf_counter()
    model = validate_evaluate_config(cfg)  # loads the model; refuses another skeleton, naming `checkpoint`
    ck = Path(str(cfg.checkpoint))
    run_cfg, source = find_run_config(ck)
    mcam = dict(getattr(model, "camera_dict", {}))
    d = resolve_data_config(cfg, run_cfg, _task_overrides() if overrides is None else list(overrides), mcam)
    check_data(d)
    protocol = cfg.protocol or OmegaConf.select(d, "data.protocol") or "clip"
    cam = OmegaConf.to_container(d.camera, resolve=True) if d.camera is not None else {}
    for k in ("width", "height"):
        if k in cam and k in mcam and int(cam[k]) != int(mcam[k]):
            raise ConfigError(f"camera.{k}", f"the model was trained on {int(mcam['width'])}x{int(mcam['height'])} "
                                             f"images, the data config renders {cam.get('width')}x{cam.get('height')}")
    log.info("model: %s (%d stages, objective %s); data config from %s", ck, len(model.stages), model.objective,
             source or "conf/evaluate.yaml")
    dm = DepthDataModule(d.data, d.camera, d.body, int(d.seed), d.dataset_cache, protocol)
    dm.prepare_data()
    ds = dm.dataset(str(cfg.split))
    if ds is None:
        raise ConfigError("split", f"the {cfg.split!r} split of {dm.path} ({protocol} protocol) is empty")
    thresholds = thresholds_from(OmegaConf.to_container(cfg.accuracy_thresholds_cm))
    # the batches of the run's own evaluation, so that its test metrics come out to the bit
    batch_size = cfg.batch_size
    if batch_size is None:
        batch_size = OmegaConf.select(run_cfg, "model.eval_batch_size", default=None) if run_cfg is not None \
            else None
    batch_size = int(batch_size or DEFAULT_BATCH_SIZE)
    # a local no-grad scope: evaluate() is also called in-process (tests), so leave the
    # caller's grad mode and thread count as they were
    with torch.no_grad(), torch_threads(cfg.get("threads")):
        m = evaluate_model(model, ds, batch_size=batch_size, thresholds_cm=thresholds)

    out_dir = Path(str(cfg.out_dir)) if cfg.get("out_dir") else Path(str(cfg.paths.output_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    title = f"{ck} on the {cfg.split} split of {dm.path} ({protocol} protocol), {m['n_frames']} frames"
    atomic_write_bytes(out_dir / "per_joint_rmse.txt", per_joint_table(m, title).encode())
    images: List[str] = []
    if cfg.get("save_images"):
        import cv2

        img_dir = out_dir / "images"
        img_dir.mkdir(exist_ok=True)
        n = int(cfg.n_images)
        with torch.no_grad(), torch_threads(cfg.get("threads")):
            grid = overlay_grid(model, ds, n, cols=4)
        if grid is not None:
            f = img_dir / f"{cfg.split}_overlays.png"
            cv2.imwrite(str(f), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
            images.append(str(f))
    from .metrics import BONES_KEYS, METRIC_KEYS

    result: Dict[str, Any] = {k: m[k] for k in METRIC_KEYS + BONES_KEYS if k in m}
    result.update({
        "calibration": m.get("calibration"), "true_bones": m.get("true_bones"),
        "split": str(cfg.split), "protocol": protocol, "group_error_cm": m["group_error_cm"],
        "median_frame_error_cm": m["median_frame_error_cm"], "ms_per_frame": m["ms_per_frame"],
        "batch_size": batch_size,
        "checkpoint": str(ck), "dataset": str(dm.path), "data_config": source or "conf/evaluate.yaml",
        "per_joint_table": str(out_dir / "per_joint_rmse.txt"), "images": images,
        "seconds": time.perf_counter() - t0,
    })
    full = dict(result, accuracy_curve=m["accuracy_curve"])
    atomic_write_bytes(out_dir / "evaluation.json", (json.dumps(full, indent=1) + "\n").encode())
    log.info("per-joint table: %s", out_dir / "per_joint_rmse.txt")
    return result
