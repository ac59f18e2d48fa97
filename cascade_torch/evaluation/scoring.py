"""Scoring a model on a dataset split: predictions in batches, DESIGN.md's metrics, overlay grids.
"""

import time
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .draw import draw_pose_overlay, tile_images


def _kinematic(model: Any) -> bool:
    """Whether the model's q drives FK (pose_gradient / euler), so bone lengths hold by construction."""
    cfg = getattr(model, "cfg", None) or getattr(model, "config", None)
    obj = getattr(cfg, "objective", None) if cfg is not None else getattr(model, "objective", None)
    if isinstance(cfg, Mapping):
        obj = cfg.get("objective", obj)
    return obj != "joint_position"


@torch.no_grad()
def predict(model: Any, dataset: Any, batch_size: int = 256, indices: Optional[Sequence[int]] = None
            ) -> Dict[str, Tensor]:
    """Run `model` over a split in batches.

    Returns:
        dict: `q` (N, 38) and `joints` (N, J, 3) predicted, `gt_joints` (N, J, 3),
        `bones` (N, n_bones), `index` (N,) positions in the split.
    """
    n = len(dataset)
    idx = np.arange(n) if indices is None else np.asarray(indices, dtype=np.int64)
    qs, js, gts, bs = [], [], [], []
    model.eval()
    for s in range(0, len(idx), batch_size):
        b = dataset.batch(idx[s:s + batch_size])
        q, joints = model(b["depth"], b["bones"])
        qs.append(q.detach().float())
        js.append(joints.detach().float())
        gts.append(b["joints"])
        bs.append(b["bones"])
    return {"q": torch.cat(qs), "joints": torch.cat(js), "gt_joints": torch.cat(gts), "bones": torch.cat(bs),
            "index": torch.as_tensor(idx)}


def thresholds_from(spec: Optional[Mapping[str, float]]) -> List[float]:
    """Thresholds D (cm) of the accuracy curve from {start, stop, step} (stop included)."""
    s = dict(spec or {"start": 0.0, "stop": 15.0, "step": 0.25})
    n = int(round((float(s["stop"]) - float(s["start"])) / float(s["step"]))) + 1
    return [round(float(s["start"]) + i * float(s["step"]), 6) for i in range(n)]


def evaluate_model(model: Any, dataset: Any, skeleton: Any = None, batch_size: int = 256,
                   thresholds_cm: Optional[Sequence[float]] = None) -> Dict[str, Any]:
    """DESIGN.md's metrics of `model` on a split, plus the accuracy curve and per-group errors.

    The subject's true `bones` are given to the model (the paper calibrates the
    subject once, §3). For the kinematic objectives the bone-length error is
    measured on float64 FK of the predicted q.

    Returns:
        `pose_metrics` keys, `group_error_cm` (group -> cm), `accuracy_curve`
        ({thresholds_cm, fraction}), `seconds`.
    """
    from ..evaluation.metrics import accuracy_curve, group_errors_cm, per_frame_errors, pose_metrics
    from ..skeleton.definition import Skeleton

    sk = skeleton if skeleton is not None else Skeleton.default()
    t0 = time.perf_counter()
    out = predict(model, dataset, batch_size)
    kin = _kinematic(model)
    m: Dict[str, Any] = dict(pose_metrics(out["joints"], out["gt_joints"], sk,
                                          pred_q=out["q"] if kin else None, bones=out["bones"] if kin else None))
    m["group_error_cm"] = group_errors_cm(out["joints"], out["gt_joints"], sk)
    th = list(thresholds_cm) if thresholds_cm is not None else thresholds_from(None)
    frame_cm = per_frame_errors(out["joints"], out["gt_joints"]) * 100.0
    m["accuracy_curve"] = {"thresholds_cm": th, "fraction": accuracy_curve(frame_cm, th).tolist()}
    m["median_frame_error_cm"] = float(frame_cm.median())
    m["seconds"] = time.perf_counter() - t0
    m["ms_per_frame"] = 1000.0 * m["seconds"] / max(1, len(dataset))
    return m


def overlay_grid(model: Any, dataset: Any, n: int, skeleton: Any = None, cols: int = 4) -> Optional[np.ndarray]:
    """`n` evenly spaced frames of a split drawn with the predicted and true skeletons, tiled: (H, W, 3) RGB."""
    from ..evaluation.metrics import per_frame_errors
    from ..skeleton.definition import Skeleton

    if dataset is None or len(dataset) == 0 or n <= 0:
        return None
    sk = skeleton if skeleton is not None else Skeleton.default()
    idx = np.unique(np.linspace(0, len(dataset) - 1, min(n, len(dataset))).round().astype(np.int64))
    with torch.no_grad():
        b = dataset.batch(idx)
        q, joints = model(b["depth"], b["bones"])
    err = per_frame_errors(joints, b["joints"]) * 100.0
    camera = dataset.camera
    pics = [draw_pose_overlay(b["depth"][i], b["joints"][i], joints[i], sk.parents.tolist(), camera,
                              caption=f"#{int(b['index'][i])} {float(err[i]):.1f} cm")
            for i in range(len(idx))]
    return tile_images(pics, cols)
