"""Scoring a model on a dataset split: predictions in batches, DESIGN.md's metrics, overlay grids.
"""

import logging
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from .draw import draw_pose_overlay, tile_images

log = logging.getLogger(__name__)


def _kinematic(model: Any) -> bool:
    """Whether the model's q drives FK (gauss_newton / pose_gradient / euler), so bone lengths hold by
    construction."""
    cfg = getattr(model, "cfg", None) or getattr(model, "config", None)
    obj = getattr(cfg, "objective", None) if cfg is not None else getattr(model, "objective", None)
    if isinstance(cfg, Mapping):
        obj = cfg.get("objective", obj)
    return obj != "joint_position"


@torch.no_grad()
def predict(model: Any, dataset: Any, batch_size: int = 256, indices: Optional[Sequence[int]] = None,
            bones: Optional[Tensor] = None) -> Dict[str, Tensor]:
    """Run `model` over a split in batches.

    Args:
        bones: optional (N, n_bones) bodies to give the model, one per frame of the split
            (estimated ones, `calibration_bones`); the frames' true bones if None.

    Returns:
        dict: `q` (N, 38) and `joints` (N, J, 3) predicted, `gt_joints` (N, J, 3),
        `bones` (N, n_bones) given to the model, `index` (N,) positions in the split.
    """
    n = len(dataset)
    idx = np.arange(n) if indices is None else np.asarray(indices, dtype=np.int64)
    if bones is not None and tuple(bones.shape[:1]) != (n,):
        raise ValueError(f"bones must have one row per frame of the split ({n}), got {list(bones.shape)}")
    qs, js, gts, bs = [], [], [], []
    model.eval()
    for s in range(0, len(idx), batch_size):
        b = dataset.batch(idx[s:s + batch_size])
        if bones is not None:
            b["bones"] = bones[torch.as_tensor(idx[s:s + batch_size])].float().contiguous()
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


CALIBRATION_TRAIN_BODIES = 2000
"""Training bodies (evenly spaced) whose T-pose frames fit the height model of `calibration_bones`."""


def _body_heights(ds: Any, bodies: np.ndarray, chunk: int = 256) -> Tensor:
    """(K,) `foreground_height` of the calibration frames of `bodies`."""
    from ..baselines.calibrate import foreground_height

    out = [foreground_height(ds.calibration_batch(bodies[s:s + chunk])["depth"], ds.camera)
           for s in range(0, bodies.shape[0], chunk)]
    return torch.cat(out) if out else torch.zeros(0)


def split_bodies(ds: Any) -> Tuple[np.ndarray, np.ndarray, Tensor]:
    """The bodies of a split (a `DepthDataset` with calibration frames).

    Returns:
        bodies: (K,) int64 calibration frame of each body, increasing. inverse: (N,) each
        frame's position in `bodies`. bones: (K, n_bones) float32 true bones of each body
        (those of its first frame).
    """
    bodies = ds.bodies.numpy()
    uniq, first, inverse = np.unique(bodies, return_index=True, return_inverse=True)
    return uniq, inverse, ds.bones[torch.as_tensor(first)]


def calibration_bones(dataset: Any, skeleton: Any) -> Tuple[Optional[Tensor], Dict[str, Any]]:
    """Bones of every frame of a split estimated from its body's T-pose calibration frame.

    The estimate is the height-scaled default body (`baselines.calibrate.bones_from_height`):
    each bone a linear function of the T-pose frame's foreground height, fitted by least
    squares on the T-pose frames of (up to `CALIBRATION_TRAIN_BODIES`) training bodies of
    the same dataset (`fit_height_model`), which also removes the bias of the measured
    height. A split without calibration frames (a dataset built before them) gets None:
    the caller falls back to the true bones and says so.

    Args:
        dataset: a `DepthDataset` split. skeleton: the skeleton.

    Returns:
        bones: (N, n_bones) float32 or None. info: `bones` ("calibrated" or "true"), and
        with calibration `calibration_bone_error_cm` (mean |estimated - true| length over
        the twelve lengths and the split's bodies), `calibration_radius_error_cm`,
        `calibration_max_length_error_cm`, `calibration` (method, bodies, training bodies),
        else `calibration` with the reason.
    """
    from ..baselines.calibrate import bones_from_height, fit_height_model
    from ..skeleton.definition import LENGTH_NAMES

    if not getattr(dataset, "has_calibration", False):
        return None, {"bones": "true", "calibration": {
            "method": None, "reason": f"{getattr(dataset, 'path', 'the dataset')} has no T-pose calibration "
                                      f"frames (built before them or with data.calibration=false): the model "
                                      f"was given the true bones; build the dataset again to calibrate"}}
    from ..data.dataset import DepthDataset

    info: Dict[str, Any] = {"method": "height_scaled_default_body"}
    model_h = None
    train = DepthDataset(dataset.path, split="train", protocol=dataset.protocol, verify="none")
    if len(train):
        t_uniq, _, t_bones = split_bodies(train)
        pick = np.unique(np.linspace(0, t_uniq.shape[0] - 1, min(CALIBRATION_TRAIN_BODIES, t_uniq.shape[0]))
                         .round().astype(np.int64))
        if pick.shape[0] >= 2:
            h = _body_heights(train, t_uniq[pick])
            ok = h > 0
            if int(ok.sum()) >= 2:
                model_h = fit_height_model(h[ok], t_bones[torch.as_tensor(pick)][ok])
                info["train_bodies"] = int(ok.sum())
    if model_h is None:
        info["note"] = "fewer than 2 training bodies: default bones scaled by height / default height"
    uniq, inverse, true_b = split_bodies(dataset)
    h = _body_heights(dataset, uniq)
    est = bones_from_height(h, skeleton, model_h)
    # a calibration frame without foreground (none in rendered data) keeps the default body
    est[h <= 0] = skeleton.default_bones()
    info["bodies"] = int(uniq.shape[0])
    info["no_foreground"] = int((h <= 0).sum())
    info["height_model"] = model_h.tolist() if model_h is not None else None
    from .metrics import exact_mean

    nl = len(LENGTH_NAMES)
    err = (est.double() - true_b.double()).abs() * 100.0
    return est[torch.as_tensor(inverse)].contiguous(), {
        "bones": "calibrated", "calibration_bone_error_cm": exact_mean(err[:, :nl]),
        "calibration_radius_error_cm": exact_mean(err[:, nl:]),
        "calibration_max_length_error_cm": float(err[:, :nl].max()), "calibration": info}


def evaluate_model(model: Any, dataset: Any, skeleton: Any = None, batch_size: int = 256,
                   thresholds_cm: Optional[Sequence[float]] = None) -> Dict[str, Any]:
    """DESIGN.md's metrics of `model` on a split, plus the accuracy curve and per-group errors.

    As in the paper (§3), the model is given each subject's bones estimated from its
    T-pose calibration frame (`calibration_bones`), not the true ones; the headline
    figures are those. `mean_joint_error_cm_true_bones` (and `true_bones`, the main
    figures) give the same frames scored with the true bones. A dataset without
    calibration frames is scored with the true bones, with `bones: "true"` and the
    reason in `calibration` (and a warning in the log). The bone-length error says
    whether the model keeps the bones it is given exact: for the kinematic objectives
    measured on float64 FK of the predicted q, against the lengths of the given bones.

    Returns:
        `pose_metrics` keys, `metrics.BONES_KEYS`, `calibration`, `true_bones`,
        `group_error_cm` (group -> cm), `accuracy_curve` ({thresholds_cm, fraction}), `seconds`.
    """
    from ..evaluation.metrics import accuracy_curve, group_errors_cm, per_frame_errors, pose_metrics
    from ..skeleton.definition import Skeleton

    sk = skeleton if skeleton is not None else Skeleton.default()
    t0 = time.perf_counter()
    kin = _kinematic(model)
    true_out = predict(model, dataset, batch_size)
    true_m = pose_metrics(true_out["joints"], true_out["gt_joints"], sk, pred_q=true_out["q"] if kin else None,
                          bones=true_out["bones"] if kin else None)
    est, info = calibration_bones(dataset, sk)
    if est is None:
        log.warning("%s", info["calibration"]["reason"])
        out, m = true_out, dict(true_m)
    else:
        out = predict(model, dataset, batch_size, bones=est)
        m = dict(pose_metrics(out["joints"], out["gt_joints"], sk, pred_q=out["q"] if kin else None,
                              bones=out["bones"] if kin else None, ref_bones=est))
    m.update(info)
    m["mean_joint_error_cm_true_bones"] = true_m["mean_joint_error_cm"]
    m["true_bones"] = {k: true_m[k] for k in ("mean_joint_error_cm", "frac_under_4cm", "frac_under_6cm",
                                              "bone_length_error_cm", "per_joint_rmse_cm")}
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
