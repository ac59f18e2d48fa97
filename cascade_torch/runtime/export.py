"""Export a trained cascade as ONE TorchScript file that needs only `torch` to run.

    python -m cascade_torch.export checkpoint=PATH out=FILE [format=torchscript|aoti|both]
        [check=true] [tol=1e-5] [freeze=true] [small_batch=8] [fuse=true]

The file holds the whole estimator of `runtime.FastCascade` (mean-shift
initialisation, every stage's features, forests and step sizes, FK, camera); it
loads with plain `torch.jit.load` (Python) or `torch::jit::load` (C++ libtorch) in a
process that never imports `cascade_torch`:

    m = torch.jit.load(FILE)          # forward(depth, bones=None, q_init=None)
    q, joints = m(depth)              # depth (B, H, W) float32 metres -> (B, 38), (B, J, 3)

Metadata ride along as extra files in the archive: `meta.json` (format, package
and torch versions, objective, camera, joint / DOF / bone names, default bones,
stage layout, parity check), `config.json` (the cascade's training config) and
`integrity.json` (the SHA-256 of the archive's other records: code, constants,
tensor data; `verify_archive` compares it, as `infer` and `bench` do before
loading); read them with `torch.jit.load(FILE, _extra_files={"meta.json": ""})`. Before
writing, the export compares the scripted module with the eager model on rendered
frames and fails if any joint differs by more than `tol` metres. The file is
written under a temporary name and renamed (atomic). `format=aoti` additionally
writes an AOTInductor package `FILE.pt2` (C++ compiled; needs a compiler at export
time only), loaded with `torch._inductor.aoti_load_package`.
"""

import io
import json
import os
import time
import zlib
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from .. import BACKGROUND, __version__
from ..io.atomic import atomic_write, file_sha256
from ..io.integrity import INTEGRITY_RECORD as INTEGRITY_FILE
from ..io.integrity import IntegrityError, archive_sha256

EXPORT_FORMAT = "cascade_torch.export"
EXPORT_VERSION = 1
META_FILE = "meta.json"
CONFIG_FILE = "config.json"


class ExportError(ValueError):
    """The export cannot be done as asked (bad arguments, unsupported model, failed parity check)."""


# --------------------------------------------------------------------------- inputs
def sample_frames(camera: Mapping[str, Any], n: int = 6, seed: int = 0) -> Tensor:
    """Realistic test inputs: rendered bodies in varied poses plus the blob of the checks.

    Frames are rendered with `render.py` for the given camera (procedural poses at
    about 2.6 m); the last frame is a flat rectangle, and if rendering is unavailable
    all frames are blobs.

    Returns:
        (n, H, W) float32 metres, `BACKGROUND` outside the person.
    """
    W, H = int(camera["width"]), int(camera["height"])
    frames: List[Tensor] = []
    try:
        from ..camera.pinhole import Camera
        from ..render.raster import render
        from ..skeleton.definition import Skeleton

        cam = Camera.from_dict({k: camera[k] for k in ("width", "height", "fx", "fy", "cx", "cy", "near", "far")
                                if k in camera})
        skel = Skeleton.default()
        g = torch.Generator().manual_seed(seed)
        q = skel.a_pose().unsqueeze(0).repeat(max(n - 1, 1), 1)
        lim = skel.limits.float()
        # mild random poses inside the joint limits, root 2.2-3.0 m ahead
        r = torch.rand(q.shape, generator=g)
        q[:, 3:] = q[:, 3:] + 0.35 * (lim[3:, 0] + r[:, 3:] * (lim[3:, 1] - lim[3:, 0]) - q[:, 3:]) * 0.5
        q[:, 3:] = torch.maximum(torch.minimum(q[:, 3:], lim[3:, 1]), lim[3:, 0])
        q[:, 3] = q[:, 3] * 0.3
        q[:, 5] = q[:, 5] * 0.3
        q[:, 0] = (r[:, 0] - 0.5) * 0.4
        q[:, 1] = (r[:, 1] - 0.5) * 0.2
        q[:, 2] = 2.2 + 0.8 * r[:, 2]
        d, _ = render(q, skel.default_bones(), cam)
        frames.extend(list(d[: n - 1]))
    except Exception:  # noqa: BLE001 - rendering is a convenience; blobs keep the check running
        frames = []
    while len(frames) < n:
        b = torch.full((H, W), BACKGROUND)
        h0, h1, w0, w1 = int(H * 0.24), int(H * 0.78), int(W * 0.43), int(W * 0.57)
        b[h0:h1, w0:w1] = 2.5
        frames.append(b)
    return torch.stack(frames[:n]).float()


# --------------------------------------------------------------------------- building
class EagerExport(nn.Module):
    """Adapter giving a scripted eager `CascadedPoseRegressor` the export signature.

    Used for models FastCascade does not handle (joint_position objective): there is
    no q state to start from, so `q_init` must be None.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, depth: Tensor, bones: Optional[Tensor] = None,
                q_init: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        if q_init is not None:
            raise ValueError("this model (joint_position objective) cannot start from q_init")
        return self.model(depth, bones)

    @torch.jit.export
    def set_camera(self, fx: float, fy: float, cx: float, cy: float, height: int, width: int,
                   near: float = 0.5, far: float = 4.5) -> None:
        """`CascadedPoseRegressor.set_camera`."""
        self.model.set_camera(fx, fy, cx, cy, height, width, near, far)

    @torch.jit.export
    def person(self, depth: Tensor) -> Tensor:
        """`CascadedPoseRegressor.person`: (B,) bool."""
        return self.model.person(depth)


def build_module(model: nn.Module, small_batch: int = 8, fuse: bool = True) -> nn.Module:
    """The eager module to script: `FastCascade` (the angle objectives: gauss_newton,
    pose_gradient, euler) or `EagerExport` (joint_position)."""
    from .compile import FastCascade

    if getattr(model, "objective", None) == "joint_position":
        return EagerExport(model)
    return FastCascade.from_model(model, small_batch=small_batch, fuse=fuse)


def script_module(module: nn.Module, freeze: bool = True) -> torch.jit.ScriptModule:
    """`torch.jit.script`, optionally frozen (buffers folded in as constants)."""
    s = torch.jit.script(module.eval())
    if freeze:
        keep = [m for m in ("initial_pose", "joints", "set_camera", "camera", "person") if hasattr(s, m)]
        s = torch.jit.freeze(s, preserved_attrs=keep)
    return s


def parity(eager: nn.Module, scripted: Callable[..., Tuple[Tensor, Tensor]], frames: Tensor,
           batch_sizes: Sequence[int] = (1, 0), large_batch: int = 0) -> Dict[str, Any]:
    """Max |q| and |joints| differences between two estimators on `frames`.

    Args:
        batch_sizes: evaluate the scripted module one frame at a time (1) and on the
            whole batch (0), since it switches forest code paths by batch size.
        large_batch: if > 0, also on the frames repeated to at least this many (the
            runtime's large-batch paths).
    """
    n = frames.shape[0]
    reps = -(-large_batch // n) if large_batch > 0 else 0
    with torch.no_grad():
        q0, j0 = eager(frames)
        dq, dj = 0.0, 0.0
        per_frame = torch.zeros(n, dtype=torch.float64)
        for bs in list(batch_sizes) + ([-1] if reps else []):
            if bs == 1:
                outs = [scripted(frames[i: i + 1]) for i in range(n)]
                q1 = torch.cat([o[0] for o in outs])
                j1 = torch.cat([o[1] for o in outs])
            elif bs < 0:
                q1, j1 = scripted(frames.repeat(reps, 1, 1))
                q1 = q1.view(reps, n, -1)
            else:
                q1, j1 = scripted(frames)
            dq = max(dq, float((q0 - q1).abs().max()))
            e = (j0.reshape(1, n, -1) - j1.reshape(-1, n, j0[0].numel())).abs().amax((0, 2)).double()
            per_frame = torch.maximum(per_frame, e)
            dj = max(dj, float(e.max()))
    return {"max_abs_q": dq, "max_abs_joints_m": dj, "n_frames": int(n), "large_batch": int(reps * n),
            "per_frame_joints_m": per_frame.tolist()}


def metadata(model: nn.Module, module: nn.Module, checkpoint: Optional[Path], check: Dict[str, Any]) -> Dict[str, Any]:
    skel = model.skeleton
    meta: Dict[str, Any] = {
        "format": EXPORT_FORMAT, "format_version": EXPORT_VERSION, "package_version": __version__,
        "torch_version": torch.__version__, "created_unix": int(time.time()),
        "objective": getattr(model, "objective", None),
        "camera": dict(model.camera_dict),
        "dof_names": list(skel.dof_names), "joint_names": list(skel.joint_names),
        "bone_names": list(skel.bone_names), "default_bones": [float(v) for v in model.default_bones.tolist()],
        "parents": [int(v) for v in skel.parents.tolist()],
        "background": BACKGROUND,
        "input": "depth (B, H, W) float32 metres, BACKGROUND=100.0 where empty; bones (n_bones,) or (B, n_bones) "
                 "optional; q_init (B, 38) optional (tracking)",
        "output": "(q (B, 38), joints (B, J, 3) metres, camera frame: x right, y down, z forward)",
        "n_stages": len(model.stages),
        "stage_groups": [st.group for st in model.stages],
        "fused_stages": getattr(module, "meta", {}).get("stage_groups"),
        "init": {"bandwidth": model.init_bandwidth, "iters": model.init_iters, "stride": model.init_stride,
                 "n_points": model.init_points, "root_offset": [float(v) for v in model.root_offset.tolist()]},
        "parity": {k: v for k, v in check.items() if k != "per_frame_joints_m"},
    }
    if checkpoint is not None:
        meta["checkpoint"] = {"name": checkpoint.name, "sha256": file_sha256(checkpoint)}
    return meta


def export(checkpoint: Path, out: Path, fmt: str = "torchscript", check: bool = True, tol: float = 1e-5,
           freeze: bool = True, small_batch: int = 8, fuse: bool = True, log: Callable[[str], None] = print
           ) -> Dict[str, Any]:
    """Export `checkpoint` (a model file or trainer `last.ckpt`) to `out`; returns the metadata."""
    from ..training.loading import load_model

    if fmt not in ("torchscript", "aoti", "both"):
        raise ExportError(f"format must be torchscript, aoti or both, got {fmt!r}")
    if not checkpoint.is_file():
        raise ExportError(f"checkpoint {str(checkpoint)!r} does not exist")
    t0 = time.perf_counter()
    try:
        model = load_model(checkpoint).eval()
    except (ValueError, KeyError, OSError, RuntimeError) as e:  # CheckpointError is a ValueError
        raise ExportError(f"cannot export {str(checkpoint)!r}: {e}") from None
    log(f"loaded {checkpoint} ({len(model.stages)} stages, objective {model.objective}) "
        f"in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    module = build_module(model, small_batch=small_batch, fuse=fuse).eval()
    scripted = script_module(module, freeze=freeze)
    log(f"built and scripted the runtime in {time.perf_counter() - t0:.1f} s")
    frames = sample_frames(model.camera_dict)
    result: Dict[str, Any] = {}
    if check:
        result = parity(model, scripted, frames, large_batch=small_batch + 1)
        log(f"parity vs eager on {result['n_frames']} frames (batches of 1, {result['n_frames']} and "
            f"{result['large_batch']}): "
            f"max |dq| {result['max_abs_q']:.3g}, max |d joints| {result['max_abs_joints_m']:.3g} m")
        if not result["max_abs_joints_m"] <= tol:
            raise ExportError(f"scripted model differs from the eager model by {result['max_abs_joints_m']:.3g} m "
                              f"> tol={tol} m (per frame: {result['per_frame_joints_m']}); not writing {out}")
    meta = metadata(model, module, checkpoint, result)
    cfg = {"config": dict(model.config_dict), "header": model.header() if hasattr(model, "header") else {}}
    extra = {META_FILE: json.dumps(meta, indent=1), CONFIG_FILE: json.dumps(cfg, indent=1, default=str)}
    if fmt in ("torchscript", "both"):
        save_with_digest(scripted, out, extra)
        log(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    if fmt in ("aoti", "both"):
        pt2 = out if fmt == "aoti" else out.with_suffix(".pt2")
        export_aoti(module, pt2, frames, meta=meta, log=log)
    return meta


def export_aoti(module: nn.Module, out: Path, frames: Tensor, meta: Optional[Dict[str, Any]] = None,
                log: Callable[[str], None] = print) -> Path:
    """AOTInductor package of `module` for one frame at a time (input (1, H, W), no bones / q_init).

    torch.export traces one code path (the batch-1 path of FastCascade; the foreground
    point counts are data-dependent sizes); the graph is compiled to C++ with the system
    compiler, so there is no interpreter overhead per operation. `meta` (if given) is
    written beside the package as `<out>.json`.
    """
    from torch._inductor import aoti_compile_and_package

    t0 = time.perf_counter()
    ex = frames[:1].contiguous()
    with torch.no_grad():
        ep = torch.export.export(module.eval(), (ex,), strict=False)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp.pt2")
    try:
        aoti_compile_and_package(ep, package_path=str(tmp))
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    if meta is not None:
        m = dict(meta, aoti_batch=1, aoti_note="AOTInductor package: forward(depth (1, H, W)) -> (q, joints)")
        atomic_write(out.with_suffix(".json"), lambda p: Path(p).write_text(json.dumps(m, indent=1)))
    log(f"wrote {out} (AOTInductor, batch 1, {out.stat().st_size / 1e6:.2f} MB) in {time.perf_counter() - t0:.1f} s")
    return out


def save_with_digest(scripted: torch.jit.ScriptModule, out: Path, extra: Mapping[str, str]) -> str:
    """`torch.jit.save` to `out` (atomically) with `integrity.json` holding the archive's SHA-256.

    The digest covers every record but its own, so it can be computed from a first
    save in memory and written with the second; the written file is read back
    and compared, so a non-reproducible save fails here and not at the user's load.

    Returns:
        the hex digest.
    """
    buf = io.BytesIO()
    torch.jit.save(scripted, buf, _extra_files=dict(extra))
    digest = archive_sha256(io.BytesIO(buf.getvalue()))
    files = dict(extra)
    files[INTEGRITY_FILE] = json.dumps({"sha256": digest, "covers": "every archive record but this one"})

    def write(p: str) -> None:
        torch.jit.save(scripted, p, _extra_files=files)
        if archive_sha256(p) != digest:
            raise ExportError("torch.jit.save wrote different bytes for the same module; cannot checksum the file")

    atomic_write(out, write)
    return digest


def verify_archive(path: Path) -> Optional[bool]:
    """Compare an exported file's records with the digest in its `integrity.json`.

    Returns:
        True when it matches, None when the file carries no digest (exported by an
        older version, or not a zip archive at all: the loader then says what it is).

    Raises:
        ExportError: the file is damaged (checksum mismatch, bad record CRC, truncated).
    """
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            names = [n for n in z.namelist() if n.endswith("/extra/" + INTEGRITY_FILE)]
            if not names:
                return None
            want = json.loads(z.read(names[0]).decode()).get("sha256")
    except zipfile.BadZipFile:
        size = path.stat().st_size
        if size == 0:
            raise ExportError(f"{path} is empty (0 bytes); expected an exported model") from None
        with open(path, "rb") as f:
            if f.read(4) == b"PK\x03\x04":  # begins as a zip archive but has no readable end: cut short
                raise ExportError(f"{path} is damaged or truncated: a zip archive without its central directory "
                                  f"({size} bytes)") from None
        return None
    except (ValueError, OSError, EOFError, KeyError, NotImplementedError, RuntimeError, zlib.error) as e:
        raise ExportError(f"{path} is damaged: its {INTEGRITY_FILE} cannot be read ({type(e).__name__}: {e})") from None
    try:
        got = archive_sha256(path)
    except IntegrityError as e:
        raise ExportError(f"{path} is damaged: {e}") from None
    if got != want:
        raise ExportError(f"{path} is damaged: checksum mismatch (sha256 {got[:16]}... of its records, expected "
                          f"{str(want)[:16]}... as exported)")
    return True


def read_metadata(path: Path) -> Dict[str, Any]:
    """`meta.json` of an exported TorchScript file (without loading the module's code)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            names = [n for n in z.namelist() if n.endswith("/extra/" + META_FILE)]
            if not names:
                raise ExportError(f"{path} has no extra/{META_FILE}: not written by cascade_torch.export")
            return json.loads(z.read(names[0]).decode())
    except zipfile.BadZipFile:
        raise ExportError(f"{path} is not a TorchScript archive") from None
