"""The paper's "Kinect-like" baseline (§5.3): Shotton et al.'s body-part forest + mean shift.

Shotton et al. (CVPR 2011, CACM 2013) label every foreground pixel with a body part
by a random forest on depth-invariant features `f = d(x + u/d(x)) - d(x + v/d(x))`
(offsets u, v in pixel-metres, probes off the body or the image read `BACKGROUND`),
then find each joint as a mode of a weighted Gaussian mean shift over the pixels'
3D points, pushed from the visible surface into the body by a learned offset. This
module implements that pipeline on our renderer's parts (`body.PART_NAMES`) and our
24 joints. The forest is fitted by scikit-learn (`ExtraTreesClassifier` by default,
or `RandomForestClassifier`) and evaluated as a `learners.forest.FlatForest` built
from the per-leaf class fractions (equal to `predict_proba` to 1e-6; pure torch),
or optionally by `predict_proba` itself.

Our parts are segments, not joint-centred blobs as Shotton's, so a joint between
two parts takes the density `4 s_a s_b`, largest on the boundary between them,
where `s` are the part probabilities averaged over a 3 cm neighbourhood in 3D
(so that a boundary exists even between confidently labelled parts); a one-part
joint (the pelvis centre) and an end site take the part's probability. The mode is
moved into the body by a learned per-joint offset: Shotton's distance along the
viewing ray (`offset_mode="ray"`) or, the default, a camera-frame vector (which also
corrects the sideways/vertical bias of boundaries such as chest/shoulder for the
clavicle roots). An end site is then extrapolated from its parent joint along the
parent -> part-mode direction by a learned factor (the part mode sits at the part's
centre, the end site at its tip). The joints are free 3D points, so their bone
lengths vary: the metric the kinematic cascade wins by construction.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Iterable, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor, nn

from .. import BACKGROUND
from ..skeleton.body import N_PARTS, PART_NAMES, BodyModel, BodySampler
from ..camera.pinhole import Camera
from ..config.constraints import BODY_PARTS, check_value
from ..learners.forest import FlatForest
from ..ops.foreground import is_foreground, pixel_rays, select_foreground
from ..skeleton.definition import Skeleton

__all__ = [
    "JOINT_PARTS",
    "BodyPartsError",
    "sample_offsets",
    "depth_features",
    "sample_training_pixels",
    "evenly_spaced_foreground",
    "PartClassifier",
    "fit_part_classifier",
    "fit_part_classifier_chunks",
    "smooth_probabilities",
    "weighted_mean_shift",
    "BodyPartPoseEstimator",
    "fit_body_part_estimator",
    "synthetic_frames",
]

N_LABELS: int = N_PARTS + 1  # label 0 = background

# Which parts' pixels vote for each joint: two parts = the boundary between them,
# one part = the part itself (end sites: the extremal part).
JOINT_PARTS: Dict[str, Tuple[str, ...]] = {
    "root": ("pelvis",),
    "upperback": ("abdomen", "chest"),
    "head": ("chest", "neck"),
    "head_end": ("head",),
}
for _s in ("l", "r"):
    JOINT_PARTS.update({
        f"{_s}clavicle": ("chest", f"{_s}shoulder"),
        f"{_s}humerus": (f"{_s}shoulder", f"{_s}upperarm"),
        f"{_s}radius": (f"{_s}upperarm", f"{_s}forearm"),
        f"{_s}hand": (f"{_s}forearm", f"{_s}hand"),
        f"{_s}hand_end": (f"{_s}hand",),
        f"{_s}femur": ("pelvis", f"{_s}thigh"),
        f"{_s}tibia": (f"{_s}thigh", f"{_s}shin"),
        f"{_s}foot": (f"{_s}shin", f"{_s}foot"),
        f"{_s}toes": (f"{_s}foot", f"{_s}toes"),
        f"{_s}toes_end": (f"{_s}toes",),
    })
del _s

DEFAULT_ROOT = (0.0, 0.0, 2.5)


class BodyPartsError(ValueError):
    """A bad argument of the body-part baseline; the message names it and what was expected."""


def _error(key: str, message: str) -> BodyPartsError:
    return BodyPartsError(f"{key}: {message}")


def _check(**values: Any) -> None:
    """Check arguments against `config.constraints.BODY_PARTS` (in the order given)."""
    for key, value in values.items():
        check_value(key, value, BODY_PARTS[key], _error)


# --------------------------------------------------------------------------- features
def sample_offsets(n_features: int, radius: float, unary_fraction: float = 0.25,
                   generator: Optional[torch.Generator] = None) -> Tensor:
    """Random probe offset pairs of Shotton's depth-difference features.

    Args:
        n_features: F >= 1.
        radius: offsets are uniform in the disc of this radius, pixel-metres (the image
            offset is `radius / depth` pixels; Kinect v2 f = 365.5 px: 80 px m = 0.22 m).
        unary_fraction: share of features with `v = 0` (the probe minus the pixel's own depth).
        generator: randomness.

    Returns:
        (F, 2, 2) float32: `[:, 0]` is u, `[:, 1]` is v, each (column, row) pixel-metres.
    """
    _check(n_features=n_features, radius=radius, unary_fraction=unary_fraction)
    u = torch.rand(n_features, 2, 2, generator=generator, dtype=torch.float64)
    r = radius * u[..., 0].sqrt()
    a = 2.0 * math.pi * u[..., 1]
    off = torch.stack([r * torch.cos(a), r * torch.sin(a)], -1)  # (F, 2, 2)
    n_unary = int(round(unary_fraction * n_features))
    off[:n_unary, 1] = 0.0
    return off.float()


def _check_depth(depth: Tensor) -> None:
    if not isinstance(depth, Tensor) or depth.dim() != 3 or not depth.is_floating_point():
        shape = list(depth.shape) if isinstance(depth, Tensor) else type(depth).__name__
        raise BodyPartsError(f"depth must be a (B, H, W) float tensor in metres, got {shape}")


def depth_features(depth: Tensor, frame: Tensor, rows: Tensor, cols: Tensor, offsets: Tensor,
                   chunk: int = 8192) -> Tensor:
    """Depth-invariant pixel features `d(x + u/d(x)) - d(x + v/d(x))` for many pixels.

    Probe positions are rounded to the nearest pixel (`floor(u / d + 0.5)` in float32);
    probes off the image read `BACKGROUND`, as do background pixels.

    Args:
        depth: (B, H, W) float32 metres.
        frame, rows, cols: (N,) long: image index, row and column of each pixel (its
            depth should be foreground; a background pixel gets offsets of ~0 pixels).
        offsets: (F, 2, 2) from `sample_offsets`, pixel-metres.
        chunk: pixels per pass (bounds memory at chunk * F * 2 probes).

    Returns:
        (N, F) float32 metres.
    """
    _check_depth(depth)
    if offsets.dim() != 3 or offsets.shape[1:] != (2, 2):
        raise BodyPartsError(f"offsets must have shape (F, 2, 2), got {list(offsets.shape)}")
    if not (frame.shape == rows.shape == cols.shape) or frame.dim() != 1:
        raise BodyPartsError(f"frame, rows, cols must be (N,) each, got {list(frame.shape)}, "
                             f"{list(rows.shape)}, {list(cols.shape)}")
    B, H, W = depth.shape
    # A one-pixel BACKGROUND border: every off-image probe is clamped onto it, so the
    # gather needs no inside mask.
    Hp, Wp = H + 2, W + 2
    pad = torch.full((B, Hp, Wp), BACKGROUND, dtype=torch.float32)
    pad[:, 1:-1, 1:-1] = depth
    flat = pad.reshape(-1)
    N, F = int(frame.shape[0]), int(offsets.shape[0])
    out = torch.empty(N, F, dtype=torch.float32)
    off = offsets.float()
    du, dv = off[..., 0].reshape(1, 2 * F), off[..., 1].reshape(1, 2 * F)  # (u, v) interleaved per feature
    for s in range(0, N, chunk):
        f = frame[s:s + chunk].long() * (Hp * Wp)
        r, c = rows[s:s + chunk].long() + 1, cols[s:s + chunk].long() + 1
        inv = (1.0 / flat[f + r * Wp + c]).unsqueeze(1)
        pu = torch.floor(du * inv + 0.5).clamp_(-W, W).to(torch.int32)
        pv = torch.floor(dv * inv + 0.5).clamp_(-H, H).to(torch.int32)
        pu = (pu + c.to(torch.int32).unsqueeze(1)).clamp_(0, Wp - 1)
        pv = (pv + r.to(torch.int32).unsqueeze(1)).clamp_(0, Hp - 1)
        val = flat[(pv * Wp + pu).long() + f.unsqueeze(1)].view(-1, F, 2)
        out[s:s + chunk] = val[..., 0] - val[..., 1]
    return out


def sample_training_pixels(labels: Tensor, n_per_image: int,
                           generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """Uniformly chosen foreground pixels of each image, without replacement.

    Args:
        labels: (B, H, W) part labels, 0 = background.
        n_per_image: pixels per image (all of an image's foreground if it has fewer).
        generator: randomness.

    Returns:
        frame, rows, cols: (N,) long, grouped by frame.
    """
    if labels.dim() != 3:
        raise BodyPartsError(f"labels must be (B, H, W), got {list(labels.shape)}")
    _check(n_per_image=n_per_image)
    B, H, W = labels.shape
    fg = (labels.reshape(B, -1) > 0).nonzero()  # (M, 2) sorted by frame
    if fg.shape[0] == 0:
        e = torch.zeros(0, dtype=torch.long)
        return e, e, e
    key = torch.rand(fg.shape[0], generator=generator, dtype=torch.float64) + fg[:, 0].double() * 2.0
    order = torch.argsort(key)  # frame-major, random within a frame
    fr = fg[order, 0]
    start = torch.searchsorted(fr, torch.arange(B))
    rank = torch.arange(fr.shape[0]) - start[fr]
    keep = order[rank < n_per_image]
    keep = keep.sort().values
    pos = fg[keep, 1]
    return fg[keep, 0], pos // W, pos % W


def evenly_spaced_foreground(depth: Tensor, n_points: int) -> Tuple[Tensor, Tensor]:
    """A fixed-size, deterministic subsample of each image's foreground pixels.

    The foreground pixels in row-major order are thinned to `n_points` evenly spaced
    ones (all of them, padded, when there are fewer).

    Args:
        depth: (B, H, W) metres, `BACKGROUND` (or non-finite, or <= 0) where empty.
        n_points: P >= 1.

    Returns:
        pos: (B, P) long flat pixel index `row * W + col` (0 at padding).
        valid: (B, P) bool, False at padding.
    """
    _check_depth(depth)
    _check(n_points=n_points)
    B = depth.shape[0]
    # the baseline counts everything below BACKGROUND itself, not below the cascade's 50 m
    fg = is_foreground(depth, float(BACKGROUND)).reshape(B, -1)
    pos, count = select_foreground(fg, n_points, repeat=False)
    valid = torch.arange(n_points, dtype=torch.int64).unsqueeze(0) < count.unsqueeze(1)
    pos = torch.where(valid, pos, torch.zeros_like(pos))
    return pos, valid


# --------------------------------------------------------------------------- classifier
class PartClassifier(nn.Module):
    """Per-pixel body-part probabilities: probe offsets + a flat classification forest.

    Args:
        offsets: (F, 2, 2) pixel-metre probe offsets (`sample_offsets`).
        forest: `FlatForest` whose output columns are the class fractions of `classes`.
        classes: (C,) long part label of each forest output column.

        estimator: optional fitted scikit-learn forest the flat forest was converted from;
            with `backend="sklearn"` its `predict_proba` (compiled, faster on large pixel
            batches) is used instead of the flat forest (same probabilities to ~1e-7).
        backend: "flat" (torch, `FlatForest`) or "sklearn" (needs `estimator`).

    `forward(depth, frame, rows, cols)` returns (N, N_PARTS + 1) probabilities indexed by
    part label (column 0, the background, is 0 unless the forest was trained on it).
    """

    def __init__(self, offsets: Tensor, forest: FlatForest, classes: Tensor, estimator: Any = None,
                 backend: str = "flat") -> None:
        super().__init__()
        if backend not in ("flat", "sklearn"):
            raise BodyPartsError(f"backend must be 'flat' or 'sklearn', got {backend!r}")
        if backend == "sklearn" and estimator is None:
            raise BodyPartsError("backend='sklearn' needs the scikit-learn estimator")
        self.estimator = estimator
        self.backend = backend
        if forest.n_features != offsets.shape[0] or forest.out_dim != classes.shape[0]:
            raise BodyPartsError(f"forest ({forest.n_features} features, {forest.out_dim} outputs) does not match "
                                 f"{offsets.shape[0]} offsets and {classes.shape[0]} classes")
        if int(classes.min()) < 0 or int(classes.max()) >= N_LABELS:
            raise BodyPartsError(f"classes must be part labels in [0, {N_LABELS}), got {classes.tolist()}")
        self.register_buffer("offsets", offsets.float().clone())
        self.register_buffer("classes", classes.long().clone())
        self.forest = forest

    @classmethod
    def from_sklearn(cls, estimator: Any, offsets: Tensor, backend: str = "flat") -> "PartClassifier":
        """Convert a fitted `RandomForestClassifier`/`ExtraTreesClassifier` (single output).

        Each leaf's value becomes its normalised class fractions, so the flat forest's
        mean over trees equals `estimator.predict_proba`.
        """
        from sklearn.base import is_classifier

        if not is_classifier(estimator) or not hasattr(estimator, "estimators_"):
            raise TypeError(f"expected a fitted scikit-learn classification forest, got {type(estimator).__name__}")
        if getattr(estimator, "n_outputs_", 1) != 1:
            raise TypeError(f"expected a single-output classifier, got n_outputs_={estimator.n_outputs_}")
        ts = [m.tree_ for m in estimator.estimators_]
        values = []
        for t in ts:
            v = np.asarray(t.value, dtype=np.float64)[:, 0, :]
            values.append(v / np.maximum(v.sum(1, keepdims=True), 1e-300))
        forest = FlatForest([t.children_left for t in ts], [t.children_right for t in ts],
                            [t.feature for t in ts], [t.threshold for t in ts], values,
                            int(estimator.n_features_in_))
        return cls(offsets, forest, torch.as_tensor(np.asarray(estimator.classes_, dtype=np.int64)),
                   estimator=estimator, backend=backend)

    def features(self, depth: Tensor, frame: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
        """(N, F) pixel features for this classifier's offsets."""
        return depth_features(depth, frame, rows, cols, self.offsets)

    def forward(self, depth: Tensor, frame: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
        """Part probabilities of pixels.

        Args:
            depth: (B, H, W) float32 metres. frame, rows, cols: (N,) long.

        Returns:
            (N, N_PARTS + 1) float32, rows sum to 1.
        """
        x = self.features(depth, frame, rows, cols)
        if x.shape[0] == 0:
            return torch.zeros(0, N_LABELS)
        if self.backend == "sklearn":
            p = torch.from_numpy(self.estimator.predict_proba(x.numpy()).astype(np.float32))
        else:
            p = self.forest(x)
        out = torch.zeros(x.shape[0], N_LABELS, dtype=torch.float32)
        out[:, self.classes] = p
        return out


def fit_part_classifier(depth: Tensor, labels: Tensor, **kwargs: Any) -> PartClassifier:
    """Fit the per-pixel body-part forest on rendered frames held in memory.

    Args:
        depth: (B, H, W) float32 metres. labels: (B, H, W) part labels (0 = background).
        **kwargs: settings of `fit_part_classifier_chunks`.

    Returns:
        The fitted `PartClassifier`.
    """
    return fit_part_classifier_chunks([(depth, labels)], **kwargs)


def fit_part_classifier_chunks(chunks: Iterable[Tuple[Tensor, Tensor]], *, n_per_image: int = 400,
                               n_features: int = 200, radius: float = 120.0, unary_fraction: float = 0.25,
                               kind: str = "extra", n_trees: int = 6, max_depth: Optional[int] = 20,
                               min_samples_leaf: int = 5, max_features: Any = 40,
                               class_weight: Optional[str] = None, n_jobs: int = 1, seed: int = 0,
                               backend: str = "flat") -> PartClassifier:
    """Fit the per-pixel body-part forest on frames streamed in chunks.

    Only the sampled pixels' features are kept, so the training set can exceed memory
    as images. The defaults were picked on procedural frames (held-out pixel accuracy;
    see the module's report): extremely randomised trees fit several times faster than
    a random forest at equal or better accuracy, and a 120 pixel-metre probe radius
    (0.33 m at Kinect v2's focal length) beats 50-80.

    Args:
        chunks: iterable of (depth (B, H, W) float32 metres, labels (B, H, W)).
        n_per_image: foreground pixels sampled per image (Shotton: 2000).
        n_features, radius, unary_fraction: the candidate features (`sample_offsets`).
        kind: "random" (`RandomForestClassifier`) or "extra" (`ExtraTreesClassifier`).
        n_trees, max_depth, min_samples_leaf, max_features, class_weight, n_jobs:
            scikit-learn's settings (results do not depend on n_jobs).
        seed: seeds the offsets, the pixel sample and the forest.
        backend: inference backend of the returned classifier: "flat" (the torch
            `FlatForest`, default) or "sklearn" (`predict_proba`, ~1.5x faster on the
            forest step, which is a small part of a frame's time).

    Returns:
        The fitted `PartClassifier`.
    """
    _check(kind=kind)
    g = torch.Generator().manual_seed(int(seed))
    offsets = sample_offsets(n_features, radius, unary_fraction, g)
    Xs: List[Tensor] = []
    ys: List[Tensor] = []
    for depth, labels in chunks:
        _check_depth(depth)
        if labels.shape != depth.shape:
            raise BodyPartsError(f"labels must match depth {list(depth.shape)}, got {list(labels.shape)}")
        frame, rows, cols = sample_training_pixels(labels, n_per_image, g)
        Xs.append(depth_features(depth, frame, rows, cols, offsets))
        ys.append(labels[frame, rows, cols].long())
    if not Xs or sum(int(y.shape[0]) for y in ys) == 0:
        raise BodyPartsError("the training frames have no foreground pixel")
    X, y = torch.cat(Xs).numpy(), torch.cat(ys).numpy()
    del Xs
    from sklearn.ensemble import ExtraTreesClassifier, RandomForestClassifier

    est_cls = RandomForestClassifier if kind == "random" else ExtraTreesClassifier
    est = est_cls(n_estimators=int(n_trees), max_depth=max_depth, min_samples_leaf=min_samples_leaf,
                  max_features=max_features, class_weight=class_weight, n_jobs=n_jobs, random_state=int(seed))
    est.fit(X, y)
    return PartClassifier.from_sklearn(est, offsets, backend=backend)


# --------------------------------------------------------------------------- mean shift
def weighted_mean_shift(points: Tensor, weights: Tensor, seeds: Tensor, bandwidth: float,
                        iters: int = 10) -> Tuple[Tensor, Tensor]:
    """Gaussian-kernel weighted mean shift from several seeds, batched.

    Each seed moves to `sum_i w_i k(x_i - m) x_i / sum_i w_i k(x_i - m)`,
    `k(r) = exp(-|r|^2 / (2 h^2))`, for a fixed number of iterations.

    Args:
        points: (B, Q, P, 3) metres: one point set per density (e.g. per joint).
        weights: (B, Q, P) >= 0.
        seeds: (B, Q, K, 3) starting points.
        bandwidth: kernel standard deviation h, metres (> 0).
        iters: iterations (>= 0).

    Returns:
        modes: (B, Q, K, 3). density: (B, Q, K) `sum_i w_i k(x_i - mode)`; a seed whose
        kernel covers no weight stays where it is, with density 0.
    """
    _check(bandwidth=bandwidth, iters=iters)
    if points.dim() != 4 or points.shape[-1] != 3:
        raise BodyPartsError(f"points must be (B, Q, P, 3), got {list(points.shape)}")
    B, Q, P, _ = points.shape
    K = seeds.shape[2] if seeds.dim() == 4 else -1
    if weights.shape != (B, Q, P) or seeds.shape != (B, Q, K, 3):
        raise BodyPartsError(f"expected weights (B, Q, P) = {(B, Q, P)} and seeds (B, Q, K, 3), got "
                             f"{list(weights.shape)} and {list(seeds.shape)}")
    # Centre each point set: the |x|^2 + |m|^2 - 2 m.x expansion then loses no precision.
    w = weights.reshape(B * Q, 1, P)
    centre = (points * (weights.unsqueeze(-1) > 0)).sum(2, keepdim=True) / \
        (weights > 0).sum(2, keepdim=True).clamp_min(1).unsqueeze(-1)  # (B, Q, 1, 3)
    x = (points - centre).reshape(B * Q, P, 3)
    xt = x.transpose(1, 2)  # (BQ, 3, P)
    x2 = x.pow(2).sum(-1).unsqueeze(1)  # (BQ, 1, P)
    m = (seeds - centre).reshape(B * Q, K, 3)
    inv = -0.5 / (bandwidth * bandwidth)

    def kernel(m: Tensor) -> Tensor:
        d2 = torch.baddbmm(x2 + m.pow(2).sum(-1, keepdim=True), m, xt, alpha=-2.0).clamp_min_(0.0)
        return torch.exp_(d2.mul_(inv)).mul_(w)  # (BQ, K, P)

    for _ in range(iters):
        k = kernel(m)
        s = k.sum(-1, keepdim=True)
        new = (k @ x) / s.clamp_min(1e-30)
        m = torch.where(s > 0, new, m)
    dens = kernel(m).sum(-1)
    return m.reshape(B, Q, K, 3) + centre, dens.reshape(B, Q, K)


def smooth_probabilities(points: Tensor, valid: Tensor, probs: Tensor, sigma: float,
                         n_sources: int = 512) -> Tensor:
    """Part probabilities averaged over 3D neighbourhoods (Nadaraya-Watson, Gaussian).

    `s_c(x_i) = sum_k K(x_i - x_k) p_c(x_k) / sum_k K(x_i - x_k)` over an evenly spaced
    subset of `n_sources` valid points of the frame. A pixel near the boundary of two
    parts then carries both, which makes the boundary density `4 s_a s_b` meaningful
    even for confident (or ground-truth, one-hot) labels.

    Args:
        points: (B, P, 3) metres. valid: (B, P) bool. probs: (B, P, C).
        sigma: kernel standard deviation, metres (> 0).
        n_sources: size of the source subset per frame.

    Returns:
        (B, P, C) smoothed probabilities (0 at invalid points).
    """
    _check(sigma=sigma)
    B, P, C = probs.shape
    Ms = min(int(n_sources), P)
    # Evenly spaced over the first `count` entries: over the valid points when they come
    # first, as from `evenly_spaced_foreground`; invalid picks get no weight anyway.
    count = valid.sum(1, keepdim=True)
    i = torch.arange(Ms).unsqueeze(0)
    src = torch.where(count > Ms, (2 * i + 1) * count // (2 * Ms), i).clamp(max=P - 1)  # (B, Ms)
    src_ok = ((i < count) & valid.gather(1, src)).float()
    sp = points.gather(1, src.unsqueeze(-1).expand(B, Ms, 3))
    spr = probs.gather(1, src.unsqueeze(-1).expand(B, Ms, C))
    c = sp.sum(1, keepdim=True) / src_ok.sum(1, keepdim=True).clamp_min(1).unsqueeze(-1)
    x, y = points - c, sp - c
    d2 = (x.pow(2).sum(-1, keepdim=True) + y.pow(2).sum(-1).unsqueeze(1) - 2.0 * x @ y.transpose(1, 2))
    k = torch.exp(d2.clamp_min(0.0) * (-0.5 / (sigma * sigma))) * src_ok.unsqueeze(1)  # (B, P, Ms)
    out = (k @ spr) / k.sum(-1, keepdim=True).clamp_min(1e-30)
    return out * valid.unsqueeze(-1)


# --------------------------------------------------------------------------- estimator
class BodyPartPoseEstimator(nn.Module):
    """Depth image -> per-pixel parts -> joint proposals (N, J, 3), Shotton-style.

    Args:
        classifier: the fitted `PartClassifier`.
        camera: the depth camera (intrinsics for back-projection).
        skeleton: gives joint names and parents (fallbacks, end sites).
        bandwidth: mean-shift kernel width, metres (Shotton: about 0.06).
        prob_threshold: pixel densities below this are ignored (Shotton's lambda).
        n_points: foreground pixels classified per frame (evenly spaced subsample).
        n_seeds: mean-shift starts per joint (the weighted centroid + the best pixels).
        iters: mean-shift iterations.
        max_votes: pixels per joint entering its mean shift (the heaviest ones).
        offset_mode: "ray" (Shotton: the mode moves `z_offset` along the viewing ray) or
            "camera" (inner joints move by a learned camera-frame vector `xyz_offset`,
            which also corrects sideways and vertical biases of the part boundaries, e.g.
            the clavicle roots hidden inside the chest; end sites keep the ray offset).
        smooth: width (metres) of the 3D smoothing of the part probabilities before the
            joint densities are formed (`smooth_probabilities`); 0 uses them raw.
        smooth_sources: points per frame the smoothing averages over.
        chunk: frames per internal pass.

    Buffers learned by `fit_offsets`: `z_offset` (J,) metres along the viewing ray
    from the surface mode into the body; `xyz_offset` (J, 3) the camera-frame
    alternative; `end_scale` (J,) extrapolation factor of the
    end sites (1 elsewhere, unused).
    """

    def __init__(self, classifier: PartClassifier, camera: Camera, skeleton: Skeleton, bandwidth: float = 0.06,
                 prob_threshold: float = 0.1, n_points: int = 2048, n_seeds: int = 6, iters: int = 10,
                 max_votes: int = 384, offset_mode: str = "camera", smooth: float = 0.03, smooth_sources: int = 512,
                 chunk: int = 16) -> None:
        super().__init__()
        _check(bandwidth=bandwidth, prob_threshold=prob_threshold, n_points=n_points, n_seeds=n_seeds,
               max_votes=max_votes, chunk=chunk, iters=iters, offset_mode=offset_mode, smooth=smooth,
               smooth_sources=smooth_sources)
        self.offset_mode = offset_mode
        self.smooth = float(smooth)
        self.smooth_sources = smooth_sources
        self.classifier = classifier
        self.camera = camera
        self.skeleton = skeleton
        self.bandwidth, self.prob_threshold = float(bandwidth), float(prob_threshold)
        self.n_points, self.n_seeds, self.iters, self.chunk = n_points, n_seeds, iters, chunk
        self.max_votes = max_votes
        names = list(skeleton.joint_names)
        missing = [n for n in names if n not in JOINT_PARTS]
        if missing:
            raise BodyPartsError(f"no body parts are assigned to joints {missing}")
        a = [PART_NAMES.index(JOINT_PARTS[n][0]) for n in names]
        b = [PART_NAMES.index(JOINT_PARTS[n][-1]) for n in names]
        self.register_buffer("part_a", torch.tensor(a, dtype=torch.long))
        self.register_buffer("part_b", torch.tensor(b, dtype=torch.long))
        self.register_buffer("pair", torch.tensor([len(JOINT_PARTS[n]) == 2 for n in names]))
        self.register_buffer("is_end", torch.tensor([n in skeleton.end_sites for n in names]))
        self.register_buffer("z_offset", torch.zeros(len(names)))
        self.register_buffer("xyz_offset", torch.zeros(len(names), 3))
        self.register_buffer("end_scale", torch.ones(len(names)))

    # ------------------------------------------------------------ per-pixel stage
    def pixel_probabilities(self, depth: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """Classify the evenly spaced foreground pixels of each frame.

        Args:
            depth: (B, H, W) float32 metres.

        Returns:
            points: (B, P, 3) camera-frame points (0 at padding). valid: (B, P) bool.
            probs: (B, P, N_PARTS + 1) part probabilities (0 at padding).
            pos: (B, P) long flat pixel index (`row * W + col`).
        """
        _check_depth(depth)
        cam = self.camera
        B, H, W = depth.shape
        if (H, W) != (cam.height, cam.width):
            raise BodyPartsError(f"depth frames are {(H, W)}, the camera expects {(cam.height, cam.width)}")
        pos, valid = evenly_spaced_foreground(depth, self.n_points)
        P = pos.shape[1]
        rows, cols = pos // W, pos % W
        z = depth.reshape(B, -1).gather(1, pos).float()
        z = torch.where(valid, z, torch.zeros_like(z))
        intr = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float32)
        rx, ry = pixel_rays(cols.float(), rows.float(), intr)
        points = torch.stack([rx * z, ry * z, z], -1)
        probs = torch.zeros(B, P, N_LABELS)
        fb, fp = valid.nonzero(as_tuple=True)
        if fb.numel():
            probs[fb, fp] = self.classifier(depth, fb, rows[fb, fp], cols[fb, fp])
        return points, valid, probs, pos

    # ------------------------------------------------------------ joint stage
    def joint_weights(self, points: Tensor, valid: Tensor, probs: Tensor, union: bool = False) -> Tensor:
        """Per-joint pixel weights (B, J, P): density of the joint's part(s) times depth^2.

        A two-part joint uses `4 p_a p_b` (1 on an even boundary), a one-part joint `p_a`;
        values under `prob_threshold` count 0. `union=True` gives the fallback
        `p_a + p_b` (unthresholded) for joints whose boundary is not seen.
        """
        pa = probs[..., self.part_a]  # (B, P, J)
        pb = probs[..., self.part_b]
        if union:
            s = torch.where(self.pair, pa + pb, pa)
        else:
            s = torch.where(self.pair, 4.0 * pa * pb, pa)
            s = torch.where(s >= self.prob_threshold, s, torch.zeros_like(s))
        z2 = points[..., 2].pow(2) * valid  # Shotton: world-area weighting
        return (s * z2.unsqueeze(-1)).transpose(1, 2).contiguous()

    def _modes(self, points: Tensor, weights: Tensor) -> Tuple[Tensor, Tensor]:
        """Best mean-shift mode per (frame, joint): (B, J, 3), density (B, J).

        Each joint's mean shift runs over its `max_votes` heaviest pixels only (the
        rest carry no or negligible weight), seeded at their weighted centroid and at
        the heaviest ones; the seed ending at the highest density wins.
        """
        B, J, P = weights.shape
        M = min(self.max_votes, P)
        w, idx = weights.topk(M, dim=-1)  # sorted, heaviest first
        pts = points.unsqueeze(1).expand(B, J, P, 3).gather(2, idx.unsqueeze(-1).expand(B, J, M, 3))
        tot = w.sum(-1, keepdim=True)  # (B, J, 1)
        centroid = (w.unsqueeze(-1) * pts).sum(2) / tot.clamp_min(1e-30)
        K = min(self.n_seeds - 1, M)
        seeds = torch.cat([centroid.unsqueeze(2), pts[:, :, :K]], 2)  # (B, J, K + 1, 3)
        modes, dens = weighted_mean_shift(pts, w, seeds, self.bandwidth, self.iters)
        k = dens.argmax(-1)  # (B, J)
        mode = modes.gather(2, k.view(B, J, 1, 1).expand(B, J, 1, 3)).squeeze(2)
        d = dens.gather(2, k.unsqueeze(-1)).squeeze(-1)
        return mode, torch.where(tot.squeeze(-1) > 0, d, torch.zeros_like(d))

    def surface_modes(self, points: Tensor, valid: Tensor, probs: Tensor) -> Tuple[Tensor, Tensor]:
        """Mean-shift modes on the visible surface before any learned offset.

        A joint whose density is 0 everywhere in a frame (its boundary not seen, or all
        pixels under the threshold) falls back to the union `p_a + p_b` of its parts.

        Returns:
            modes: (B, J, 3) metres. mass: (B, J) kernel density at the mode (0 where the
            joint's parts got no weight at all).
        """
        sm = smooth_probabilities(points, valid, probs, self.smooth, self.smooth_sources) if self.smooth > 0 else probs
        w = self.joint_weights(points, valid, sm)
        miss = w.sum(-1, keepdim=True) <= 0  # (B, J, 1)
        if bool(miss.any()):
            w = torch.where(miss, self.joint_weights(points, valid, probs, union=True), w)
        return self._modes(points, w)

    def _push(self, modes: Tensor) -> Tensor:
        """Surface modes (B, J, 3) moved by the learned offsets into the body."""
        ray = modes / modes.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        along = modes + self.z_offset.view(1, -1, 1) * ray
        if self.offset_mode == "camera":
            # End sites keep the ray offset: they are extrapolated from their parent next,
            # and a fixed camera-frame shift of a hand or toe tip depends on the pose.
            return torch.where(self.is_end.view(1, -1, 1), along, modes + self.xyz_offset.unsqueeze(0))
        return along

    def finish(self, modes: Tensor, mass: Tensor, points: Tensor, valid: Tensor) -> Tensor:
        """Surface modes -> joints: learned offsets, end-site extrapolation, fallbacks.

        A joint with no weight takes its parent's estimate (the root: the centroid of
        the foreground points, or `DEFAULT_ROOT` for an empty frame).

        Returns:
            (B, J, 3) metres.
        """
        pushed = self._push(modes)
        n = valid.sum(1, keepdim=True).clamp_min(1)
        centroid = (points * valid.unsqueeze(-1)).sum(1) / n
        centroid = torch.where(valid.any(1, keepdim=True), centroid, torch.tensor(DEFAULT_ROOT))
        ok = mass > 0
        parents = self.skeleton.parents.tolist()
        out: List[Tensor] = []
        for j, p in enumerate(parents):  # parents precede children in joint order
            est = pushed[:, j]
            if p >= 0 and bool(self.is_end[j]):
                est = out[p] + self.end_scale[j] * (est - out[p])
            fallback = centroid if p < 0 else out[p]
            out.append(torch.where(ok[:, j:j + 1], est, fallback))
        return torch.stack(out, 1)

    def _chunks(self, depth: Tensor):
        for s in range(0, depth.shape[0], self.chunk):
            d = depth[s:s + self.chunk]
            points, valid, probs, _ = self.pixel_probabilities(d)
            modes, mass = self.surface_modes(points, valid, probs)
            yield points, valid, modes, mass

    @torch.no_grad()
    def forward(self, depth: Tensor) -> Tensor:
        """Joint positions of each frame.

        Args:
            depth: (B, H, W) float32 metres, `BACKGROUND` where empty.

        Returns:
            (B, J, 3) float32 metres, camera frame.
        """
        _check_depth(depth)
        outs = [self.finish(m, w, p, v) for p, v, m, w in self._chunks(depth)]
        if not outs:
            return torch.zeros(0, len(self.skeleton.joint_names), 3)
        return torch.cat(outs)

    @torch.no_grad()
    def fit_offsets(self, depth: Tensor, joints: Tensor) -> Dict[str, Tensor]:
        """Learn the offsets and `end_scale` from training frames with known joints.

        `z_offset` is the median surface-to-joint distance along the ray, `xyz_offset`
        the per-coordinate median of `joint - mode`; the median rather than Shotton's
        mean keeps misdetected frames from pulling the offsets. The end-site factor is the least-squares `s` of
        `joint ~ parent + s (pushed mode - parent)` with the estimated parents.

        Args:
            depth: (B, H, W) training frames. joints: (B, J, 3) their true joints.

        Returns:
            {"z_offset": (J,), "xyz_offset": (J, 3), "end_scale": (J,)} (also stored in the
            buffers) and "joints": (B, J, 3) the fitted estimator's output on these frames.
        """
        _check_depth(depth)
        J = len(self.skeleton.joint_names)
        if joints.shape != (depth.shape[0], J, 3):
            raise BodyPartsError(f"joints must be ({depth.shape[0]}, {J}, 3), got {list(joints.shape)}")
        parts = list(self._chunks(depth))
        modes = torch.cat([m for _, _, m, _ in parts])
        mass = torch.cat([w for _, _, _, w in parts])
        ray = modes / modes.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        resid = joints.float() - modes  # (B, J, 3)
        along = (resid * ray).sum(-1)  # (B, J)
        z = torch.zeros(J)
        xyz = torch.zeros(J, 3)
        for j in range(J):
            ok = mass[:, j] > 0
            if bool(ok.any()):
                z[j] = along[ok, j].median()
                xyz[j] = resid[ok, j].median(0).values
        self.z_offset.copy_(z)
        self.xyz_offset.copy_(xyz)
        self.end_scale.fill_(1.0)
        est = torch.cat([self.finish(m, w, p, v) for p, v, m, w in parts])
        scale = torch.ones(J)
        pushed = self._push(modes)
        for j, p in enumerate(self.skeleton.parents.tolist()):
            if p < 0 or not bool(self.is_end[j]):
                continue
            ok = mass[:, j] > 0
            d = (pushed[ok, j] - est[ok, p]).double()
            t = (joints[ok, j].double() - est[ok, p].double())
            den = d.pow(2).sum()
            scale[j] = float((d * t).sum() / den) if float(den) > 0 else 1.0
        self.end_scale.copy_(scale)
        final = torch.cat([self.finish(m, w, p, v) for p, v, m, w in parts])
        return {"z_offset": z.clone(), "xyz_offset": xyz.clone(), "end_scale": scale.clone(), "joints": final}


def fit_body_part_estimator(depth: Tensor, labels: Tensor, joints: Tensor, camera: Camera, skeleton: Skeleton,
                            classifier: Optional[Dict[str, Any]] = None,
                            estimator: Optional[Dict[str, Any]] = None,
                            offset_frames: Optional[int] = None) -> BodyPartPoseEstimator:
    """Fit the forest, then the joint offsets, on the same rendered training frames.

    Args:
        depth: (B, H, W) float32. labels: (B, H, W) uint8. joints: (B, J, 3) true joints.
        camera, skeleton: as in `BodyPartPoseEstimator`.
        classifier: keyword arguments of `fit_part_classifier`.
        estimator: keyword arguments of `BodyPartPoseEstimator`.
        offset_frames: learn the offsets on the first this many frames only (all if None).

    Returns:
        The fitted estimator.
    """
    clf = fit_part_classifier(depth, labels, **(classifier or {}))
    est = BodyPartPoseEstimator(clf, camera, skeleton, **(estimator or {}))
    n = depth.shape[0] if offset_frames is None else min(int(offset_frames), depth.shape[0])
    est.fit_offsets(depth[:n], joints[:n])
    return est


# --------------------------------------------------------------------------- data
def synthetic_frames(n_frames: int, seed: int, camera: Optional[Camera] = None, poses: Optional[Tensor] = None,
                     sampler: Optional[BodySampler] = None, noise: Optional[nn.Module] = None,
                     frames_per_clip: int = 90, frame_step: int = 15,
                     placement: Optional[Dict[str, Any]] = None) -> Dict[str, Tensor]:
    """Rendered training/test frames with labels, without a dataset on disk.

    Poses are procedural clips (`data.procedural.ProceduralSource(seed=seed)`, every
    `frame_step`-th frame) unless `poses` is given; every frame gets its own body
    (`sampler`) and placement (`data.build.place`: feet on the floor, whole body in view).

    Args:
        n_frames: N >= 1.
        seed: seeds the poses, bodies, placements and noise.
        camera: Kinect v2 if None.
        poses: (N, 38) source poses (their root position and heading are replaced).
        sampler: body shapes; `BodySampler()` if None.
        noise: optional sensor model (`noise.KinectNoise`).
        frames_per_clip, frame_step: procedural clip length and frame spacing.
        placement: keyword arguments of `place` (distance, yaw_deg, camera_height, ...).

    Returns:
        {"depth": (N, H, W) float32, "labels": (N, H, W) uint8, "q": (N, 38),
        "bones": (N, n_bones), "joints": (N, J, 3)} float32 tensors.
    """
    from ..data.build import heights_above_floor, place
    from ..data.procedural import ProceduralSource
    from ..render.raster import DepthRenderer

    _check(n_frames=n_frames)
    cam = camera if camera is not None else Camera.kinect_v2()
    skeleton = Skeleton.default()
    body = BodyModel(skeleton)
    if poses is None:
        per_clip = max(1, -(-frames_per_clip // frame_step))
        src = ProceduralSource(-(-n_frames // per_clip), frames_per_clip, seed=seed, skeleton=skeleton)
        qs, hs = [], []
        for clip in src:
            idx = torch.arange(0, frames_per_clip, frame_step)
            qs.append(clip.q[idx])
            hs.append(heights_above_floor(clip, body)[idx])
        q_src, height = torch.cat(qs)[:n_frames], torch.cat(hs)[:n_frames]
    else:
        if poses.dim() != 2 or poses.shape != (n_frames, len(skeleton.dof_names)):
            raise BodyPartsError(f"poses must be ({n_frames}, {len(skeleton.dof_names)}), got {list(poses.shape)}")
        q_src, height = poses, torch.zeros(n_frames, dtype=torch.float64)
    g_body = torch.Generator().manual_seed(seed * 4 + 2)
    g_place = torch.Generator().manual_seed(seed * 4 + 1)
    g_noise = torch.Generator().manual_seed(seed * 4 + 3)
    bones = (sampler if sampler is not None else BodySampler()).sample(n_frames, generator=g_body)
    q = place(q_src, height, bones, body, cam, g_place, **(placement or {})).float()
    joints = skeleton.joints(q.double(), bones.double()).float()
    depth, labels = DepthRenderer(cam, body)(q, bones, noise=noise, generator=g_noise)
    return {"depth": depth, "labels": labels, "q": q, "bones": bones, "joints": joints}
