"""Automatic subject calibration (paper §3): a new user's `bones` from T-pose depth frames.

The cascade needs the user's segment lengths and radii. As in the paper, a body-part
classification forest trained on rendered T-poses of many body shapes labels the
pixels of the user's T-pose frame, a weighted mean shift per joint finds the joints
(`baselines.body_parts.BodyPartPoseEstimator`), and the twelve lengths follow from
distances between neighbouring joint estimates: each length has joint pairs whose
distance depends on that length alone (both sides where the skeleton has two), with
the T-pose distance per metre of length read off the skeleton itself. With several
frames the per-frame lengths are combined by their median. The twelve radii cannot
be seen as joint distances; they are the default radii scaled by the estimated
height: the vertical extent of the T-pose point cloud (level camera, upright
subject). The height also gives a prior for each length (the default length scaled
by height / default height): measured lengths are clipped to +-30 % of it, and an
optional per-length linear model `a measured + b prior`, fitted by least squares on
rendered training T-poses (`fit_length_model`), weighs the two by how reliable each
joint pair's distance proved to be.
"""

import math
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from .. import BACKGROUND
from .body_parts import BodyPartPoseEstimator, BodyPartsError, synthetic_frames
from ..skeleton.body import BodySampler
from ..camera.pinhole import Camera
from ..skeleton.definition import LENGTH_NAMES, Skeleton, tpose_poses

__all__ = [
    "CalibrationError",
    "LENGTH_PAIRS",
    "HEIGHT_LENGTHS",
    "length_coefficients",
    "measured_lengths",
    "foreground_height",
    "default_height",
    "bones_from_joints",
    "calibrate",
    "fit_length_model",
    "tpose_frames",
    "length_errors_cm",
    "fit_height_model",
    "bones_from_height",
    "calibrate_from_height",
]


class CalibrationError(BodyPartsError):
    """A bad calibration input; the message names it and what was expected."""


# Joint pairs whose distance depends on one length only (at the T-pose for the clavicle,
# whose shoulder-to-shoulder span also depends on the clavicle angles).
LENGTH_PAIRS: Dict[str, List[Tuple[str, str]]] = {
    "pelvis": [("lfemur", "rfemur")],
    "lowerback": [("root", "upperback")],
    "upperback": [("upperback", "head")],
    "head": [("head", "head_end")],
    "clavicle": [("lhumerus", "rhumerus")],
    "humerus": [("lhumerus", "lradius"), ("rhumerus", "rradius")],
    "radius": [("lradius", "lhand"), ("rradius", "rhand")],
    "hand": [("lhand", "lhand_end"), ("rhand", "rhand_end")],
    "femur": [("lfemur", "ltibia"), ("rfemur", "rtibia")],
    "tibia": [("ltibia", "lfoot"), ("rtibia", "rfoot")],
    "foot": [("lfoot", "ltoes"), ("rfoot", "rtoes")],
    "toes": [("ltoes", "ltoes_end"), ("rtoes", "rtoes_end")],
}

# The vertical chain whose sum stands for the body height when scaling the radii.
HEIGHT_LENGTHS: Tuple[str, ...] = ("lowerback", "upperback", "head", "femur", "tibia")


def _pairs(skeleton: Skeleton) -> Tuple[Tensor, Tensor, Tensor]:
    """(n_pairs,) joint indices a, b and the length index of each pair."""
    names = skeleton.joint_names
    a, b, k = [], [], []
    for li, ln in enumerate(LENGTH_NAMES):
        for ja, jb in LENGTH_PAIRS[ln]:
            a.append(names.index(ja))
            b.append(names.index(jb))
            k.append(li)
    return torch.tensor(a), torch.tensor(b), torch.tensor(k)


def length_coefficients(skeleton: Skeleton) -> Tensor:
    """T-pose distance of each length's joint pairs per metre of that length.

    Evaluated by the skeleton's own FK with all lengths but one at zero, so the table
    follows any change of the skeleton's offsets.

    Returns:
        (n_pairs,) float64, in the pair order of `LENGTH_PAIRS` over `LENGTH_NAMES`.
    """
    a, b, k = _pairs(skeleton)
    nb = len(skeleton.bone_names)
    q = skeleton.t_pose().double().unsqueeze(0)
    eye = torch.zeros(len(LENGTH_NAMES), nb, dtype=torch.float64)
    eye[torch.arange(len(LENGTH_NAMES)), torch.arange(len(LENGTH_NAMES))] = 1.0
    p = skeleton.joints(q.expand(len(LENGTH_NAMES), -1), eye)  # (n_lengths, J, 3)
    return (p[k, a] - p[k, b]).norm(dim=-1)


def foreground_height(depth: Tensor, camera: Camera, quantile: float = 0.0005) -> Tensor:
    """Vertical extent of each frame's foreground point cloud (camera y), metres.

    With a level camera and an upright subject this is the standing height (head top
    to the lowest visible point of the feet). The extreme `quantile` of points at each
    end is dropped so that a few stray sensor pixels do not count.

    Args:
        depth: (B, H, W) float32 metres. camera: its camera.

    Returns:
        (B,) float32 (0 for a frame without foreground).
    """
    if depth.dim() != 3 or depth.shape[1] != camera.height or depth.shape[2] != camera.width:
        raise CalibrationError(f"depth must have shape (B, {camera.height}, {camera.width}), got {list(depth.shape)}")
    d = depth.detach().float().cpu().numpy()
    out = torch.zeros(depth.shape[0])
    qs = torch.tensor([quantile, 1.0 - quantile])
    # y = z (row - cy) / fy of the pixels `camera.backproject` counts (near <= z <= far), one
    # frame at a time in numpy: the whole batch's (B, H, W, 3) points are large, and torch
    # ops on a frame's 10^5 pixels go multi-threaded, which a busy machine slows 100-fold
    v = (np.arange(camera.height, dtype=np.float32) - np.float32(camera.cy)) / np.float32(camera.fy)
    for i in range(depth.shape[0]):
        rows, cols = np.nonzero((d[i] >= camera.near) & (d[i] <= camera.far))
        y = torch.from_numpy(d[i][rows, cols] * v[rows])
        if y.numel():
            lo, hi = torch.quantile(y, qs)
            out[i] = hi - lo
    return out


def default_height(skeleton: Skeleton) -> float:
    """Standing height of the default bones (`body.BodyModel.height`), metres."""
    from ..skeleton.body import BodyModel

    return float(BodyModel(skeleton).height(skeleton.default_bones().double().unsqueeze(0))[0])


def measured_lengths(joints: Tensor, skeleton: Skeleton) -> Tensor:
    """Per-frame lengths from joint distances (mean over each length's pairs).

    Args:
        joints: (F, J, 3) metres.

    Returns:
        (F, n_lengths) float64 metres.
    """
    nl = len(LENGTH_NAMES)
    a, b, k = _pairs(skeleton)
    coef = length_coefficients(skeleton)
    d = (joints[:, a].double() - joints[:, b].double()).norm(dim=-1) / coef  # (F, n_pairs)
    per = torch.zeros(joints.shape[0], nl, dtype=torch.float64).index_add_(1, k, d)
    return per / torch.bincount(k, minlength=nl).double()


def bones_from_joints(joints: Tensor, skeleton: Skeleton, height: Optional[float] = None,
                      model: Optional[Tensor] = None, clip: float = 0.3) -> Tensor:
    """Segment lengths from joint positions of T-pose frames; radii scaled by height.

    Without `height`, the lengths are the median over frames of the measured ones and
    the height scale is the measured vertical chain (`HEIGHT_LENGTHS`) relative to the
    default's. With `height` (e.g. `foreground_height`), each measured length is first
    clipped to `(1 +- clip)` times its height prior (default length * height / default
    height), and `model` (n_lengths, 2) combines the two:
    `length = model[:, 0] * measured + model[:, 1] * prior` (identity `[1, 0]` if None).

    Args:
        joints: (F, J, 3) or (J, 3) metres, one subject in (near) T-pose.
        skeleton: gives joint names, default bones and the pair coefficients.
        height: the subject's standing height, metres, or None.
        model: optional (n_lengths, 2) weights from `fit_length_model` (needs `height`).
        clip: relative clipping band around the height prior.

    Returns:
        (n_bones,) float32: lengths then the default radii times the height scale.

    Raises:
        CalibrationError: wrong shapes, non-finite joints, `model` without `height`.
    """
    J = len(skeleton.joint_names)
    j = joints.unsqueeze(0) if joints.dim() == 2 else joints
    if j.dim() != 3 or j.shape[1:] != (J, 3) or j.shape[0] == 0:
        raise CalibrationError(f"joints must be (F, {J}, 3) or ({J}, 3) with F >= 1, got {list(joints.shape)}")
    if not bool(torch.isfinite(j).all()):
        raise CalibrationError("joints contain non-finite values")
    nl = len(LENGTH_NAMES)
    default = skeleton.default_bones().double()
    per = measured_lengths(j, skeleton)
    if height is None:
        if model is not None:
            raise CalibrationError("a length model needs the subject's height")
        lengths = per.median(0).values
        hi = torch.tensor([LENGTH_NAMES.index(n) for n in HEIGHT_LENGTHS])
        s = lengths[hi].sum() / default[hi].sum()
        return torch.cat([lengths, default[nl:] * s]).float()
    if not (isinstance(height, (int, float)) and math.isfinite(height) and height > 0):
        raise CalibrationError(f"height must be a positive number of metres, got {height!r}")
    s = float(height) / default_height(skeleton)
    prior = default[:nl] * s
    measured = torch.minimum(torch.maximum(per, prior * (1.0 - clip)), prior * (1.0 + clip)).median(0).values
    w = torch.tensor([[1.0, 0.0]] * nl, dtype=torch.float64) if model is None else model.double()
    if w.shape != (nl, 2):
        raise CalibrationError(f"model must be ({nl}, 2), got {list(w.shape)}")
    lengths = w[:, 0] * measured + w[:, 1] * prior
    return torch.cat([lengths, default[nl:] * s]).float()


def _as_frames(depth_tpose: Tensor, camera: Camera) -> Tensor:
    """(B, H, W) T-pose frames of `camera` from (H, W) or (B, H, W); CalibrationError otherwise."""
    if not isinstance(depth_tpose, Tensor) or depth_tpose.dim() not in (2, 3):
        got = list(depth_tpose.shape) if isinstance(depth_tpose, Tensor) else type(depth_tpose).__name__
        raise CalibrationError(f"depth_tpose must be (H, W) or (B, H, W), got {got}")
    d = depth_tpose.unsqueeze(0) if depth_tpose.dim() == 2 else depth_tpose
    if d.shape[0] == 0 or tuple(d.shape[1:]) != (camera.height, camera.width):
        raise CalibrationError(f"depth_tpose frames must be ({camera.height}, {camera.width}) for this camera, "
                               f"got {list(depth_tpose.shape)}")
    return d


def _check_frames(depth_tpose: Tensor, camera: Camera, classifier: BodyPartPoseEstimator) -> Tensor:
    d = _as_frames(depth_tpose, camera)
    if camera.to_dict() != classifier.camera.to_dict():
        raise CalibrationError(f"camera {camera.to_dict()} differs from the estimator's {classifier.camera.to_dict()}")
    empty = ~((d < BACKGROUND) & (d > 0)).flatten(1).any(1)
    if bool(empty.any()):
        raise CalibrationError(f"T-pose frames {empty.nonzero().flatten().tolist()} have no foreground pixel")
    return d.float()


def calibrate(depth_tpose: Tensor, camera: Camera, classifier: BodyPartPoseEstimator, skeleton: Skeleton,
              model: Optional[Tensor] = None, use_height: bool = True) -> Tensor:
    """The §3 calibration: a subject's `bones` from one or several T-pose depth frames.

    Joints by the classifier + mean shift, lengths from neighbouring joint distances
    (median over frames), the height from the point cloud's vertical extent (median
    over frames), radii scaled by that height (see `bones_from_joints`).

    Args:
        depth_tpose: (H, W) or (B, H, W) float32 metres of one subject, `BACKGROUND` where empty.
        camera: the camera of the frames; must equal the estimator's camera.
        classifier: a fitted `BodyPartPoseEstimator` (forest + mean shift), best trained
            on rendered T-poses (`tpose_frames`).
        skeleton: the kinematic skeleton.
        model: optional (n_lengths, 2) length model from `fit_length_model`.
        use_height: measure the height from the point cloud (needs a level camera and
            an upright subject); False derives it from the estimated lengths.

    Returns:
        (n_bones,) float32 metres: lengths then radii (`skeleton.bone_names`).

    Raises:
        CalibrationError: bad shapes, a camera mismatch, or frames without foreground.
    """
    d = _check_frames(depth_tpose, camera, classifier)
    joints = classifier(d)
    height = float(foreground_height(d, camera).median()) if use_height else None
    return bones_from_joints(joints, skeleton, height, model)


def fit_length_model(classifier: BodyPartPoseEstimator, depth: Tensor, bones: Tensor, skeleton: Skeleton,
                     camera: Camera, ridge: float = 1e-3, joints: Optional[Tensor] = None) -> Tensor:
    """Least-squares weights of measured vs height-prior lengths, from training T-poses.

    For each length k: `true_k ~ a_k measured_k + b_k prior_k` over the training
    subjects (one frame each), with a small ridge towards `(0, 1)` (the prior alone)
    that keeps a degenerate fit defined.

    Args:
        classifier: the fitted estimator. depth: (B, H, W) T-pose frames, one subject each.
        bones: (B, n_bones) their true bones. skeleton, camera: as in `calibrate`.
        ridge: strength of the pull towards the prior alone (relative to the data).
        joints: optional (B, J, 3) joints the classifier gives on `depth` (e.g. from
            `fit_offsets`), which saves running it again.

    Returns:
        (n_lengths, 2) float32.
    """
    nl = len(LENGTH_NAMES)
    if bones.dim() != 2 or bones.shape[0] != depth.shape[0] or depth.shape[0] < 2:
        raise CalibrationError(f"bones must be ({depth.shape[0]}, n_bones) with at least 2 subjects, "
                               f"got {list(bones.shape)}")
    d = _check_frames(depth, camera, classifier)
    if joints is None:
        joints = classifier(d)
    elif joints.shape != (d.shape[0], len(skeleton.joint_names), 3):
        raise CalibrationError(f"joints must be ({d.shape[0]}, {len(skeleton.joint_names)}, 3), "
                               f"got {list(joints.shape)}")
    heights = foreground_height(d, camera)
    h0 = default_height(skeleton)
    default = skeleton.default_bones().double()[:nl]
    M = torch.stack([bones_from_joints(joints[i], skeleton, float(heights[i]))[:nl] for i in range(d.shape[0])])
    P = heights.double().unsqueeze(1) / h0 * default
    M, T = M.double(), bones[:, :nl].double()
    out = torch.zeros(nl, 2, dtype=torch.float64)
    target = torch.tensor([0.0, 1.0], dtype=torch.float64)
    for k in range(nl):
        A = torch.stack([M[:, k], P[:, k]], 1)
        lam = ridge * float((A * A).sum()) / A.shape[0]
        rhs = A.t() @ T[:, k] + lam * target
        out[k] = torch.linalg.solve(A.t() @ A + lam * torch.eye(2, dtype=torch.float64), rhs)
    return out.float()


def tpose_frames(n: int, seed: int, camera: Optional[Camera] = None, sampler: Optional[BodySampler] = None,
                 noise: Optional[torch.nn.Module] = None, jitter_deg: float = 3.0,
                 placement: Optional[Dict] = None) -> Dict[str, Tensor]:
    """Rendered T-pose frames of `n` sampled bodies (one body per frame).

    Args:
        n: frames. seed: seeds poses, bodies, placements and noise.
        camera, sampler, noise: as in `baselines.body_parts.synthetic_frames`.
        jitter_deg: see `tpose_poses`.
        placement: `data.build.place` settings; default: facing the camera within
            +-15 deg, root 2.0-3.5 m away (the whole arm span in view).

    Returns:
        {"depth", "labels", "q", "bones", "joints"} as `synthetic_frames`.
    """
    g = torch.Generator().manual_seed(int(seed) * 4 + 7)
    poses = tpose_poses(n, g, jitter_deg)
    pl = {"yaw_deg": (-15.0, 15.0), "distance": (2.0, 3.5)}
    pl.update(placement or {})
    return synthetic_frames(n, int(seed), camera=camera, poses=poses, sampler=sampler, noise=noise, placement=pl)


def fit_height_model(heights: Tensor, bones: Tensor, ridge: float = 1e-6) -> Tensor:
    """Least-squares `bone_k ~ a_k h + b_k` of every bone on the measured foreground height.

    The measured height (`foreground_height` of a T-pose frame) is not the standing
    height: a level camera below the head and above the feet sees neither the head top
    nor the soles edge-on (Kinect v2 at 0.9 m: 2.7 cm short for the default adult, at
    1.75 m 4.9 cm), so the scale of the default body is learned from training bodies
    seen the same way rather than taken as `h / default_height`.

    Args:
        heights: (S,) measured heights of S >= 2 training subjects, metres.
        bones: (S, n_bones) their true bones.
        ridge: relative pull of the slope towards 0 (keeps S = 2 with equal heights defined).

    Returns:
        (n_bones, 2) float32: slope a and intercept b per bone.

    Raises:
        CalibrationError: shapes that do not match, fewer than 2 subjects, non-finite values.
    """
    h = torch.as_tensor(heights).double().reshape(-1)
    if bones.dim() != 2 or bones.shape[0] != h.shape[0] or h.shape[0] < 2:
        raise CalibrationError(f"bones must be ({h.shape[0]}, n_bones) with at least 2 subjects, "
                               f"got {list(bones.shape)}")
    if not (bool(torch.isfinite(h).all()) and bool((h > 0).all()) and bool(torch.isfinite(bones).all())):
        raise CalibrationError("heights must be positive and finite and bones finite")
    # the normal equations from correctly rounded sums: a BLAS reduction over the subjects
    # would round differently with another thread count (and so change the bones' bits)
    hs, b = h.tolist(), bones.double()
    s_hh, s_h, n = math.fsum(v * v for v in hs), math.fsum(hs), float(len(hs))
    AtA = torch.tensor([[s_hh * (1.0 + ridge), s_h], [s_h, n]], dtype=torch.float64)
    rhs = torch.tensor([[math.fsum(v * w for v, w in zip(hs, col)), math.fsum(col)] for col in b.t().tolist()],
                       dtype=torch.float64)  # (n_bones, 2)
    sol = torch.linalg.solve(AtA, rhs.t())  # (2, n_bones)
    return sol.t().contiguous().float()


def bones_from_height(height: Tensor, skeleton: Skeleton, model: Optional[Tensor] = None) -> Tensor:
    """The height-scaled default body of measured heights.

    Args:
        height: (S,) measured heights (`foreground_height`), metres.
        skeleton: gives the default bones.
        model: (n_bones, 2) from `fit_height_model`; None scales the default bones by
            `height / default_height` (no correction of the measurement's bias).

    Returns:
        (S, n_bones) float32 metres.
    """
    h = torch.as_tensor(height).double().reshape(-1, 1)
    if model is None:
        return (skeleton.default_bones().double().unsqueeze(0) * h / default_height(skeleton)).float()
    nb = len(skeleton.bone_names)
    if tuple(model.shape) != (nb, 2):
        raise CalibrationError(f"height model must be ({nb}, 2), got {list(model.shape)}")
    m = model.double()
    return (h * m[:, 0].unsqueeze(0) + m[:, 1].unsqueeze(0)).float()


def calibrate_from_height(depth_tpose: Tensor, camera: Camera, skeleton: Skeleton,
                          model: Optional[Tensor] = None) -> Tuple[Tensor, float]:
    """A subject's `bones` from T-pose frames without a body-part forest: the height-scaled default body.

    The height is the median over the frames of `foreground_height` (level camera,
    upright subject, foreground only).

    Args:
        depth_tpose: (H, W) or (B, H, W) float32 metres of one subject, `BACKGROUND` where empty.
        camera: the frames' camera. skeleton: the skeleton.
        model: optional (n_bones, 2) from `fit_height_model` (trained on frames of this camera).

    Returns:
        bones: (n_bones,) float32 metres. height: the median measured height, metres.

    Raises:
        CalibrationError: bad shapes, or a frame without foreground.
    """
    d = _as_frames(depth_tpose, camera)
    h = foreground_height(d.float(), camera)
    if bool((h <= 0).any()):
        raise CalibrationError(f"T-pose frames {(h <= 0).nonzero().flatten().tolist()} have no foreground "
                               f"of any height")
    med = h.median().reshape(1)
    return bones_from_height(med, skeleton, model)[0], float(med[0])


def length_errors_cm(est_bones: Tensor, true_bones: Tensor) -> Dict[str, float]:
    """Mean absolute length and radius errors (cm) of (n_bones,) or (S, n_bones) estimates."""
    nl = len(LENGTH_NAMES)
    e = (est_bones.double().reshape(-1, est_bones.shape[-1]) - true_bones.double().reshape(-1, true_bones.shape[-1]))
    e = e.abs() * 100.0
    return {"length_error_cm": float(e[:, :nl].mean()), "radius_error_cm": float(e[:, nl:].mean()),
            "max_length_error_cm": float(e[:, :nl].max())}
