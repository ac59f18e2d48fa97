"""The project's LightningModule and LightningDataModule, for `trainer.Trainer`.

`DepthDataModule` owns the data: it builds the dataset described by the data,
camera, body and seed configs (through `cascade_torch.data.build.build`) into
a cache folder keyed by a hash of those configs (`outputs/datasets/<hash>`),
or reuses it when it is already there, or opens `data.path` when one is given;
then it serves the train / val / test splits of one protocol as `DepthDataset`s.
`CascadeModule` owns the model: it wraps the cascade's `CascadeFitter` (one
`training_stage()` = one `fit_stage()`), normalises the stage logs for the
logger, evaluates a model on a split with `metrics.pose_metrics` (batched), and
draws validation frames with the predicted and true skeletons
(`draw_pose_overlay`, OpenCV). `load_model` opens either a model file written
by the cascade's `save` or a trainer checkpoint (`last.ckpt`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from .. import BACKGROUND
from ..learners.protocol import Learner, OOBLearner, StageRegressor, supports_oob

log = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]

# Bump when the meaning of a cached dataset changes without its config changing.
_CACHE_VERSION = 1
# Keys of the data config that do not change the frames: where they go, which split is read,
# and the builder's parallelism (its output is the same for any number of workers / threads).
_NOT_HASHED = ("path", "output", "protocol", "workers", "threads", "prefetch")


# ------------------------------------------------------------------------- plain data
def _container(node: Any) -> Any:
    """A DictConfig / ListConfig / mapping as plain resolved containers."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(node, (DictConfig, ListConfig)):
            return OmegaConf.to_container(node, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    if isinstance(node, Mapping):
        return {str(k): _container(v) for k, v in node.items()}
    if isinstance(node, (list, tuple)):
        return [_container(v) for v in node]
    return node


def data_spec(data: Mapping[str, Any], camera: Optional[Mapping[str, Any]], body: Optional[Mapping[str, Any]],
              seed: int) -> Dict[str, Any]:
    """Everything that determines the frames of a built dataset, as plain JSON-able data."""
    d = {k: v for k, v in _container(data).items() if k not in _NOT_HASHED}
    src = d.get("source")
    if isinstance(src, dict) and src.get("kind") == "mocap" and src.get("root") is None:
        from ..data.sources import shared_data_dir

        d["source"] = {**src, "root": str(shared_data_dir().resolve())}
    return {"version": _CACHE_VERSION, "data": d, "camera": _container(camera), "body": _container(body),
            "seed": int(seed)}


def spec_hash(spec: Mapping[str, Any]) -> str:
    """16 hex digits of the SHA-256 of the spec's canonical JSON."""
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:16]


@contextlib.contextmanager
def _file_lock(path: Path):
    """Exclusive advisory lock (released by the kernel if the process dies)."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


class DepthDataModule:
    """Builds or reuses a dataset and serves its splits (the LightningDataModule of the project).

    Args:
        data: the `data` config (conf/data/*.yaml); `data.path` (if set) is used as is.
        camera: the `camera` config (`_target_` dict) the frames are rendered with.
        body: the `body` config (`_target_` dict) of the sampled body shapes.
        seed: the build seed.
        cache_dir: folder of built datasets, one sub-folder per config hash.
        protocol: "clip" or "random_frame" split of the dataset folder.
    """

    def __init__(self, data: Mapping[str, Any], camera: Optional[Mapping[str, Any]] = None,
                 body: Optional[Mapping[str, Any]] = None, seed: int = 0,
                 cache_dir: PathLike = "outputs/datasets", protocol: Optional[str] = None) -> None:
        self.data_cfg = _container(data)
        self.camera_cfg = _container(camera) if camera is not None else None
        self.body_cfg = _container(body) if body is not None else None
        self.seed = int(seed)
        self.cache_dir = Path(cache_dir)
        self.protocol = protocol or self.data_cfg.get("protocol") or "clip"
        self.spec = data_spec(self.data_cfg, self.camera_cfg, self.body_cfg, self.seed)
        self.hash = spec_hash(self.spec)
        given = self.data_cfg.get("path")
        self.path = Path(given) if given else self.cache_dir / self.hash
        self.built_now = False
        self.build_seconds = 0.0
        self._datasets: Dict[str, Any] = {}

    @classmethod
    def from_config(cls, cfg: Any, protocol: Optional[str] = None) -> "DepthDataModule":
        """From a composed train/evaluate config (keys data, camera, body, seed, paths.dataset_cache)."""
        return cls(cfg.data, cfg.get("camera"), cfg.get("body"), int(cfg.get("seed", 0)),
                   cfg.paths.dataset_cache, protocol)

    def prepare_data(self) -> None:
        """Build the dataset into the cache unless it is there (or `data.path` is given)."""
        from ..data.dataset import MANIFEST

        if self.data_cfg.get("path"):
            if not (self.path / MANIFEST).is_file():
                raise FileNotFoundError(f"data.path: {self.path} is not a finished dataset (no {MANIFEST})")
            return
        if (self.path / MANIFEST).is_file():
            return
        # One builder per dataset, also across the parallel jobs of a sweep.
        with _file_lock(self.cache_dir / f".{self.hash}.lock"):
            if (self.path / MANIFEST).is_file():
                return
            from omegaconf import OmegaConf

            from ..data.build import build

            cfg = OmegaConf.create({
                "data": {**self.data_cfg, "output": str(self.path)},
                "camera": self.camera_cfg, "body": self.body_cfg, "seed": self.seed,
            })
            log.info("building dataset %s into %s", self.data_cfg.get("name", ""), self.path)
            t0 = time.perf_counter()
            summary = build(cfg)
            self.build_seconds = time.perf_counter() - t0
            self.built_now = True
            log.info("dataset built: %s frames in %.1f s", summary.get("frames"), self.build_seconds)
            (self.cache_dir / f"{self.hash}.spec.json").write_text(json.dumps(self.spec, indent=1, sort_keys=True))

    def setup(self, stage: str) -> None:
        """Open the splits a stage needs: fit -> train + val, validate -> val, test -> test."""
        need = {"fit": ("train", "val"), "validate": ("val",), "val": ("val",), "test": ("test",),
                "train": ("train",)}.get(stage, (stage,))
        for split in need:
            self.dataset(split)

    def dataset(self, split: str):
        """The `DepthDataset` of `split` ("train", "val", "test"), opened once; None if empty."""
        from ..data.dataset import DepthDataset

        if split not in self._datasets:
            ds = DepthDataset(self.path, split=split, protocol=self.protocol)
            self._datasets[split] = ds if len(ds) > 0 else None
        return self._datasets[split]

    @property
    def camera(self):
        """The camera of the dataset folder (what the frames were rendered with)."""
        for ds in self._datasets.values():
            if ds is not None:
                return ds.camera
        return self.dataset("train").camera

    def describe(self) -> Dict[str, Any]:
        """Path, hash, protocol and split sizes, for metrics.json."""
        out: Dict[str, Any] = {"path": str(self.path), "hash": self.hash, "protocol": self.protocol,
                               "built_now": self.built_now, "build_seconds": self.build_seconds}
        out["frames"] = {s: (len(d) if d is not None else 0) for s, d in self._datasets.items()}
        return out


# ----------------------------------------------------------------------------- drawing
_GT_RGB = (40, 255, 40)
_PRED_RGB = (255, 40, 200)


def colorize_depth(depth: Tensor, dim: float = 0.6) -> np.ndarray:
    """A depth frame as a colour picture: foreground colour-mapped near (red) to far (blue), background black.

    Args:
        depth: (H, W) float32 metres, `BACKGROUND` where nothing was measured.
        dim: brightness of the foreground colours (so skeletons drawn on top stand out).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    import cv2

    d = depth.detach().cpu().numpy().astype(np.float32)
    fg = (d > 0) & (d < BACKGROUND * 0.5)
    out = np.zeros(d.shape + (3,), np.uint8)
    if fg.any():
        lo, hi = float(d[fg].min()), float(d[fg].max())
        norm = np.zeros_like(d)
        norm[fg] = (hi - d[fg]) / max(hi - lo, 1e-6)
        grey = (norm * 255.0).clip(0, 255).astype(np.uint8)
        cmap = getattr(cv2, "COLORMAP_TURBO", cv2.COLORMAP_JET)
        rgb = cv2.cvtColor(cv2.applyColorMap(grey, cmap), cv2.COLOR_BGR2RGB)
        out[fg] = (rgb[fg].astype(np.float32) * dim).astype(np.uint8)
    return out


def _project(joints: Tensor, camera: Any) -> np.ndarray:
    """(J, 2) pixel coordinates (NaN behind the camera)."""
    uv, z = camera.project(joints.detach().float().reshape(1, -1, 3))
    uv = uv[0].double().numpy()
    uv[~(z[0].numpy() > 0)] = np.nan
    return uv


def draw_pose_overlay(depth: Tensor, gt_joints: Optional[Tensor], pred_joints: Optional[Tensor],
                      parents: Sequence[int], camera: Any, size: Optional[int] = 256,
                      caption: Optional[str] = None) -> np.ndarray:
    """Draw the true (green) and predicted (magenta) skeletons over a colour-mapped depth frame.

    Args:
        depth: (H, W) float32 metres.
        gt_joints, pred_joints: (J, 3) camera-frame metres, or None to skip one.
        parents: (J,) parent index per joint (-1 for the root).
        camera: a `Camera` (its `project` maps (..., 3) points to pixels).
        size: crop a square around the person and both skeletons and resize it to
            `size` x `size` pixels; None keeps the whole frame.
        caption: text written in the top-left corner.

    Returns:
        (size, size, 3) (or (H, W, 3)) uint8 RGB.
    """
    import cv2

    img = colorize_depth(depth)
    H, W = img.shape[:2]
    sets = [(_project(j, camera), c) for j, c in ((gt_joints, _GT_RGB), (pred_joints, _PRED_RGB)) if j is not None]
    scale, x0, y0 = 1.0, 0.0, 0.0
    if size is not None:
        ys, xs = np.nonzero(img.any(-1))
        pts = np.concatenate([uv[np.isfinite(uv).all(1)] for uv, _ in sets] + [np.stack([xs, ys], 1)], 0) \
            if sets else np.stack([xs, ys], 1)
        pts = pts[(pts[:, 0] > -W) & (pts[:, 0] < 2 * W) & (pts[:, 1] > -H) & (pts[:, 1] < 2 * H)]
        if len(pts):
            lo, hi = pts.min(0), pts.max(0)
            c, half = (lo + hi) / 2.0, max(hi - lo) / 2.0 * 1.1 + 4.0
        else:
            c, half = np.array([W / 2.0, H / 2.0]), max(W, H) / 2.0
        x0, y0 = c[0] - half, c[1] - half
        scale = size / (2.0 * half)
        M = np.array([[scale, 0.0, -x0 * scale], [0.0, scale, -y0 * scale]])
        img = cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_NEAREST, borderValue=(0, 0, 0))
    thick = 2 if size is None or size >= 200 else 1
    par = [int(p) for p in parents]
    for uv, colour in sets:
        xy = (uv - np.array([x0, y0])) * scale
        ok = np.isfinite(xy).all(1) & (np.abs(np.nan_to_num(xy)) < 1e5).all(1)
        p2 = [(int(round(u)), int(round(v))) if k else (0, 0) for (u, v), k in zip(np.nan_to_num(xy), ok)]
        for j, p in enumerate(par):
            if p >= 0 and ok[j] and ok[p]:
                cv2.line(img, p2[p], p2[j], colour, thick, cv2.LINE_AA)
        for j in range(len(par)):
            if ok[j]:
                cv2.circle(img, p2[j], thick + 1, colour, -1, cv2.LINE_AA)
    if caption:
        cv2.putText(img, caption, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def tile_images(images: Sequence[np.ndarray], cols: int = 2) -> np.ndarray:
    """Tile equal-size (H, W, 3) pictures into a grid (rows of `cols`), white gaps between them."""
    if not images:
        raise ValueError("tile_images needs at least one image")
    h, w, _ = images[0].shape
    cols = max(1, min(cols, len(images)))
    rows = -(-len(images) // cols)
    gap = 4
    out = np.full((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[r * (h + gap):r * (h + gap) + h, c * (w + gap):c * (w + gap) + w] = im
    return out


# ------------------------------------------------------------------------------ models
def _is_trainer_checkpoint(path: Path) -> bool:
    from .trainer import CHECKPOINT_FORMAT

    # torch.save writes a zip archive; the cascade's model files are not trainer checkpoints.
    if path.suffix != ".ckpt":
        return False
    try:
        from .trainer import load_checkpoint

        return load_checkpoint(path).get("format") == CHECKPOINT_FORMAT
    except ValueError:
        return False


def load_model(path: PathLike):
    """A `CascadedPoseRegressor` from a model file (the cascade's `save`) or a trainer `last.ckpt`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a model of this skeleton, or unreadable.
    """
    from ..model.cascade import CascadedPoseRegressor

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(p)!r} does not exist")
    if _is_trainer_checkpoint(p):
        from ..config.validate import skeleton_signature
        from .trainer import load_checkpoint

        ckpt = load_checkpoint(p)
        if ckpt.get("skeleton") != skeleton_signature():
            raise ValueError(f"checkpoint {str(p)!r} was written for another skeleton")
        return CascadeModule.model_from_state(ckpt["module"])
    return CascadedPoseRegressor.load(p)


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


# ------------------------------------------------------------------------------ module
class CascadeModule:
    """The cascade as a stage-wise LightningModule: builds the fitter, fits one stage per call.

    Args:
        cascade: a `CascadeConfig` (or its kwargs) for `CascadeFitter`.
        learner: the weak learner (`ForestLearner`), anything with `fit(X, Y)`.
        eval_batch_size: frames per forward pass when evaluating.
        thresholds_cm: thresholds D of the accuracy curve.
        model: an already fitted `CascadedPoseRegressor` (evaluation only).
    """

    def __init__(self, cascade: Any = None, learner: Any = None, eval_batch_size: int = 256,
                 thresholds_cm: Optional[Sequence[float]] = None, model: Any = None) -> None:
        from ..skeleton.definition import Skeleton

        if isinstance(cascade, Mapping):
            from ..model.cascade import CascadeConfig

            cascade = CascadeConfig(**{k: v for k, v in cascade.items() if k != "_target_"})
        self.cfg = cascade
        self.learner = learner
        self.eval_batch_size = int(eval_batch_size)
        self.thresholds_cm = list(thresholds_cm) if thresholds_cm is not None else thresholds_from(None)
        self.skeleton = Skeleton.default()
        self.fitter = None
        self._model = model
        self._progress: Optional[Callable[[str, int, int], None]] = None

    # ------------------------------------------------------------- construction
    def setup(self, datamodule: Any, stage: str) -> None:
        """For "fit": build the `CascadeFitter` on the datamodule's train and val splits."""
        if stage != "fit" or self.fitter is not None:
            return
        from ..model.cascade import CascadeFitter

        train, val = datamodule.dataset("train"), datamodule.dataset("val")
        if train is None:
            raise ValueError("data.split.train: the training split is empty (raise data.max_frames or the fraction)")
        learner = _ReportingLearner(self.learner, self._report) if self.learner is not None else None
        self.fitter = CascadeFitter(self.cfg, learner, train, val, skeleton=self.skeleton)

    def set_progress_hook(self, hook: Callable[[str, int, int], None]) -> None:
        """Where steps inside a stage are reported (the trainer's progress bar)."""
        self._progress = hook

    def _report(self, step: str, done: int, total: int) -> None:
        if self._progress is not None:
            self._progress(step, done, total)

    @property
    def model(self):
        if self.fitter is not None:
            return self.fitter.model
        return self._model

    # ----------------------------------------------------------------- stages
    @property
    def n_stages(self) -> int:
        return int(self.fitter.n_stages)

    @property
    def stages_done(self) -> int:
        return int(self.fitter.stage_index)

    @property
    def done(self) -> bool:
        return bool(self.fitter.done)

    def next_stage_info(self) -> Dict[str, Any]:
        h = self.stages_done
        return {"stage": h, "group": self.fitter.groups[h] if h < self.n_stages else None}

    def training_stage(self) -> Dict[str, Any]:
        """Fit the next stage; returns its logs in the trainer's vocabulary."""
        self._report("targets + features", 0, 3)
        logs = normalise_stage_logs(self.fitter.fit_stage())
        return logs

    def skip_group(self, group: str) -> int:
        """Drop the remaining stages of `group` from the plan (early stopping); returns how many.

        The plan (the fitter's `groups`) is part of `state_dict`, so a resumed
        run skips the same stages.
        """
        h = self.stages_done
        groups = list(self.fitter.groups)
        keep = groups[:h] + [g for g in groups[h:] if g != group]
        self.fitter.groups = keep
        return len(groups) - len(keep)

    # ------------------------------------------------------------------- state
    def state_dict(self) -> Dict[str, Any]:
        return {"fitter": self.fitter.state_dict(), "groups": list(self.fitter.groups)}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.fitter.groups = [str(g) for g in state["groups"]]
        self.fitter.load_state_dict(state["fitter"])

    @staticmethod
    def model_from_state(state: Dict[str, Any]):
        """The model held in a fitter state (as saved in `last.ckpt`), without any data."""
        from ..model.cascade import CascadedPoseRegressor
        from ..skeleton.definition import Skeleton

        sd = state.get("fitter", state)
        return CascadedPoseRegressor.from_parts(json.loads(sd["model_header"]), sd["model_tensors"],
                                                Skeleton.default())

    def save_model(self, path: PathLike) -> None:
        """The model alone, in the cascade's safe format, written atomically."""
        self.model.save(path)

    @staticmethod
    def skeleton_signature() -> Dict[str, Any]:
        from ..config.validate import skeleton_signature

        return skeleton_signature()

    def hparams(self) -> Dict[str, Any]:
        """The cascade and learner settings as a flat dict (HParams table)."""
        out: Dict[str, Any] = {}
        cfg = self.cfg
        if cfg is not None:
            items = cfg.items() if isinstance(cfg, Mapping) else vars(cfg).items()
            out.update({f"cascade.{k}": v for k, v in items if not k.startswith("_")})
        if self.learner is not None:
            out.update({f"learner.{k}": v for k, v in vars(self.learner).items() if not k.startswith("_")})
        return {k: v for k, v in out.items() if isinstance(v, (int, float, str, bool)) or v is None}

    # -------------------------------------------------------------- evaluation
    def evaluate(self, dataset: Any) -> Dict[str, Any]:
        return evaluate_model(self.model, dataset, self.skeleton, self.eval_batch_size, self.thresholds_cm)

    def overlay_images(self, dataset: Any, n: int) -> Optional[np.ndarray]:
        return overlay_grid(self.model, dataset, n, self.skeleton)


class _ReportingLearner:
    """The learner, reporting to the progress bar when a stage's forest fit starts and ends.

    It forwards `fit(X, Y, seed)`; wrapping an `OOBLearner` gives a `_ReportingOOBLearner`,
    which forwards `fit_oob` too, so the wrapper implements exactly the protocols of the
    learner it wraps. Results are the wrapped learner's own.
    """

    def __new__(cls, learner: Learner, report: Callable[[str, int, int], None]) -> "_ReportingLearner":
        if cls is _ReportingLearner and supports_oob(learner):
            cls = _ReportingOOBLearner
        return super().__new__(cls)

    def __init__(self, learner: Learner, report: Callable[[str, int, int], None]) -> None:
        self.learner = learner
        self.report = report

    def _reported(self, fit: Callable[[], Any], X: Tensor, Y: Tensor) -> Any:
        self.report(f"fit {type(self.learner).__name__} on {X.shape[0]}x{X.shape[1]} -> {Y.shape[1]}", 1, 3)
        out = fit()
        self.report("line search + validation", 2, 3)
        return out

    def fit(self, X: Tensor, Y: Tensor, seed: int = 0) -> StageRegressor:
        return self._reported(lambda: self.learner.fit(X, Y, seed=seed), X, Y)


class _ReportingOOBLearner(_ReportingLearner):
    """`_ReportingLearner` of an `OOBLearner`."""

    learner: OOBLearner

    def fit_oob(self, X: Tensor, Y: Tensor, seed: int = 0) -> Tuple[StageRegressor, Tensor]:
        return self._reported(lambda: self.learner.fit_oob(X, Y, seed=seed), X, Y)


def normalise_stage_logs(logs: Mapping[str, Any]) -> Dict[str, Any]:
    """The fitter's stage logs in the trainer's vocabulary (see `trainer.Trainer._scalars`).

    Output keys: stage, group, beta, loss_before, loss_after (mean Eq. 2 loss,
    m^2), train_error_cm / val_error_cm (mean joint error), train_group_error_cm
    / val_group_error_cm (error of the stage's own group), train_error_cm_by_group
    / val_error_cm_by_group (group -> cm), line_search_evals, time_<phase>_s.
    """
    out: Dict[str, Any] = {}
    group = logs.get("group")
    for k in ("stage", "group", "beta", "loss_before", "loss_after", "line_search_evals"):
        if k in logs:
            out[k] = logs[k]
    for split in ("train", "val"):
        m = logs.get(split)
        if not isinstance(m, Mapping):
            continue
        out[f"{split}_error_cm"] = m.get("mean_joint_error_cm")
        by_group = m.get("group_error_cm") or {}
        if group in by_group:
            out[f"{split}_group_error_cm"] = by_group[group]
        out[f"{split}_error_cm_by_group"] = dict(by_group)
    for phase, sec in (logs.get("seconds") or {}).items():
        out[f"time_{phase}_s"] = sec
    for k, v in logs.items():
        if k not in out and k not in ("train", "val", "seconds") and isinstance(v, (int, float, str)):
            out[k] = v
    return out
