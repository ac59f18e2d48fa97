"""Pose estimation on recorded depth files: joints per frame, overlays, video, tracking.

    python -m cascade_torch.infer model=FILE input=PATH out=DIR [tracking=false]
        [camera=NAME] [camera.fx=.. camera.fy=.. camera.cx=.. camera.cy=..]
        [background=FILE] [floor=true] [units=auto] [near=..] [far=..] [min_pixels=300]
        [overlay=true] [video=false] [fps=30] [calibrate=T_POSE_FILE] [quality=true]

`camera=NAME` runs the model at the intrinsics of a preset of `conf/camera/` (kinect_v1,
kinect_v2, half_res, azure_nfov, azure_wfov, realsense_d435, realsense_d435_720p, orbbec);
`camera.KEY=VALUE` (fx, fy, cx, cy, width, height, near, far) changes single values of it
(or of the model's own camera). The features are metric, so a model trained at one camera
runs on another's frames without re-training (`FastCascade.set_camera`).

`model` is an exported TorchScript file (`export`), or a checkpoint (then the
runtime is built in memory). `input` is a folder, a depth file, a `.txt` list or a
comma-separated list of 16-bit PNG (millimetres), `.npy` or `.npz` files (one frame
or a (T, H, W) sequence each; see `depth_io`). Every frame is validated against the
model's camera, its person is extracted (depth range + largest connected
component, or subtraction of the empty-scene frame `background=FILE`), and the
model runs on it. Outputs in `out`: `joints.json` (per frame: file, person flag,
q, joints in metres, camera frame, `in_view` per joint and `quality`, see
`runtime.confidence`), `joints.csv` (one row per frame, x/y/z per
joint), `overlays/NNNNNN.png` (skeleton over the colour-mapped depth) and, with
`video=true`, `overlay.mp4`. A frame without a person gets a `"person": false`
record. `calibrate=T_POSE_FILE` (one or more depth frames of the person standing in a
T-pose, facing the camera) estimates the person's bones once, as the paper's subject
calibration; without it they are estimated from the recording's own frames (the
height-scaled default body of their median foreground height); `joints.json` says which
under "bones". With `tracking=true` each frame starts from the previous frame's estimate
instead of the mean-shift A-pose (re-initialised after a frame without a person
or when the root jumps by more than `max_jump` metres). `init_model=FILE` gives the
frames without a previous pose (a track's first frame, restarts) to another model: a
single-frame cascade, when `model` is a tracking cascade (`model.cascade.init_pose=perturbed`).

`dataset=PATH [split=test protocol=clip]` instead evaluates on a dataset's
held-out sequences, frame by frame in clip order, with and without tracking, and
prints the mean joint error and speed of both (the last stdout line is JSON).
"""

import csv
import io
import json
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from .. import BACKGROUND
from ..camera.depth_io import extract_foreground, fit_to_camera, read_depth
from ..evaluation.draw import (JOINT_RGB, colour_depth, draw_skeleton, project_joints, side_colours, to_bgr,
                               write_caption)
from ..io.atomic import atomic_write
from .confidence import BodyAgreement, joints_in_view
from .export import META_FILE, ExportError, verify_archive

CAMERA_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "near", "far")
# Frames whose bodies are rendered together for the quality figure: a render's fixed cost
# is 14x a frame's share at 32 frames (2.3 against 33 ms per frame under load, 256 x 212).
_QUALITY_BATCH = 32
_NOT_IN_VIEW_RGB = (140, 140, 140)


class InferError(ValueError):
    """Bad inference arguments (missing model metadata, unusable output folder, ...)."""


def camera_presets() -> List[str]:
    """Names of the camera presets (`conf/camera/*.yaml`)."""
    from ..config import CONF_DIR

    return sorted(p.stem for p in (Path(CONF_DIR) / "camera").glob("*.yaml"))


def resolve_camera(base: Dict[str, Any], name: Optional[str] = None,
                   overrides: Optional[Dict[str, float]] = None) -> Dict[str, Any]:
    """The camera to run at: preset `name` (or `base`, the model's own) with `overrides` applied.

    Args:
        base: the model's camera (dict with `CAMERA_KEYS`).
        name: a preset of `conf/camera/` or None.
        overrides: single values (keys of `CAMERA_KEYS`).

    Returns:
        dict with every key of `CAMERA_KEYS`, validated by `camera.pinhole.Camera`.

    Raises:
        InferError: an unknown preset or key, or impossible intrinsics (naming the value).
    """
    from ..camera.pinhole import Camera, CameraConfigError

    cam = {k: base[k] for k in CAMERA_KEYS if k in base}
    if name is not None:
        if name not in camera_presets():
            raise InferError(f"camera={name!r} is not a preset; expected one of {camera_presets()} "
                             f"(conf/camera/NAME.yaml)")
        import yaml

        from ..config import CONF_DIR

        preset = yaml.safe_load((Path(CONF_DIR) / "camera" / f"{name}.yaml").read_text())
        cam = {k: preset[k] for k in CAMERA_KEYS if k in preset}
    for k, v in (overrides or {}).items():
        if k not in CAMERA_KEYS:
            raise InferError(f"camera.{k} is not a camera key; expected one of {list(CAMERA_KEYS)}")
        cam[k] = v
    try:
        return Camera.from_dict(cam).to_dict()
    except CameraConfigError as e:
        raise InferError(str(e)) from None


# --------------------------------------------------------------------------- model
class Estimator:
    """A loaded model with the metadata inference needs.

    Attributes:
        fn: `fn(depth (1, H, W), q_init or None) -> (q, joints)`.
        start: optional estimator for frames without a starting pose (the first frame of a
            track, restarts) when this one is a tracking cascade (`init_pose=perturbed`).
        camera: dict with width, height, fx, fy, cx, cy, near, far.
        joint_names, parents, dof_names: skeleton description.
    """

    def __init__(self, path: Path) -> None:
        if not path.is_file():
            raise InferError(f"model file {str(path)!r} does not exist")
        meta: Dict[str, Any] = {}
        extra = {META_FILE: ""}
        mod = None
        try:
            verify_archive(path)  # a damaged exported file is refused before torch loads it
        except ExportError as e:
            raise InferError(str(e)) from None
        try:
            mod = torch.jit.load(str(path), _extra_files=extra)
            meta = json.loads(extra[META_FILE]) if extra[META_FILE] else {}
        except RuntimeError:
            mod = None
        if mod is None:
            # not TorchScript: a checkpoint (model file or trainer last.ckpt)
            from ..training.loading import load_model
            from .export import build_module, metadata, script_module

            try:
                model = load_model(path).eval()
            except (ValueError, KeyError, OSError, RuntimeError) as e:
                raise InferError(f"{path} is neither an exported TorchScript file nor a checkpoint: {e}") from None
            module = build_module(model)
            mod = script_module(module)
            meta = metadata(model, module, None, {})
        if "camera" not in meta or "joint_names" not in meta:
            raise InferError(f"{path} carries no {META_FILE} with camera and joint names (export it with "
                             f"python -m cascade_torch.export)")
        self.module = mod
        self.meta = meta
        self.camera = meta["camera"]
        self.joint_names: List[str] = list(meta["joint_names"])
        self.dof_names: List[str] = list(meta.get("dof_names", []))
        self.parents: List[int] = list(meta.get("parents", []))
        self.bone_names: List[str] = list(meta.get("bone_names", []))
        self.start: Optional["Estimator"] = None
        # the body every frame is estimated with (`set_bones`); None: the model's default body
        self.bones: Optional[Tensor] = None

    def set_camera(self, camera: Dict[str, Any]) -> None:
        """Run at another camera (a dict with `CAMERA_KEYS`, see `resolve_camera`); also the start model's.

        Raises:
            InferError: the model file predates run-time intrinsics (export it again).
        """
        if not hasattr(self.module, "set_camera"):
            raise InferError("this exported model has no set_camera (it predates run-time intrinsics); export it "
                             "again with python -m cascade_torch.export")
        c = {k: camera[k] for k in CAMERA_KEYS}
        self.module.set_camera(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]), int(c["height"]),
                               int(c["width"]), float(c["near"]), float(c["far"]))
        self.camera = {**self.camera, **c}
        if self.start is not None:
            self.start.set_camera(camera)

    def person(self, depth: Tensor) -> bool:
        """Whether the model finds a person in one frame (1, H, W); True for models without the check."""
        if not hasattr(self.module, "person"):
            return True
        with torch.no_grad():
            return bool(self.module.person(depth)[0])

    @property
    def shape(self) -> Tuple[int, int]:
        return int(self.camera["height"]), int(self.camera["width"])

    def set_start(self, start: "Estimator") -> None:
        """Use `start` where there is no previous pose; it must share this model's camera."""
        keys = ("width", "height", "fx", "fy", "cx", "cy")
        if any(float(start.camera[k]) != float(self.camera[k]) for k in keys):
            raise InferError(f"init_model camera {[start.camera[k] for k in keys]} differs from the model's "
                             f"{[self.camera[k] for k in keys]}")
        self.start = start

    def set_bones(self, bones: Optional[Tensor]) -> None:
        """Estimate every frame with this body (n_bones,) metres (None: the model's default body).

        Raises:
            InferError: a wrong shape or non-finite or non-positive values.
        """
        if bones is not None:
            n = len(self.bone_names) if self.bone_names else int(bones.numel())
            if bones.dim() != 1 or bones.shape[0] != n or not bool(torch.isfinite(bones).all()) \
                    or not bool((bones > 0).all()):
                raise InferError(f"bones must be ({n},) positive finite metres, got shape {list(bones.shape)}")
            bones = bones.float().contiguous()
        self.bones = bones
        if self.start is not None:
            self.start.set_bones(bones)

    def __call__(self, depth: Tensor, q_init: Optional[Tensor] = None,
                 bones: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        """Estimate (q, joints) of `depth` (B, H, W), with `bones` or those of `set_bones`."""
        b = self.bones if bones is None else bones
        with torch.no_grad():
            if q_init is None:
                return self.start(depth, None, b) if self.start is not None else self.module(depth, b)
            return self.module(depth, b, q_init)


# --------------------------------------------------------------------------- the person's bones
# Sampled bodies rendered in a T-pose at the run camera, on which the height model is fitted
# (`baselines.calibrate.fit_height_model`), and frames of a recording whose heights give the
# estimate when no calibration file is given.
HEIGHT_MODEL_BODIES = 64
FRAMES_FOR_HEIGHT = 100


def height_model(camera: Dict[str, Any]) -> Tensor:
    """(n_bones, 2) height model of T-pose frames of sampled bodies (`BodySampler()`) rendered at `camera`.

    The measured foreground height depends on the camera's height and resolution; fitting
    the model on frames of the run camera removes that bias (seeded: the same every run).
    """
    from ..baselines.calibrate import fit_height_model, foreground_height, tpose_frames
    from ..camera.pinhole import Camera

    cam = Camera.from_dict({k: camera[k] for k in CAMERA_KEYS})
    fr = tpose_frames(HEIGHT_MODEL_BODIES, seed=0, camera=cam)
    return fit_height_model(foreground_height(fr["depth"], cam), fr["bones"])


def estimate_bones(model: Estimator, depth: Sequence[np.ndarray], source: str,
                   calibration: Optional[Path] = None) -> Tuple[Tensor, Dict[str, Any]]:
    """The person's bones: the height-scaled default body of the median foreground height of `depth`.

    Args:
        model: the estimator (its camera and person check).
        depth: person-only frames (H, W) float32 metres (`extract_foreground`), T-poses for
            a calibration, any frames of the recording otherwise.
        source: "calibration" or "frames", written into the record.
        calibration: the calibration file, for the record.

    Returns:
        bones (n_bones,) float32 and the record `infer` writes under "bones".

    Raises:
        InferError: a calibration without a person in any of its frames.
    """
    from ..baselines.calibrate import bones_from_height, foreground_height
    from ..camera.pinhole import Camera
    from ..skeleton.definition import Skeleton

    sk = Skeleton.default()
    cam = model.camera
    x = [torch.from_numpy(d).unsqueeze(0) for d in depth]
    x = [t for t in x if model.person(t)]
    rec: Dict[str, Any] = {"source": source, "method": "height_scaled_default_body"}
    if calibration is not None:
        rec["file"] = str(calibration)
    if not x:
        if source == "calibration":
            raise InferError(f"calibrate={calibration}: no person found in its {len(depth)} frame(s)")
        rec.update(source="default", reason="no frame of the recording shows a person")
        return sk.default_bones(), rec
    h = foreground_height(torch.cat(x), Camera.from_dict({k: cam[k] for k in CAMERA_KEYS}))
    med = h.median().reshape(1)
    bones = bones_from_height(med, sk, height_model(cam))[0]
    rec.update(frames=len(x), height_m=round(float(med[0]), 4))
    return bones, rec


# --------------------------------------------------------------------------- main loop
def run_inference(model: Estimator, inputs: Sequence[Path], out: Path, tracking: bool = False,
                  background: Optional[Path] = None, units: str = "auto", near: Optional[float] = None,
                  far: Optional[float] = None, min_pixels: int = 300, overlay: bool = True, video: bool = False,
                  fps: float = 30.0, max_jump: float = 0.5, reinit_every: int = 0, progress: bool = True,
                  floor: bool = True, calibrate: Optional[Path] = None, quality: bool = True) -> Dict[str, Any]:
    """Estimate poses for every frame of `inputs`; write JSON, CSV, overlays (and an MP4).

    Without a `background` frame the person is cut from the scene by `extract_foreground`:
    with `floor`, the floor plane is removed first (RANSAC), then depth range, depth
    discontinuities and the connected component that looks like a person. Every frame
    with a person gets `in_view` (per joint: whether the observed pixels support it,
    `confidence.joints_in_view`) and, with `quality`, `quality` (the depth agreement of
    the fitted body with the person's pixels in [0, 1], `confidence.BodyAgreement`;
    computed for `_QUALITY_BATCH` frames at a time, which is why overlays are written in
    such blocks).

    The person's bones are estimated once and used for every frame (`estimate_bones`):
    from the T-pose frame(s) of `calibrate` (the paper's subject calibration), else from
    up to `FRAMES_FOR_HEIGHT` evenly spaced frames of the recording itself; `joints.json`
    says which under "bones" (the model's default body only where no frame shows a person).

    Returns:
        summary dict: frames, frames with a person, notes, timing, output paths.
    """
    import cv2
    from tqdm.auto import tqdm

    H, W = model.shape
    cam = model.camera
    near = float(cam.get("near", 0.5)) if near is None else float(near)
    far = float(cam.get("far", 4.5)) if far is None else float(far)
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise InferError(f"output folder {out} is not writable")
    bg = None
    notes: List[str] = []
    if background is not None:
        bgf = read_depth(background, units=units)
        bgd, note = fit_to_camera(bgf.depth, (H, W), background)
        bg = bgd[0]
        notes += bgf.notes + ([note] if note else [])
    # check every file before the first estimate: a bad file fails fast, naming itself
    frames: List[Tuple[Path, int, np.ndarray]] = []
    for p in inputs:
        f = read_depth(p, units=units)
        dep, note = fit_to_camera(f.depth, (H, W), p)
        notes += f.notes + ([note] if note else [])
        for t in range(dep.shape[0]):
            frames.append((p, t, dep[t]))
    def person_only(d: np.ndarray) -> Any:
        return extract_foreground(d, near, far, background=bg, min_pixels=min_pixels, fx=float(cam["fx"]),
                                  floor=floor, fy=float(cam["fy"]), cx=float(cam["cx"]), cy=float(cam["cy"]))

    if calibrate is not None:
        cf = read_depth(calibrate, units=units)
        cdep, note = fit_to_camera(cf.depth, (H, W), calibrate)
        notes += cf.notes + ([note] if note else [])
        fgs = [person_only(cdep[t]) for t in range(cdep.shape[0])]
        bones, bones_rec = estimate_bones(model, [g.depth for g in fgs if g.person], "calibration", calibrate)
    else:
        pick = np.unique(np.linspace(0, len(frames) - 1, min(FRAMES_FOR_HEIGHT, len(frames))).round().astype(int)) \
            if frames else np.zeros(0, dtype=int)
        fgs = [person_only(frames[int(k)][2]) for k in pick]
        bones, bones_rec = estimate_bones(model, [g.depth for g in fgs if g.person], "frames")
    model.set_bones(bones)
    bones_rec["values"] = [round(float(v), 5) for v in bones.tolist()]
    if model.bone_names:
        bones_rec["names"] = model.bone_names
    ov_dir = out / "overlays"
    if overlay or video:
        ov_dir.mkdir(exist_ok=True)
    writer = None
    vid_path = out / "overlay.mp4"
    if video:
        tmp_vid = out / f".overlay.{os.getpid()}.mp4"
        writer = cv2.VideoWriter(str(tmp_vid), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (W, H))
        if not writer.isOpened():
            notes.append("OpenCV could not open an MP4 writer (mp4v); no video written")
            writer = None
    records: List[Dict[str, Any]] = []
    # the first calls of a TorchScript module optimise its graph: keep them out of the timing
    warm = torch.full((1, H, W), BACKGROUND)
    warm[0, H // 4: 3 * H // 4, W // 2 - W // 14: W // 2 + W // 14] = 2.5
    for _ in range(3):
        q_w, _ = model(warm)
        if tracking:
            model(warm, q_w)
    q_prev: Optional[Tensor] = None
    n_tracked = 0
    t_model = 0.0
    n_model = 0
    agreement = BodyAgreement(cam) if quality else None
    t_quality = 0.0
    # frames waiting for their quality figure and overlay: (record, person depth, frame, joints, q)
    pending: List[Tuple[Dict[str, Any], np.ndarray, np.ndarray, Optional[np.ndarray], Optional[Tensor]]] = []

    def emit() -> None:
        nonlocal t_quality
        todo = [k for k, e in enumerate(pending) if e[4] is not None]
        if agreement is not None and todo:
            t0 = time.perf_counter()
            vals = agreement(torch.cat([pending[k][4] for k in todo]), np.stack([pending[k][1] for k in todo]),
                             np.stack([pending[k][2] for k in todo]), bones=model.bones)
            t_quality += time.perf_counter() - t0
            for k, v in zip(todo, vals):
                pending[k][0]["quality"] = round(v, 4)
        for rec, person, scene, J, _ in pending:
            if overlay or writer is not None:
                write_overlay(rec, person, scene, J)
        pending.clear()

    def write_overlay(rec: Dict[str, Any], person: np.ndarray, scene: np.ndarray, J: Optional[np.ndarray]) -> None:
        img = colour_depth(person, person < 0.5 * BACKGROUND, scene=scene)
        i, name = rec["index"], rec["file"]
        if J is not None:
            uv = project_joints(J, float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]))
            # bones to joints the frame does not show are drawn grey: the model's guess
            cols = [c if v else _NOT_IN_VIEW_RGB for c, v in zip(side_colours(model.joint_names), rec["in_view"])]
            draw_skeleton(img, uv, model.parents, cols, joint_colour=JOINT_RGB)
            qtxt = f" q={rec['quality']:.2f}" if "quality" in rec else ""
            write_caption(img, f"{i:06d} {name}{qtxt}", scale=0.5)
        else:
            write_caption(img, f"{i:06d} {name}: no person", scale=0.5)
        img = to_bgr(img)
        if overlay:
            ok, buf = cv2.imencode(".png", img)
            if ok:
                atomic_write(ov_dir / f"{i:06d}.png", lambda tmp, b=buf: Path(tmp).write_bytes(b.tobytes()))
        if writer is not None:
            writer.write(img)

    for i, (p, t, d) in enumerate(tqdm(frames, desc="infer", unit="frame", disable=not progress)):
        fg = person_only(d)
        x = torch.from_numpy(fg.depth).unsqueeze(0)
        # both must find the person: the extraction (enough pixels in one component) and the
        # model's own check (foreground grid points at a depth the camera measures)
        found = bool(fg.person) and model.person(x)
        rec: Dict[str, Any] = {"index": i, "file": p.name, "frame_in_file": t, "person": found,
                               "n_pixels": fg.n_pixels}
        J = None
        q_found: Optional[Tensor] = None
        if found:
            t0 = time.perf_counter()
            if tracking and reinit_every > 0 and n_tracked >= reinit_every:
                q_prev, n_tracked = None, 0
            q, Jt = model(x, q_prev if tracking else None)
            n_tracked = n_tracked + 1 if (tracking and q_prev is not None) else 0
            if tracking and q_prev is not None and float((q[0, :3] - q_prev[0, :3]).norm()) > max_jump:
                q, Jt = model(x, None)  # the track was lost: start again from the A-pose
                rec["reinitialised"] = True
            t_model += time.perf_counter() - t0
            n_model += 1
            q_prev = q
            J = Jt[0].numpy().astype(np.float64)
            rec["q"] = [round(float(v), 6) for v in q[0].tolist()]
            rec["joints"] = [[round(float(c), 5) for c in row] for row in J.tolist()]
            rec["in_view"] = [bool(v) for v in joints_in_view(J, fg.depth, cam, model.parents or None)]
            q_found = q
        else:
            q_prev = None
        records.append(rec)
        pending.append((rec, fg.depth, d, J, q_found))
        if len(pending) >= _QUALITY_BATCH:
            emit()
    emit()
    if writer is not None:
        writer.release()
        os.replace(tmp_vid, vid_path)
    doc = {"model": model.meta.get("checkpoint", {}), "camera": cam, "joint_names": model.joint_names,
           "dof_names": model.dof_names, "units": "metres, camera frame (x right, y down, z forward)",
           "tracking": tracking, "bones": bones_rec, "notes": notes, "frames": records}
    atomic_write(out / "joints.json", lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=1)))
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["index", "file", "frame_in_file", "person"] + [f"{n}_{c}" for n in model.joint_names for c in "xyz"])
    for r in records:
        vals = [f"{c:.5f}" for row in r["joints"] for c in row] if r["person"] else [""] * (3 * len(model.joint_names))
        w.writerow([r["index"], r["file"], r["frame_in_file"], int(r["person"])] + vals)
    atomic_write(out / "joints.csv", lambda tmp: Path(tmp).write_text(buf.getvalue()))
    summary = {"frames": len(records), "with_person": sum(r["person"] for r in records),
               "ms_per_estimate": 1e3 * t_model / max(n_model, 1),
               "ms_per_quality": 1e3 * t_quality / max(n_model, 1) if quality else None,
               "tracking": tracking,
               "bones": {k: v for k, v in bones_rec.items() if k not in ("values", "names")}, "notes": notes,
               "json": str(out / "joints.json"), "csv": str(out / "joints.csv"),
               "overlays": str(ov_dir) if overlay else None,
               "video": str(vid_path) if (video and vid_path.exists()) else None}
    return summary
