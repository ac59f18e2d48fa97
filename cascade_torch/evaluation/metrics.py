"""Accuracy metrics of the paper's §5, in centimetres, as DESIGN.md names them.

`pose_metrics` turns predicted and true joint positions into one dict: the mean
per-joint position error, per-joint RMSE (Fig. 8), the fraction of frames whose
mean per-joint error is under 4 cm and 6 cm (Fig. 5) and the bone-length error
(zero by construction for the kinematic model, not for joint-position regression).
`accuracy_curve` gives Fig. 5-style curves. Everything is computed in float64, and
every mean over frames is a correctly rounded sum (`exact_mean`), so a figure does
not depend on the thread count or on how the frames were batched.
"""

import math
from typing import Any, Dict, Mapping, Optional, Sequence, Union

import torch
from torch import Tensor

from ..skeleton.definition import Skeleton

METRIC_KEYS = ("mean_joint_error_cm", "per_joint_rmse_cm", "frac_under_4cm", "frac_under_6cm",
               "bone_length_error_cm", "n_frames")
# Beside the headline (estimated bones): where the bones came from, the error with the true
# bones and the calibration's own bone-length error (`evaluation.scoring.evaluate_model`).
BONES_KEYS = ("bones", "mean_joint_error_cm_true_bones", "calibration_bone_error_cm")


def exact_sum(t: Tensor) -> float:
    """Correctly rounded sum of all elements (`math.fsum`).

    A torch reduction to one number splits its input over the threads and so
    rounds differently with another thread count; a correctly rounded sum has
    one answer whatever the order.
    """
    return math.fsum(t.detach().double().reshape(-1).tolist())


def exact_mean(t: Tensor) -> float:
    """`exact_sum(t) / t.numel()`; NaN for an empty tensor."""
    n = t.numel()
    return exact_sum(t) / n if n else float("nan")


def summary_text(m: Dict[str, object], what: str = "") -> str:
    """One line a person reads: mean error, fractions under 4 / 6 cm, bone-length error, frames."""
    def num(k: str) -> float:
        v = m.get(k)
        return float(v) if isinstance(v, (int, float)) else float("nan")

    head = f"{what}: " if what else ""
    return (f"{head}mean joint error {num('mean_joint_error_cm'):.2f} cm, under 4 cm {num('frac_under_4cm'):.2f}, "
            f"under 6 cm {num('frac_under_6cm'):.2f}, bone length error {num('bone_length_error_cm'):.1e} cm, "
            f"{m.get('n_frames')} frames")


def bones_text(m: Mapping[str, Any]) -> str:
    """One line on the bones the model was given: calibrated (with the true-bones figure) or the true ones."""
    if m.get("bones") == "calibrated":
        return (f"bones: calibrated from each body's T-pose frame ({m.get('calibration_bone_error_cm', float('nan')):.2f}"
                f" cm length error); with the true bones {m.get('mean_joint_error_cm_true_bones', float('nan')):.2f} cm")
    reason = (m.get("calibration") or {}).get("reason", "")
    return f"bones: the true ones{' - ' + reason if reason else ''}"


def _check_joints(name: str, t: Tensor, n_joints: int) -> None:
    if t.dim() != 3 or t.shape[1] != n_joints or t.shape[2] != 3:
        raise ValueError(f"{name} must have shape (N, {n_joints}, 3), got {tuple(t.shape)}")


def per_frame_errors(pred_joints: Tensor, gt_joints: Tensor) -> Tensor:
    """Mean per-joint Euclidean error of each frame: (N,) float64 metres."""
    return (pred_joints.double() - gt_joints.double()).norm(dim=-1).mean(-1)


def bone_lengths(joints: Tensor, parents: Tensor) -> Tensor:
    """Distance of every non-root joint to its parent: (N, J - 1) float64."""
    child = torch.nonzero(parents >= 0).flatten()
    j = joints.double()
    return (j[:, child] - j[:, parents[child]]).norm(dim=-1)


def pose_metrics(
    pred_joints: Tensor,
    gt_joints: Tensor,
    skeleton: Skeleton,
    pred_q: Optional[Tensor] = None,
    bones: Optional[Tensor] = None,
    ref_bones: Optional[Tensor] = None,
) -> Dict[str, Union[float, int, Dict[str, float]]]:
    """DESIGN.md's metrics for N frames.

    Args:
        pred_joints: (N, J, 3) metres.
        gt_joints: (N, J, 3) metres.
        skeleton: gives joint names and parents.
        pred_q: optional (N, 38) predicted coordinates; with `bones` the predicted
            joints for the bone-length error are recomputed from it by float64 FK
            (so float32 rounding of the model's joints does not count as an error) -
            but only if that FK reproduces `pred_joints` to 1 mm; otherwise (e.g. the
            joint_position model, whose q is just its initial pose) the bone lengths
            are measured on `pred_joints` themselves.
        bones: (n_bones,) or (N, n_bones), needed with `pred_q`.
        ref_bones: optional (N, n_bones) bodies the model was given in place of the
            true ones (estimated by calibration): the bone-length error is then measured
            against their lengths (float64 FK), so that it keeps saying whether the model
            keeps the bones it is given exact; the truth's lengths if None.

    Returns:
        dict with `mean_joint_error_cm`, `per_joint_rmse_cm` (joint name -> cm),
        `frac_under_4cm`, `frac_under_6cm`, `bone_length_error_cm` (mean over bones
        and frames of |predicted - reference| parent-child distance, the reference
        taken from `gt_joints`, or from `ref_bones`), `n_frames`.
    """
    J = len(skeleton.joint_names)
    _check_joints("pred_joints", pred_joints, J)
    _check_joints("gt_joints", gt_joints, J)
    if pred_joints.shape[0] != gt_joints.shape[0]:
        raise ValueError(f"pred_joints has {pred_joints.shape[0]} frames, gt_joints {gt_joints.shape[0]}")
    N = int(gt_joints.shape[0])
    if N == 0:
        raise ValueError("pose_metrics needs at least one frame, got 0")
    diff = pred_joints.double() - gt_joints.double()
    err = diff.norm(dim=-1)  # (N, J)
    frame_err = err.mean(-1)
    rmse = torch.tensor([exact_mean(err[:, j].pow(2)) for j in range(J)], dtype=torch.float64).sqrt() * 100.0
    bone_src = pred_joints
    if pred_q is not None:
        if bones is None:
            raise ValueError("pose_metrics: bones is required together with pred_q")
        fk = skeleton.joints(pred_q.double(), bones.double())
        if float((fk - pred_joints.double()).abs().max()) <= 1e-3:
            bone_src = fk
    if ref_bones is not None:
        rb = ref_bones.double().reshape(-1, ref_bones.shape[-1]).expand(N, -1)
        q0 = torch.zeros(N, len(skeleton.dof_names), dtype=torch.float64)  # lengths do not depend on q
        ref = bone_lengths(skeleton.joints(q0, rb), skeleton.parents)
    else:
        ref = bone_lengths(gt_joints, skeleton.parents)
    bl_err = (bone_lengths(bone_src, skeleton.parents) - ref).abs()
    return {
        "mean_joint_error_cm": exact_mean(err) * 100.0,
        "per_joint_rmse_cm": {n: float(v) for n, v in zip(skeleton.joint_names, rmse.tolist())},
        "frac_under_4cm": exact_mean(frame_err < 0.04),
        "frac_under_6cm": exact_mean(frame_err < 0.06),
        "bone_length_error_cm": exact_mean(bl_err) * 100.0,
        "n_frames": N,
    }


def accuracy_curve(errors: Tensor, thresholds: Union[Sequence[float], Tensor]) -> Tensor:
    """Fraction of frames whose error is under each threshold (Fig. 5).

    Args:
        errors: (N,) per-frame errors (any unit, e.g. `per_frame_errors * 100` for cm).
        thresholds: (T,) in the same unit.

    Returns:
        (T,) float64 fractions in [0, 1].
    """
    e = torch.as_tensor(errors).double().reshape(-1)
    t = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1)
    if e.numel() == 0:
        raise ValueError("accuracy_curve needs at least one error, got 0")
    return (e.unsqueeze(0) < t.unsqueeze(1)).double().mean(1)


def group_errors_cm(pred_joints: Tensor, gt_joints: Tensor, skeleton: Skeleton) -> Dict[str, float]:
    """Mean joint error (cm) over the joints each stage group moves directly.

    A group's joints are `skeleton.group_joints[group]` plus their children (the
    joints whose position the group's rotations set), e.g. the root group is judged
    on the pelvis, spine and hips, a limb on its elbow/knee, wrist/ankle and ends.
    """
    err = (pred_joints.double() - gt_joints.double()).norm(dim=-1)  # (N, J)
    parents = skeleton.parents.tolist()
    out = {}
    for g, js in skeleton.group_joints.items():
        sel = set(js) | {c for c, p in enumerate(parents) if p in js}
        idx = torch.tensor(sorted(sel), dtype=torch.long)
        out[g] = exact_mean(err[:, idx]) * 100.0
    return out
