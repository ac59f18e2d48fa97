"""Dataset builder: poses from a source -> placed, shaped, rendered depth frames on disk.

`python -m cascade_torch.data.build +data=NAME [overrides]` (Hydra; configs in
`conf/data/`, entry config `conf/build.yaml`). For every clip of the source
(mocap folders or the procedural motion), in a seeded random order:

1. near-duplicate poses are dropped: a frame is kept only if some joint moved
   at least `data.min_joint_motion` (default 5 cm, as Shotton et al.) since the
   last kept frame, measured on the root-relative pose with the heading removed
   (placement randomises position and heading anyway);
2. the height of the feet above the clip's floor is kept (jumps stay jumps):
   the floor is the clip's own (procedural) or the `data.floor_quantile`
   quantile of the lowest foot point over the clip (mocap);
3. each kept pose is rendered `data.views_per_pose` times (`data.mirror` of
   those frames show the pose's left-right mirror image), each view with its
   own body shape (`body` config, `BodySampler`) and placement (`place`):
   heading uniform in `placement.yaw_deg` (or the full circle), the camera
   `placement.camera_height` above a level floor (camera frame = world frame,
   so the floor is the plane y = camera height, +y down), the root at a depth
   uniform in `placement.distance` and a lateral offset uniform within the
   range that keeps the whole body (exact surface bounds) inside the image
   with a `placement.margin_px` border. A level Kinect v2 (60 deg vertical
   field of view) cannot see a standing adult whole at 1.5 m, so where a body
   does not fit at the near end of the distance range the range starts at the
   nearest depth where it fits;
4. frames are rendered in batches of `data.batch_size` (optionally with Kinect
   v2 noise, `data.noise`; in a room, `data.scene`; with a share `data.truncate`
   of the frames cut by an image border, `render.truncate`) and streamed to a
   `DatasetWriter`, which publishes the folder atomically (an interrupted build
   leaves nothing);
5. with `data.calibration` (the default) every frame's body also gets a T-pose
   calibration frame (`calibration_poses`: the frame's floor and depth, facing
   the camera), rendered with the same sensor model from its own noise stream
   (whole, never cut by `data.truncate`) and stored beside the frames (`tpose_*`
   files, `body.npy`): the frames themselves keep their bytes with or without it.

Clips are read and retargeted one ahead in a loader thread (`data.prefetch`);
rendering runs in this process with `data.threads` torch threads, or in
`data.workers` spawned processes. The last stdout line is a JSON summary
`{"frames", "clips", "bytes_per_frame", "frames_per_second", "path", ...}`
(`frames_per_second` counts from the start of `build`, mocap reading
included); the progress bar goes to stderr. The same seed and config
(`batch_size` included; `workers`, `prefetch` do not matter) give
byte-identical data files: only `manifest.json` and `config.yaml` hold paths
and times.
"""

from __future__ import annotations

import json
import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Tuple

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor

from ..camera.pinhole import Camera
from ..skeleton.body import BodyModel, BodySampler
from ..skeleton.definition import Skeleton, mirror_pose
from .clips import Clip, ClipSource
from .dataset import DatasetWriter, encode_frames
from .procedural import body_bounds
from .sources import make_source

__all__ = ["BuildClipError", "BuildConfigError", "build", "calibration_poses", "heights_above_floor", "place",
           "select_frames", "main"]

from ..config import CONF_DIR as _CONF_DIR
from ..config.constraints import DATA, TRAIN, check, check_value, split_fractions
from ..config.defaults import data_defaults


class BuildClipError(ValueError):
    """A clip of the source cannot be read or gives non-finite poses, and `data.on_error` is stop."""


class BuildConfigError(ValueError):
    """A build setting is wrong; the message starts with the dotted config key."""


# ------------------------------------------------------------------ steps


def select_frames(joints: Tensor, min_motion: float) -> np.ndarray:
    """Greedy near-duplicate removal along a clip.

    Frame 0 is kept; frame t is kept when some joint is at least `min_motion`
    metres away from where it was in the last kept frame.

    Args:
        joints: (T, J, 3) root-relative joint positions, metres.
        min_motion: metres; 0 keeps every frame.

    Returns:
        (K,) int64 indices of the kept frames, increasing.
    """
    P = joints.detach().cpu().numpy().astype(np.float64)
    T = P.shape[0]
    if T == 0:
        return np.zeros(0, dtype=np.int64)
    if min_motion <= 0:
        return np.arange(T, dtype=np.int64)
    kept = [0]
    last = P[0]
    thr2 = float(min_motion) ** 2
    for t in range(1, T):
        if float(((P[t] - last) ** 2).sum(-1).max()) >= thr2:
            kept.append(t)
            last = P[t]
    return np.asarray(kept, dtype=np.int64)


def heights_above_floor(clip: Clip, body: BodyModel, floor_quantile: float = 0.9,
                        max_height: float = 1.5) -> Tensor:
    """Height of the lowest foot point above the clip's floor, per frame.

    Args:
        clip: the clip (its `bones`, or the default bones, shape the feet).
        body: surface model.
        floor_quantile: where `clip.floor_y` is None, the floor is this quantile
            of the lowest foot point's y over the clip (+y down: a high quantile
            is a low position, the frames standing on the floor).
        max_height: cap, metres.

    Returns:
        (T,) float64 metres >= 0.
    """
    bones = clip.bones if clip.bones is not None else body.skeleton.default_bones()
    foot = body_bounds(body, clip.q.to(torch.float64), bones.to(torch.float64))[2]
    floor = clip.floor_y if clip.floor_y is not None else float(torch.quantile(foot, floor_quantile))
    return (floor - foot).clamp(0.0, max_height)


def mirrored_frames(n: int, fraction: Optional[float]) -> Tensor:
    """Which of a clip's `n` frames (pose-major, view-minor) show their pose's mirror image.

    Frame k is mirrored when floor((k + 1) f) - floor(k f) = 1: an exact share `f` spread
    evenly along the clip, with no random draw (the other streams stay as they were). With
    f = 0.5 and two views per pose, every pose is seen once as performed and once mirrored.

    Args:
        n: frames of the clip. fraction: f in [0, 1], or None (no mirroring).

    Returns:
        (n,) bool.
    """
    if not fraction:
        return torch.zeros(n, dtype=torch.bool)
    k = torch.arange(n + 1, dtype=torch.float64)
    return torch.diff(torch.floor(k * float(fraction))) > 0


def _uniform(g: torch.Generator, n: int, lo: Tensor | float, hi: Tensor | float) -> Tensor:
    u = torch.rand(n, generator=g, dtype=torch.float64)
    return lo + (hi - lo) * u


def place(q: Tensor, height: Tensor, bones: Tensor, body: BodyModel, camera: Camera, generator: torch.Generator,
          distance: Optional[Tuple[float, float]] = None, yaw_deg: Optional[Tuple[float, float]] = None,
          camera_height: Optional[Tuple[float, float]] = None, lateral: Optional[float] = None,
          margin_px: Optional[float] = None) -> Tensor:
    """Put bodies in front of the camera, feet on a level floor, whole body in view.

    The source's root position and heading are replaced; its pitch and roll and
    all joint angles are kept.

    Args:
        q: (B, 38) source poses (root translation and heading ignored).
        height: (B,) metres of the lowest foot point above the floor.
        bones: (B, n_bones) body shapes.
        body: surface model (exact bounds).
        camera: the camera (image size, intrinsics, depth range).
        generator: randomness (heading, camera height, depth, lateral offset, in that order).
        distance: (min, max) depth of the root, metres.
        yaw_deg: (min, max) heading about the vertical, degrees (0 faces the camera).
        camera_height: (min, max) height of the camera above the floor, metres.
        lateral: fraction of the admissible lateral range used, in [0, 1].
        margin_px: pixels kept free at the image border.

        Each placement setting left None is `data.placement`'s default (conf/data_common/default.yaml).
        The ranges may also hold (B,) tensors, one bound per pose.

    Returns:
        (B, 38) float64 placed poses.
    """
    if None in (distance, yaw_deg, camera_height, lateral, margin_px):
        pl = data_defaults()["placement"]
        distance = tuple(pl["distance"]) if distance is None else distance
        yaw_deg = tuple(pl["yaw_deg"]) if yaw_deg is None else yaw_deg
        camera_height = tuple(pl["camera_height"]) if camera_height is None else camera_height
        lateral = float(pl["lateral"]) if lateral is None else lateral
        margin_px = float(pl["margin_px"]) if margin_px is None else margin_px
    B = q.shape[0]
    out = q.to(torch.float64).clone()
    out[:, 0:3] = 0.0
    out[:, 4] = torch.deg2rad(_uniform(generator, B, yaw_deg[0], yaw_deg[1]))
    hcam = _uniform(generator, B, camera_height[0], camera_height[1])
    lo, hi, foot = body_bounds(body, out, bones.to(torch.float64))
    ty = hcam - foot - height.to(torch.float64)
    top, bottom = ty + lo[:, 1], ty + hi[:, 1]
    W, H = camera.width, camera.height
    tl, tr = (camera.cx - margin_px) / camera.fx, (W - 1 - margin_px - camera.cx) / camera.fx
    tt, tb = (camera.cy - margin_px) / camera.fy, (H - 1 - margin_px - camera.cy) / camera.fy
    # Smallest depth of the body's nearest point at which the whole box fits the view.
    z_near = torch.stack([-top / tt, bottom / tb, (hi[:, 0] - lo[:, 0]) / (tl + tr),
                          torch.full_like(top, camera.near + 0.05)], 1).amax(1)
    # zeros + bound: a scalar or a per-frame (B,) bound (`calibration_poses`), the same values
    d_lo = torch.maximum(torch.zeros_like(top) + distance[0], z_near - lo[:, 2])
    d_hi = torch.maximum(torch.zeros_like(top) + distance[1], d_lo)
    d_hi = torch.minimum(d_hi, torch.maximum(camera.far - 0.05 - hi[:, 2], d_lo))
    tz = _uniform(generator, B, d_lo, d_hi)
    zn = tz + lo[:, 2]
    x_lo, x_hi = -tl * zn - lo[:, 0], tr * zn - hi[:, 0]
    centre, half = (x_lo + x_hi) / 2, (x_hi - x_lo).clamp(min=0.0) / 2 * lateral
    tx = centre + half * (2 * torch.rand(B, generator=generator, dtype=torch.float64) - 1)
    out[:, 0], out[:, 1], out[:, 2] = tx, ty, tz
    return out


def floor_heights(q: Tensor, height: Tensor, bones: Tensor, body: BodyModel) -> Tensor:
    """The floor plane's y (camera frame, +y down) under poses placed by `place`.

    `place` sets the root's y so that the lowest foot point lies `height` above the floor,
    the plane `y = camera height`; this inverts it.

    Args:
        q: (B, 38) placed poses. height: (B,) metres of the lowest foot point above the floor.
        bones: (B, n_bones).

    Returns:
        (B,) float64 metres.
    """
    rel = q.to(torch.float64).clone()
    rel[:, 0:3] = 0.0
    foot = body_bounds(body, rel, bones.to(torch.float64))[2]
    return q[:, 1].to(torch.float64) + foot + height.to(torch.float64)


# T-pose calibration frames face the camera within this heading, as a user asked to stand in a
# T-pose does (and as the calibration's body-part forest is trained, `baselines.calibrate.tpose_frames`).
CALIBRATION_MAX_YAW_DEG = 15.0
CALIBRATION_JITTER_DEG = 3.0


def calibration_poses(q: Tensor, height: Tensor, bones: Tensor, body: BodyModel, camera: Camera,
                      generator: torch.Generator, margin_px: float) -> Tensor:
    """The T-pose calibration frame of each placed frame's body (the paper's §3 calibration).

    The body stands on the frame's floor (the same camera height), at the frame's root
    depth (pushed back where the arm span would leave the view), facing the camera with
    the frame's heading clamped to +-`CALIBRATION_MAX_YAW_DEG`, centred sideways in the
    admissible range, in a T-pose with +-`CALIBRATION_JITTER_DEG` joint-angle jitter.

    Args:
        q: (B, 38) placed poses. height: (B,) metres of their lowest foot point above the floor.
        bones: (B, n_bones) their bodies. body, camera: as in `place`.
        generator: the jitter's randomness (`place` itself draws nothing random here).
        margin_px: pixels kept free at the image border.

    Returns:
        (B, 38) float64 placed T-poses.
    """
    from ..skeleton.definition import tpose_poses

    B = q.shape[0]
    t = tpose_poses(B, generator, CALIBRATION_JITTER_DEG, body.skeleton)
    floor = floor_heights(q, height, bones, body)
    yaw = torch.rad2deg(torch.atan2(torch.sin(q[:, 4].double()), torch.cos(q[:, 4].double())))
    yaw = yaw.clamp(-CALIBRATION_MAX_YAW_DEG, CALIBRATION_MAX_YAW_DEG)
    z = q[:, 2].double()
    # degenerate ranges: every value is the frame's own; the generator draws are discarded
    fixed = torch.Generator().manual_seed(0)
    return place(t, torch.zeros(B, dtype=torch.float64), bones, body, camera, fixed, distance=(z, z),
                 yaw_deg=(yaw, yaw), camera_height=(floor, floor), lateral=0.0, margin_px=margin_px)


# ------------------------------------------------------------------ config


def _error(key: str, message: str) -> BuildConfigError:
    return BuildConfigError(f"{key}: {message}")


def _settings(cfg: DictConfig) -> Dict[str, Any]:
    """The checked build settings (`config.constraints.DATA`); a key the data config lacks
    takes its value from conf/data_common/default.yaml (through the default data option),
    which lists every key read here."""
    if "data" not in cfg or cfg.data is None:
        names = sorted(p.stem for p in (Path(_CONF_DIR) / "data").glob("*.yaml"))
        raise BuildConfigError(f"data: no data config; run with +data=NAME, NAME one of {names}")
    d = OmegaConf.to_container(cfg.data, resolve=True)
    if not isinstance(d, dict):
        raise BuildConfigError(f"data: expected a mapping, got {d!r}")
    seed = cfg.get("seed", 0)
    check_value("seed", seed, TRAIN["seed"], _error)
    check_value("data.output", d.get("output"), DATA["output"], _error)
    base = data_defaults()
    pl = {**base["placement"], **(d.get("placement") or {})}
    d = {**base, **d, "placement": pl, "split": d.get("split") or {}, "source": d.get("source")}
    check(DATA, d, "data", _error)
    s: Dict[str, Any] = {"seed": seed, "output": Path(str(d["output"])).expanduser()}
    s["max_frames"] = d["max_frames"]
    s["min_joint_motion"] = float(d["min_joint_motion"])
    s["views_per_pose"], s["batch_size"] = d["views_per_pose"], d["batch_size"]
    s["floor_quantile"] = float(d["floor_quantile"])
    s["fractions"] = split_fractions(d["split"], "data.split", _error)
    s["placement"] = {
        "distance": tuple(float(x) for x in pl["distance"]),
        "camera_height": tuple(float(x) for x in pl["camera_height"]),
        "yaw_deg": (-180.0, 180.0) if pl["full_circle"] else tuple(float(x) for x in pl["yaw_deg"]),
        "lateral": float(pl["lateral"]),
        "margin_px": float(pl["margin_px"]),
    }
    s["source"] = d["source"]
    s["noise"] = d.get("noise")
    s["scene"] = d.get("scene")
    s["calibration"] = bool(d["calibration"])
    s["truncate"] = d.get("truncate")
    s["mirror"] = d.get("mirror")
    s["threads"], s["workers"], s["prefetch"] = d["threads"], d["workers"], d["prefetch"]
    s["on_error"] = d["on_error"]  # what to do with a clip that cannot be read: stop or skip
    return s


def _instantiate(node: Any, what: str, default: Any) -> Any:
    if node is None:
        return default
    from hydra.utils import instantiate

    try:
        if isinstance(node, (DictConfig, dict)) and "_target_" in node:
            return instantiate(node)
    except Exception as exc:  # report which config node failed, keep the cause
        raise BuildConfigError(f"{what}: {exc}") from exc
    raise BuildConfigError(f"{what}: expected a config with _target_, got {node!r}")


def _config_yaml(cfg: DictConfig) -> str:
    """The config as YAML, resolved where it resolves (outside a Hydra run `${hydra:...}` does not)."""
    try:
        return OmegaConf.to_yaml(cfg, resolve=True)
    except Exception:
        out: Dict[str, Any] = {}
        for key in cfg:
            try:
                out[str(key)] = OmegaConf.to_container(cfg[key], resolve=True) if OmegaConf.is_config(cfg[key]) \
                    else cfg[key]
            except Exception:
                out[str(key)] = OmegaConf.to_container(cfg, resolve=False)[key]
        return OmegaConf.to_yaml(OmegaConf.create(out))


def _noise_model(node: Any) -> Optional[torch.nn.Module]:
    if node is None or node is False:
        return None
    if isinstance(node, dict) and not node.get("enabled", True):
        return None
    kwargs = {k: v for k, v in dict(node).items() if k not in ("enabled", "_target_")}
    try:
        if "_target_" in node:
            from hydra.utils import instantiate

            return instantiate({"_target_": node["_target_"], **kwargs})
        from ..render.noise import KinectNoise

        return KinectNoise(**kwargs)
    except Exception as exc:
        raise BuildConfigError(f"data.noise: {exc}") from exc


# ------------------------------------------------------------------ build


class _Queue:
    """Poses waiting to be rendered (one entry per view)."""

    def __init__(self) -> None:
        self.parts: List[Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]] = []
        self.n = 0

    def push(self, q: Tensor, h: Tensor, clip: Tensor, frame: Tensor, view: Tensor) -> None:
        self.parts.append((q, h, clip, frame, view))
        self.n += q.shape[0]

    def pop(self, n: int) -> Tuple[Tensor, ...]:
        cols = [torch.cat([p[i] for p in self.parts]) for i in range(5)]
        head = tuple(c[:n] for c in cols)
        rest = tuple(c[n:] for c in cols)
        self.parts = [rest] if rest[0].shape[0] else []
        self.n = rest[0].shape[0]
        return head


def build(cfg: DictConfig, client: Optional[Any] = None) -> Dict[str, Any]:
    """Build the dataset described by `cfg` (keys `data`, `camera`, `body`, `seed`).

    Args:
        cfg: the build config.
        client: a Dask `distributed.Client`: its workers render the batches (each worker
            process keeps one renderer, `_dask_render`) instead of this process or
            `data.workers` processes; the files are byte-identical.

    Returns:
        The summary printed by the CLI (frames, clips, bytes_per_frame,
        frames_per_second, path, ...).

    Raises:
        BuildConfigError: a bad setting. FileNotFoundError / ValueError: a
        missing or empty mocap folder. ValueError: the source gave no frame.
    """
    t0 = time.perf_counter()
    s = _settings(cfg)
    threads = s["threads"]
    old_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _build(cfg, s, t0, client)
    finally:
        torch.set_num_threads(old_threads)


class _RenderWorker:
    """Renders and encodes batches; lives in the builder process or in each pool worker."""

    def __init__(self, camera: Mapping[str, float], noise_cfg: Any, threads: Optional[int],
                 scene: Optional[str] = None, truncate: Optional[float] = None) -> None:
        from ..render.raster import DepthRenderer

        if threads:
            torch.set_num_threads(threads)
        self.camera = Camera.from_dict(dict(camera))
        self.skeleton = Skeleton.default()
        self.renderer = DepthRenderer(self.camera, BodyModel(self.skeleton))
        self.noise = _noise_model(noise_cfg)
        self.scene = scene
        self.truncate = truncate

    def __call__(self, q: Tensor, bones: Tensor, noise_seed: int, floor_y: Optional[Tensor] = None,
                 q_tpose: Optional[Tensor] = None) -> Tuple[Dict[str, Any], int, Optional[Dict[str, Any]]]:
        # A generator per batch: the noise does not depend on which process renders what.
        g = torch.Generator().manual_seed(noise_seed)
        depth, labels = self.renderer(q, bones, noise=self.noise, generator=g)
        enc_tpose = None
        if q_tpose is not None:
            # its own noise stream, so that the frames keep their bytes with or without it;
            # the person alone (no room): what a foreground cut of the calibration frame gives
            g_t = torch.Generator().manual_seed(noise_seed + 900_000_011)
            enc_tpose = encode_frames(*self.renderer(q_tpose, bones, noise=self.noise, generator=g_t))
        if self.scene == "room" and floor_y is not None:
            from ..render.scene import add_room, room_depth

            g_room = torch.Generator().manual_seed(noise_seed + 500_000_003)  # its own stream
            depth, labels = add_room(depth, labels, room_depth(self.camera, q[:, 0:3], floor_y, g_room))
        if self.truncate:
            # last: the image border cuts the room and the sensor noise alike
            from ..render.truncate import truncate_views

            g_cut = torch.Generator().manual_seed(noise_seed + 700_000_001)  # its own stream
            names = self.skeleton.joint_names
            joints = self.skeleton.joints(q.to(torch.float64), bones.to(torch.float64))
            depth, labels = truncate_views(depth, labels, joints, self.camera, float(self.truncate), g_cut,
                                           names.index("upperback"), [names.index("ltibia"), names.index("rtibia")])
        enc = encode_frames(depth, labels)
        y0, x0, h, w = (enc["bbox"][:, i] for i in range(4))
        H, W = depth.shape[1:]
        edge = (h > 0) & ((y0 == 0) | (x0 == 0) | (y0 + h == H) | (x0 + w == W))
        return enc, int(edge.sum()), enc_tpose


_WORKER: Optional[_RenderWorker] = None


def _pool_init(camera: Mapping[str, float], noise_cfg: Any, threads: Optional[int],
               scene: Optional[str] = None, truncate: Optional[float] = None) -> None:
    global _WORKER
    _WORKER = _RenderWorker(camera, noise_cfg, threads, scene, truncate)


def _pool_task(args: Tuple[Any, ...]) -> Tuple[Dict[str, Any], int, Optional[Dict[str, Any]]]:
    if _WORKER is None:
        raise RuntimeError("render worker used before its initialiser ran")
    return _WORKER(*args)


_DASK_WORKERS: Dict[str, _RenderWorker] = {}


def _dask_render(init: Tuple[Any, ...], task: Tuple[Any, ...]) -> Tuple[Dict[str, Any], int, Optional[Dict[str, Any]]]:
    """One render batch on a Dask worker; the worker process builds its renderer once per `init`."""
    key = json.dumps(init, sort_keys=True, default=str)
    worker = _DASK_WORKERS.get(key)
    if worker is None:
        worker = _DASK_WORKERS[key] = _RenderWorker(*init)
    return worker(*task)


class _DaskResult:
    """A Dask future with the `get()` of `multiprocessing`'s AsyncResult."""

    def __init__(self, future: Any) -> None:
        self.future = future

    def get(self) -> Any:
        return self.future.result()


def _build(cfg: DictConfig, s: Dict[str, Any], t0: float, client: Optional[Any] = None) -> Dict[str, Any]:
    seed = s["seed"]
    camera = _instantiate(cfg.get("camera"), "camera", None)
    if camera is None:
        camera = Camera.kinect_v2()
    if not isinstance(camera, Camera):
        raise BuildConfigError(f"camera: expected a cascade_torch.camera.pinhole.Camera, got {type(camera).__name__}")
    sampler = _instantiate(cfg.get("body"), "body", None)
    if sampler is None:
        sampler = BodySampler()
    noise_on = _noise_model(s["noise"]) is not None  # also validates the noise config here
    skeleton = Skeleton.default()
    body = BodyModel(skeleton)
    try:
        source: ClipSource = make_source(s["source"], seed=seed, skeleton=skeleton)
    except (FileNotFoundError, ValueError) as exc:
        raise type(exc)(f"data.source: {exc}") from exc
    # Independent streams, so that e.g. switching the noise on keeps placements and bodies.
    g_place = torch.Generator().manual_seed(seed * 4 + 1)
    g_body = torch.Generator().manual_seed(seed * 4 + 2)
    g_tpose = torch.Generator().manual_seed(seed * 4 + 3)
    order = np.random.default_rng(seed).permutation(len(source))
    max_frames = s["max_frames"]
    V, BS, n_workers = s["views_per_pose"], s["batch_size"], s["workers"]
    cam_dict = camera.to_dict()

    from tqdm import tqdm

    bar = tqdm(total=max_frames, unit="frame", file=sys.stderr, mininterval=1.0, desc="build")
    clip_ids: List[str] = []
    queued = 0
    poses_total = poses_kept = 0
    stats: Dict[str, Any] = {"frames_touching_border": 0, "clips_read": 0, "clips_skipped": []}
    writer = DatasetWriter(s["output"], cam_dict, len(skeleton.dof_names), len(skeleton.joint_names),
                           len(skeleton.bone_names))
    pool = None
    local: Optional[_RenderWorker] = None
    pending: "deque[Tuple[Any, Tuple[Tensor, ...]]]" = deque()
    seconds: Dict[str, float] = {}

    @contextmanager
    def timer(name: str) -> Iterator[None]:
        # Wall seconds of the builder process per step (manifest "build.seconds_in").
        t = time.perf_counter()
        try:
            yield
        finally:
            seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t

    n_batches = 0

    def collect(block_until: int) -> None:
        while len(pending) > block_until:
            res, meta = pending.popleft()
            with timer("wait_or_render"):
                enc, edge, enc_tpose = res.get() if isinstance(res, _DaskResult) or pool is not None else res
            stats["frames_touching_border"] += edge
            with timer("write"):
                writer.add_encoded(enc, *meta[:6])
                if enc_tpose is not None:
                    writer.add_calibration(enc_tpose, meta[6])
            bar.update(int(meta[0].shape[0]))

    init = (cam_dict, s["noise"], s["threads"], s["scene"], s["truncate"])
    in_flight = max(1, sum(int(v) for v in client.nthreads().values())) if client is not None else 0
    try:
        if client is None and n_workers > 0:
            import multiprocessing as mp

            # spawn: a forked child would inherit torch's thread pools in an undefined state.
            pool = mp.get_context("spawn").Pool(n_workers, initializer=_pool_init, initargs=init)
        elif client is None:
            local = _RenderWorker(cam_dict, s["noise"], None, s["scene"], s["truncate"])
        with writer:
            queue = _Queue()

            def flush(n: int) -> None:
                nonlocal n_batches
                q_src, h, clip, frame, view = queue.pop(n)
                with timer("place"):
                    bones = sampler.sample(int(q_src.shape[0]), generator=g_body)
                    q = place(q_src, h, bones, body, camera, g_place, **s["placement"]).to(torch.float32)
                    joints = skeleton.joints(q.to(torch.float64), bones.to(torch.float64)).to(torch.float32)
                    q_tpose = (calibration_poses(q, h, bones, body, camera, g_tpose,
                                                 s["placement"]["margin_px"]).to(torch.float32)
                               if s["calibration"] else None)
                floor = floor_heights(q, h, bones, body) if s["scene"] is not None else None
                task = (q, bones, seed * 1_000_003 + n_batches, floor, q_tpose)
                n_batches += 1
                meta = (q, bones, joints, clip, frame, view, q_tpose)
                if client is not None:
                    fut = client.submit(_dask_render, init, task, pure=False)
                    pending.append((_DaskResult(fut), meta))
                    collect(2 * in_flight)
                elif pool is not None:
                    pending.append((pool.apply_async(_pool_task, (task,)), meta))
                    collect(2 * n_workers)
                elif local is not None:
                    with timer("wait_or_render"):
                        res = local(*task)
                    pending.append((res, meta))
                    collect(0)

            def prepare(k: int) -> Tuple[Clip, np.ndarray, Tensor]:
                # Pure function of k: safe to run ahead in the loader thread.
                clip = source.load(k)
                if len(clip) == 0:
                    return clip, np.zeros(0, dtype=np.int64), torch.zeros(0, dtype=torch.float64)
                bones_c = clip.bones if clip.bones is not None else skeleton.default_bones()
                rel = clip.q.to(torch.float64).clone()
                rel[:, 0:3] = 0.0
                rel[:, 4] = 0.0
                keep = select_frames(skeleton.joints(rel, bones_c.to(torch.float64)), s["min_joint_motion"])
                return clip, keep, heights_above_floor(clip, body, s["floor_quantile"])

            # Clips are read, retargeted and filtered one or two ahead in a thread (torch and
            # numpy release the GIL), which keeps a second core busy while this one renders.
            ahead: "deque[Tuple[int, Future]]" = deque()
            todo = iter(int(k) for k in order)

            def refill(n: int) -> None:
                while len(ahead) < n:
                    k = next(todo, None)
                    if k is None:
                        return
                    ahead.append((k, loader.submit(prepare, k)))

            with ThreadPoolExecutor(max_workers=1) as loader:
                try:
                    while max_frames is None or queued < max_frames:
                        if not ahead:
                            refill(1)
                            if not ahead:
                                break
                        k, fut = ahead.popleft()
                        refill(s["prefetch"])  # read ahead while this clip renders
                        try:
                            with timer("load"):
                                clip, keep, h = fut.result()
                        except ValueError as exc:  # a file that cannot be read or retargeted
                            if s["on_error"] == "stop":
                                raise BuildClipError(f"clip {source.ids[k]} cannot be used: {exc} (stopped; "
                                                     f"data.on_error=skip leaves such clips out)") from exc
                            print(f"warning: skipping clip {source.ids[k]}: {exc}", file=sys.stderr)
                            stats["clips_skipped"].append(source.ids[k])
                            continue
                        stats["clips_read"] += 1
                        poses_total += len(clip)
                        if max_frames is not None:
                            keep = keep[: -(-(max_frames - queued) // V)]
                        if keep.shape[0] == 0:
                            continue
                        poses_kept += int(keep.shape[0])
                        h = h[keep]
                        ci = len(clip_ids)
                        clip_ids.append(clip.id)
                        kt = torch.as_tensor(keep)
                        # Views of one pose are adjacent: pose-major, view-minor.
                        q_views = clip.q[kt].repeat_interleave(V, 0)
                        flip = mirrored_frames(q_views.shape[0], s["mirror"])
                        q_views[flip] = mirror_pose(q_views[flip])
                        cols = [q_views, h.repeat_interleave(V, 0),
                                torch.full((keep.shape[0] * V,), ci, dtype=torch.int32),
                                kt.to(torch.int32).repeat_interleave(V, 0),
                                torch.arange(V, dtype=torch.int32).repeat(keep.shape[0])]
                        n = keep.shape[0] * V
                        if max_frames is not None:
                            n = min(n, max_frames - queued)
                        queue.push(*(c[:n] for c in cols))
                        queued += n
                        while queue.n >= BS:
                            flush(BS)
                finally:
                    for _, fut in ahead:
                        fut.cancel()
            if queue.n:
                flush(queue.n)
            collect(0)
            bar.close()
            if writer.n_frames == 0:
                raise ValueError(f"the source gave no frames (clips read: {stats['clips_read']}); nothing to write")
            elapsed = time.perf_counter() - t0
            cfg_yaml = _config_yaml(cfg)
            manifest = writer.finish(
                clip_ids, s["fractions"], seed, config_yaml=cfg_yaml,
                manifest_extra={
                    "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                    "build": {"seconds": elapsed, "frames_per_second": writer.n_frames / elapsed,
                              "poses_total": poses_total, "poses_kept": poses_kept,
                              "views_per_pose": V, "min_joint_motion": s["min_joint_motion"],
                              "noise": noise_on, "workers": n_workers, "calibration_frames": s["calibration"],
                              "mirror": s["mirror"],
                              "dask_worker_threads": in_flight,
                          "seconds_in": {k: round(v, 3) for k, v in seconds.items()}, **stats},
                    "source": {"kind": s["source"].get("kind"), "n_clips_available": len(source)},
                })
    finally:
        if not writer.done:
            writer.abort()
        if pool is not None:
            pool.terminate()
            pool.join()
    elapsed = time.perf_counter() - t0
    return {
        "frames": int(manifest["n_frames"]), "clips": len(clip_ids),
        "bytes_per_frame": float(manifest["bytes_per_frame"]), "frames_per_second": manifest["n_frames"] / elapsed,
        "path": str(s["output"].resolve()), "seconds": elapsed, "poses_total": poses_total,
        "poses_kept": poses_kept, "frames_touching_border": stats["frames_touching_border"],
        "splits": {k: v["frames"] for k, v in manifest["splits"]["clip"].items()},
    }


def _hydra_main() -> None:
    import hydra

    @hydra.main(config_path=_CONF_DIR, config_name="build", version_base="1.3")
    def run(cfg: DictConfig) -> None:
        try:
            summary = build(cfg)
        except (BuildConfigError, BuildClipError, FileNotFoundError) as exc:
            # an expected failure: one line, exit 2 (a traceback only for a real bug)
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)
        sys.stderr.flush()
        print(json.dumps(summary), flush=True)

    run()


def main() -> None:
    """CLI entry: `python -m cascade_torch.data.build +data=NAME [overrides]`."""
    _hydra_main()


if __name__ == "__main__":
    main()
