"""Reading real depth recordings: files, units, validation and foreground extraction.

Depth files come as 16-bit PNG in millimetres (0 = no reading, the Kinect / OpenNI
convention), `.npy` arrays (integer millimetres or float metres/millimetres) or
`.npz` archives (an array named `depth`, or the only array), each holding one frame
`(H, W)` or a sequence `(T, H, W)`. `read_depth` turns them into float32 metres with
`BACKGROUND` where nothing was measured and checks what can be checked: a PNG that
is truncated, not 16-bit or not one channel, a dtype that cannot hold depth, values
that are obviously metres where millimetres are expected (or the reverse), a size
that does not match the model's camera. Every problem raises a `DepthFileError`
(a ValueError) naming the file. Float arrays are rescaled from millimetres when
that is unambiguous, and the returned notes say so.

`extract_foreground` keeps the person: pixels inside the depth range, split at
depth discontinuities, the largest connected component (OpenCV) plus the pieces
that touch it at a similar depth (an arm in front of the body); or, given an
empty-scene frame, the pixels clearly in front of it. Frames whose person is
smaller than `min_pixels` are reported as "no person".
"""

import os
import sys
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, List, Optional, Sequence, Tuple, Union

import numpy as np

from .. import BACKGROUND
from ..io.atomic import PathLike

__all__ = ["DepthFileError", "DepthFrames", "Foreground", "list_inputs", "read_depth", "check_shape",
           "fit_to_camera", "extract_foreground", "DEPTH_SUFFIXES"]

DEPTH_SUFFIXES = (".png", ".npy", ".npz")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# Median valid depth below this (in the file's units) means metres, above _MM_MIN means
# millimetres; in between nothing can be told (no body stands 15-100 mm or m away).
_METRES_MAX = 15.0
_MM_MIN = 100.0
# A median below this many millimetres (0.5 m) is nearer than any depth camera measures: the
# integers or floats are centimetres (a person at 2.5 m is 250), not millimetres.
_CM_SUSPECT_MM = 500.0
# Metres beyond which a value is damage, not depth (no depth camera reaches this far), and
# below which it is no distance at all (a denormal float, 0 after the unit conversion).
_ABSURD_M = 1000.0
_MIN_M = 1e-3


class DepthFileError(ValueError):
    """A depth file that cannot be used; the message names the file and what was expected."""


@dataclass
class DepthFrames:
    """Frames read from one file.

    Attributes:
        path: the file.
        depth: (T, H, W) float32 metres, `BACKGROUND` where nothing was measured.
        notes: human-readable remarks (e.g. a rescaling that was applied).
    """

    path: Path
    depth: np.ndarray
    notes: List[str] = field(default_factory=list)


@dataclass
class Foreground:
    """Result of `extract_foreground`.

    Attributes:
        depth: (H, W) float32 metres, `BACKGROUND` outside the person.
        mask: (H, W) bool person pixels.
        person: whether a person was found (mask has >= min_pixels pixels).
        n_pixels: size of the mask.
    """

    depth: np.ndarray
    mask: np.ndarray
    person: bool
    n_pixels: int


# --------------------------------------------------------------------------- listing
def list_inputs(spec: Union[PathLike, Sequence[PathLike]]) -> List[Path]:
    """Depth files named by `spec`.

    Args:
        spec: a folder (its `.png` / `.npy` / `.npz` files, sorted by name), one depth
            file, a `.txt` file listing one path per line (relative to the list), a
            comma-separated string of paths, or a sequence of paths.

    Raises:
        DepthFileError: a path that does not exist, an unsupported suffix, or nothing found.
    """
    if isinstance(spec, (list, tuple)):
        items: List[Path] = [Path(p) for p in spec]
    else:
        s = os.fspath(spec)
        items = [Path(p.strip()) for p in s.split(",") if p.strip()] if "," in s else [Path(s)]
    out: List[Path] = []
    for p in items:
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in DEPTH_SUFFIXES)
            if not files:
                raise DepthFileError(f"{p}: folder holds no depth files ({', '.join(DEPTH_SUFFIXES)})")
            out.extend(files)
        elif p.suffix.lower() == ".txt" and p.is_file():
            base = p.parent
            lines = [ln.strip() for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
            out.extend(list_inputs([q if Path(q).is_absolute() else base / q for q in lines]))
        elif p.is_file():
            if p.suffix.lower() not in DEPTH_SUFFIXES:
                raise DepthFileError(f"{p}: unsupported file type {p.suffix!r}; expected one of {DEPTH_SUFFIXES}")
            out.append(p)
        else:
            raise DepthFileError(f"{p}: no such file or folder")
    if not out:
        raise DepthFileError(f"no depth files in {spec!r}")
    return out


# --------------------------------------------------------------------------- reading
def _check_png_chunks(path: Path, data: bytes) -> None:
    """Walk the PNG chunks and compare each CRC-32, so that damage gets a message of ours
    (libpng would print its own `libpng error` line straight to the terminal)."""
    import struct
    import zlib

    pos = len(_PNG_SIGNATURE)
    while pos + 12 <= len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        end = pos + 12 + n
        if end > len(data):
            raise DepthFileError(f"{path}: truncated or damaged PNG (chunk {kind!r} at byte {pos} runs past the end)")
        (crc,) = struct.unpack(">I", data[end - 4:end])
        if zlib.crc32(data[pos + 4:end - 4]) & 0xFFFFFFFF != crc:
            raise DepthFileError(f"{path}: damaged PNG (CRC mismatch in chunk {kind!r} at byte {pos})")
        if kind == b"IEND":
            return
        pos = end
    raise DepthFileError(f"{path}: truncated or damaged PNG (no IEND chunk)")


def _quiet_stderr(fn: Callable[[], Any]) -> Tuple[Any, str]:
    """Run `fn` with the process's stderr (fd 2) captured; returns its result and what C code printed.

    OpenCV's PNG decoder lets libpng write warnings and errors to fd 2 directly; they
    belong in our one-line message, not on the user's terminal.
    """
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as cap:
        os.dup2(cap.fileno(), 2)
        try:
            out = fn()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        cap.seek(0)
        said = " ".join(cap.read().decode("utf-8", "replace").split())
    return out, said[:200]


def _read_png(path: Path) -> np.ndarray:
    import cv2

    data = path.read_bytes()
    if not data.startswith(_PNG_SIGNATURE):
        raise DepthFileError(f"{path}: not a PNG file (bad signature)")
    if not data.rstrip(b"\x00").endswith(_PNG_IEND):
        raise DepthFileError(f"{path}: truncated or damaged PNG ({len(data)} bytes, no IEND chunk at the end)")
    _check_png_chunks(path, data)
    img, said = _quiet_stderr(lambda: cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED))
    if img is None:
        why = f": {said}" if said else ""
        raise DepthFileError(f"{path}: OpenCV cannot decode this PNG (damaged data{why})")
    if img.ndim != 2:
        raise DepthFileError(f"{path}: PNG has {img.shape[2]} channels; expected a single-channel 16-bit depth "
                             f"image in millimetres")
    if img.dtype != np.uint16:
        raise DepthFileError(f"{path}: PNG is {img.dtype} ({8 * img.dtype.itemsize}-bit); expected 16-bit "
                             f"(uint16) depth in millimetres")
    return img


def _read_array(path: Path) -> np.ndarray:
    try:
        if path.suffix.lower() == ".npy":
            return np.load(path, allow_pickle=False)
        with np.load(path, allow_pickle=False) as z:
            keys = list(z.keys())
            if "depth" in keys:
                return z["depth"]
            if len(keys) == 1:
                return z[keys[0]]
            raise DepthFileError(f"{path}: .npz holds {keys}; expected an array named 'depth' or a single array")
    except DepthFileError:
        raise
    except (ValueError, OSError, EOFError, KeyError, NotImplementedError, zipfile.BadZipFile, zlib.error) as e:
        # numpy raises whatever its zip / pickle-free reader met: all mean a damaged file
        raise DepthFileError(f"{path}: cannot read the array, damaged or truncated ({type(e).__name__}: {e})") from None


def _to_metres(a: np.ndarray, path: Path, units: str, notes: List[str]) -> np.ndarray:
    """float32 metres with BACKGROUND at invalid pixels, deciding units as documented."""
    if a.dtype == np.bool_ or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise DepthFileError(f"{path}: dtype {a.dtype} cannot hold depth; expected uint16 millimetres or float "
                             f"metres")
    if np.issubdtype(a.dtype, np.integer) and a.dtype.itemsize == 1:
        raise DepthFileError(f"{path}: 8-bit depth ({a.dtype}) cannot hold millimetres; expected uint16")
    x = a.astype(np.float64)
    # BACKGROUND itself (arrays saved from this package's own images) means no reading in any unit
    finite = np.isfinite(x)
    valid = finite & (x > 0) & (x != BACKGROUND)
    n_bad = int(x.size - np.count_nonzero(finite))
    if n_bad:
        # NaN/inf is how some drivers mark "no return"; it is treated like 0, but said, since
        # many of them on the body change the result
        notes.append(f"{path.name}: {n_bad} NaN/inf pixels ({100.0 * n_bad / max(x.size, 1):.2g} %) treated as "
                     f"no measurement")
    med = float(np.median(x[valid])) if valid.any() else None
    is_int = np.issubdtype(a.dtype, np.integer)
    if units not in ("auto", "mm", "cm", "m"):
        raise DepthFileError(f"units must be auto, mm, cm or m, got {units!r}")
    if units == "auto":
        if is_int:
            unit = "mm"
        elif med is None:
            unit = "m"
        elif med <= _METRES_MAX:
            unit = "m"
        elif med >= _MM_MIN:
            unit = "mm"
            notes.append(f"{path.name}: float values with median {med:.0f} read as millimetres and rescaled "
                         f"to metres")
        else:
            raise DepthFileError(f"{path}: cannot tell metres from millimetres (median valid depth {med:.3g}); "
                                 f"pass units=m or units=mm")
    else:
        unit = units
    if med is not None:
        if unit == "mm" and med <= _METRES_MAX:
            raise DepthFileError(f"{path}: depth looks like metres (median valid value {med:.3g}) where "
                                 f"millimetres are expected; store millimetres (uint16) or pass units=m for "
                                 f"float metres")
        if unit == "m" and med >= _MM_MIN:
            raise DepthFileError(f"{path}: depth looks like millimetres (median valid value {med:.3g}) where "
                                 f"metres are expected; pass units=mm (or units=auto)")
        if units == "auto" and unit == "mm" and med < _CM_SUSPECT_MM:
            raise DepthFileError(f"{path}: as millimetres the median valid depth would be {med / 1000:.3g} m, nearer "
                                 f"than depth cameras measure; the values (median {med:.3g}) look like centimetres: "
                                 f"pass units=cm (or store millimetres)")
    if unit == "mm":
        x = x * 0.001
    elif unit == "cm":
        x = x * 0.01
    # a reading beyond any depth camera's range (damaged data, 1e300, 1e-45) is no reading: never inf or 0
    absurd = valid & ((x >= _ABSURD_M) | (x < _MIN_M))
    if absurd.any():
        notes.append(f"{path.name}: {int(absurd.sum())} pixels outside [{_MIN_M:g}, {_ABSURD_M:g}] m treated as no "
                     f"measurement")
        valid = valid & ~absurd
    out = np.where(valid, x, BACKGROUND).astype(np.float32)
    return out


def read_depth(path: PathLike, units: str = "auto", expected_shape: Optional[Tuple[int, int]] = None
               ) -> DepthFrames:
    """Read a depth file into float32 metres.

    Args:
        path: `.png` (16-bit, millimetres), `.npy` or `.npz` (`depth` array or the only
            one), shape (H, W) or (T, H, W).
        units: "auto" (integers are millimetres; floats are metres if their median
            valid value is <= 15, millimetres if >= 100, an error in between; values that
            as millimetres would put the median nearer than 0.5 m are refused as
            centimetres), "mm", "cm" or "m".
        expected_shape: (H, W) of the model's camera; checked if given.

    Returns:
        `DepthFrames` with depth (T, H, W) float32 metres, `BACKGROUND` where the file
        has 0, a negative value, NaN or inf.

    Raises:
        DepthFileError: unreadable / truncated file, wrong dtype or channels, implausible
            units, wrong shape.
    """
    p = Path(path)
    if not p.is_file():
        raise DepthFileError(f"{p}: no such file")
    suffix = p.suffix.lower()
    notes: List[str] = []
    if suffix == ".png":
        if units == "m":
            raise DepthFileError(f"{p}: a 16-bit PNG holds integer millimetres; units=m does not apply")
        a = _read_png(p)  # uint16: units=auto reads it as millimetres
    elif suffix in (".npy", ".npz"):
        a = _read_array(p)
    else:
        raise DepthFileError(f"{p}: unsupported file type {suffix!r}; expected one of {DEPTH_SUFFIXES}")
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise DepthFileError(f"{p}: depth array has shape {a.shape}; expected (H, W) or (T, H, W)")
    if 0 in a.shape:
        raise DepthFileError(f"{p}: depth array of shape {a.shape} holds no frames; expected (T, H, W) with T, H, "
                             f"W >= 1")
    depth = _to_metres(a, p, units, notes)
    if expected_shape is not None:
        check_shape(depth.shape[1:], expected_shape, p)
    return DepthFrames(p, depth, notes)


def check_shape(got: Sequence[int], expected: Sequence[int], path: Optional[PathLike] = None) -> None:
    """Raise `DepthFileError` unless the frame size `got` (H, W) equals the camera's `expected`."""
    g, e = tuple(int(v) for v in got), tuple(int(v) for v in expected)
    if g == e:
        return
    where = f"{path}: " if path is not None else ""
    hint = " (transposed? the array is width x height)" if g == e[::-1] else ""
    if g[0] * e[1] == g[1] * e[0] and g != e:
        hint = f" (same aspect ratio: resample to {e[1]}x{e[0]} or export a model for this camera)"
    raise DepthFileError(f"{where}frame is {g[1]}x{g[0]} (W x H) but the model's camera is {e[1]}x{e[0]}{hint}")


def fit_to_camera(depth: np.ndarray, expected: Tuple[int, int], path: Optional[PathLike] = None
                  ) -> Tuple[np.ndarray, Optional[str]]:
    """Frames (T, H, W) in metres for a camera of size `expected` (H, W).

    A size exactly k times the camera's (k >= 2 in both directions: e.g. Kinect frames
    for a half-resolution model) is reduced by the minimum over k x k blocks (the
    nearest surface, ignoring `BACKGROUND` unless the whole block is empty), and the
    returned note says so. Anything else must match exactly.

    Raises:
        DepthFileError: a size that is neither the camera's nor an integer multiple.
    """
    T, H, W = depth.shape
    eh, ew = int(expected[0]), int(expected[1])
    if (H, W) == (eh, ew):
        return depth, None
    k = H // eh if eh else 0
    if k >= 2 and H == k * eh and W == k * ew:
        out = depth.reshape(T, eh, k, ew, k).min(axis=(2, 4)).astype(np.float32)
        name = f"{Path(path).name}: " if path is not None else ""
        return out, f"{name}{W}x{H} frames reduced by {k}x{k} block minimum to the camera's {ew}x{eh}"
    check_shape((H, W), (eh, ew), path)
    return depth, None


# --------------------------------------------------------------------------- foreground
def floor_mask(depth: np.ndarray, valid: np.ndarray, fx: float, fy: float, cx: float, cy: float,
               tol: float = 0.03, min_fraction: float = 0.1, max_tilt_deg: float = 40.0, iters: int = 1000,
               n_sample: int = 2000, seed: int = 0) -> np.ndarray:
    """Pixels on the floor: the largest near-horizontal plane of the point cloud (RANSAC).

    Planes through three random points of a subsample of the valid pixels, whose normal
    lies within `max_tilt_deg` of the camera's vertical (the y axis; a level or slightly
    tilted camera), are scored by their inliers (distance below `tol`); the best one is
    refitted to its inliers by least squares. It counts as a floor only when at least
    `min_fraction` of the valid pixels lie on it (a person alone has about 2 % of its
    points within 3 cm of any horizontal plane) and at most 2 % lie further than `3 tol`
    below it (a plane through a body has the legs below). Pixels within `tol` of the floor or below
    it (on the far side from the camera) are returned.

    Args:
        depth: (H, W) float32 metres. valid: (H, W) bool pixels with a measurement.
        fx, fy, cx, cy: intrinsics in pixels.
        tol: inlier distance, metres. min_fraction: share of the valid pixels a floor needs.
        max_tilt_deg: largest angle between the plane's normal and the y axis, degrees.
        iters: RANSAC samples. n_sample: points scored per sample. seed: the sampling (deterministic).

    Returns:
        (H, W) bool; all False when no floor was found.
    """
    H, W = depth.shape
    vs, us = np.nonzero(valid)
    out = np.zeros((H, W), bool)
    if vs.shape[0] < 50:
        return out
    z = depth[vs, us].astype(np.float64)
    P = np.stack([(us - cx) / fx * z, (vs - cy) / fy * z, z], 1)
    rng = np.random.default_rng(seed)
    S = P[rng.choice(P.shape[0], min(n_sample, P.shape[0]), replace=False)]
    tri = S[rng.integers(0, S.shape[0], (iters, 3))]  # (iters, 3 points, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    n = n * np.where(n[:, 1:2] < 0, -1.0, 1.0)  # normals point down (+y), away from the camera's up
    keep = n[:, 1] >= np.cos(np.deg2rad(max_tilt_deg))
    if not keep.any():
        return out
    n, p0 = n[keep], tri[ok][keep, 0]
    dist = np.abs(S @ n.T - (p0 * n).sum(1))  # (n_sample, planes)
    score = (dist < tol).sum(0)
    cos_max = np.cos(np.deg2rad(max_tilt_deg))
    # the best-supported candidates in turn (a box top or a plane through the body may beat
    # a small floor): the first that passes the floor tests
    for best in np.argsort(-score, kind="stable")[:10]:
        inl = S[dist[:, best] < tol]
        if inl.shape[0] < 3:
            break
        c = inl.mean(0)
        nb = np.linalg.svd(inl - c, full_matrices=False)[2][2]
        nb = nb if nb[1] >= 0 else -nb
        sd = (P - c) @ nb  # signed: > 0 below the floor
        # a floor carries min_fraction of the points and has (almost) nothing below it: a
        # plane through a body has its legs below
        if (np.abs(sd) < tol).sum() >= min_fraction * P.shape[0] and nb[1] >= cos_max \
                and (sd > 3 * tol).sum() <= 0.02 * P.shape[0]:
            on = sd > -tol
            out[vs[on], us[on]] = True
            return out
    return out


def extract_foreground(depth: np.ndarray, near: float = 0.5, far: float = 4.5,
                       background: Optional[np.ndarray] = None, margin: float = 0.05, jump: float = 0.1,
                       min_pixels: int = 300, body_depth: float = 0.8, fx: float = 365.5,
                       max_extent: float = 2.5, floor: bool = False, fy: Optional[float] = None,
                       cx: Optional[float] = None, cy: Optional[float] = None, join_rounds: int = 16,
                       grow_rounds: int = 3) -> Foreground:
    """The person in one frame.

    Without `background`: pixels with `near <= depth <= far`, cut at depth
    discontinuities larger than `jump` (so a wall or a table behind the person
    separates from it), the connected component that looks most like a person among
    those that could be one (3D extent at most `max_extent` metres wide and high and
    half that deep, which rules out walls and floors; tall and not box-shaped wins,
    see `_pick_person`; no person if none fits), then every other component within
    two pixels of the person, not larger than it, up to `body_depth` in front of its
    median depth or half that behind (an arm in front of the torso, a leg stepping
    back; not a box behind; up to `join_rounds` rounds: chains of pieces), and finally
    the surface grown into the pixels the cut removed (`_grow_surface`, up to
    `grow_rounds` rounds: a pixel joins when a person pixel at most two pixels away has a
    depth within `jump` of its own). The growth keeps what sensor noise scatters at
    silhouettes and thin parts, such as the jittered and dropped pixels of a hand reaching
    towards the camera, which the one-pixel rim added before lost (hand pixels in the mask
    80.1 -> 95.2 % on 60 noisy renders, `tools/eval_foreground_hands.py`). With `background` (an empty-scene frame, metres,
    `BACKGROUND` where empty): pixels in range that are nearer than the scene by
    more than `margin` (+1 % of the depth, sensor noise grows with distance) or
    where the scene has no reading, cleaned by a 3x3 opening, then the same
    component selection without the discontinuity cut. With `floor` (and no background
    frame), the floor plane is found and removed first (`floor_mask`: RANSAC on the point
    cloud), so that the feet do not join the person to the floor.

    Args:
        depth: (H, W) float32 metres, `BACKGROUND` where empty.
        near, far: valid depth range, metres.
        background: optional (H, W) empty-scene depth, metres.
        margin: background-subtraction margin, metres.
        jump: depth discontinuity that separates objects, metres.
        min_pixels: a smaller person counts as "no person".
        body_depth: depth extent within which touching components join the person, metres.
        fx: focal length in pixels (metric size of components).
        max_extent: largest plausible person extent, metres.
        floor: remove the floor plane first (no background frame only).
        fy, cx, cy: the other intrinsics for `floor` (fy = fx and the image centre if None).
        join_rounds: rounds of joining touching pieces. grow_rounds: rounds of surface growth.

    Returns:
        `Foreground`.
    """
    import cv2

    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    valid = np.isfinite(d) & (d >= near) & (d <= far)
    if background is not None:
        bg = np.asarray(background, dtype=np.float32)
        if bg.shape != d.shape:
            raise ValueError(f"background frame is {bg.shape[::-1]} (W x H), depth frames are {d.shape[::-1]}")
        bg_valid = np.isfinite(bg) & (bg >= near) & (bg < BACKGROUND * 0.5)
        mask = valid & (~bg_valid | (d < bg - (margin + 0.01 * d)))
        kernel = np.ones((3, 3), np.uint8)
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)
        cut = mask
    else:
        mask = valid
        if floor:
            H, W = d.shape
            mask = valid & ~floor_mask(d, valid, fx, fx if fy is None else fy, (W - 1) / 2 if cx is None else cx,
                                       (H - 1) / 2 if cy is None else cy)
            valid = mask
        dz = np.where(valid, d, np.float32(np.nan))
        edge = np.zeros_like(valid)
        with np.errstate(invalid="ignore"):
            for dy, dx in ((0, 1), (1, 0)):
                a = dz[: d.shape[0] - dy, : d.shape[1] - dx]
                b = dz[dy:, dx:]
                e = np.abs(a - b) > jump
                edge[: d.shape[0] - dy, : d.shape[1] - dx] |= e
                edge[dy:, dx:] |= e
        cut = mask & ~edge
    n, lab, stats, _ = cv2.connectedComponentsWithStats(cut.astype(np.uint8), connectivity=4)
    if n <= 1:
        empty = np.zeros_like(mask)
        return Foreground(np.full_like(d, BACKGROUND), empty, False, 0)
    main = _pick_person(lab, stats, d, fx, max_extent, min_pixels)
    if main == 0:
        return Foreground(np.full_like(d, BACKGROUND), np.zeros_like(mask), False, 0)
    person = lab == main
    zmed = float(np.median(d[person]))
    # join touching components at a similar depth (a few rounds: chains of pieces)
    medians = {}
    # the cut removes a pixel on each side of a discontinuity: pieces of one body lie 2 pixels apart
    reach = np.ones((5, 5), np.uint8)
    for _ in range(join_rounds):
        grown = cv2.dilate(person.astype(np.uint8), reach).astype(bool)
        touching = np.unique(lab[grown & cut & ~person])
        added = False
        for c in touching:
            if c == 0:
                continue
            if c not in medians:
                medians[c] = float(np.median(d[lab == c]))
            # a piece of the body: at its depth and not larger than what was found so far
            # (walls and furniture touching it are)
            # (walls and furniture touching it are); in front of it by up to body_depth (an arm
            # held out), behind it by up to half that (a leg stepping back; a box behind is further)
            dzc = medians[c] - zmed
            if -body_depth <= dzc <= 0.5 * body_depth and int(stats[c, cv2.CC_STAT_AREA]) <= int(person.sum()):
                person |= lab == c
                added = True
        if not added:
            break
    if background is None:
        person = _grow_surface(person, mask, d, jump, grow_rounds)
    n_px = int(person.sum())
    ok = n_px >= int(min_pixels)
    if not ok:
        person = np.zeros_like(person)
    return Foreground(np.where(person, d, np.float32(BACKGROUND)).astype(np.float32), person, ok, n_px)


def _grow_surface(person: np.ndarray, mask: np.ndarray, d: np.ndarray, jump: float, rounds: int) -> np.ndarray:
    """The person mask grown over depth-continuous pixels of `mask`.

    A pixel of `mask` joins when some person pixel within two pixels (the 5 x 5
    neighbourhood: a dropped pixel between two does not stop it) has a depth within
    `jump` of its own; `rounds` times at most. The test is local, so a wall or a box
    behind a silhouette (a step larger than `jump`) stays out, while the ragged band of
    a noisy silhouette, pieces split off by flying pixels and a hand's pixels between
    dropouts come back.

    Args:
        person: (H, W) bool. mask: (H, W) bool candidate pixels. d: (H, W) float32 metres.
        jump: largest depth step between a pixel and its person neighbour, metres.
        rounds: growth rounds (each reaches up to two pixels further).

    Returns:
        (H, W) bool, a superset of `person` within `person | mask`.
    """
    H, W = d.shape
    P = 2
    dp = np.pad(np.where(mask | person, d, np.float32(np.nan)), P, constant_values=np.nan)
    cand = mask & ~person
    out = person.copy()
    for _ in range(rounds):
        pp = np.pad(out, P)
        add = np.zeros_like(out)
        with np.errstate(invalid="ignore"):
            for dy in range(-P, P + 1):
                for dx in range(-P, P + 1):
                    if dy == 0 and dx == 0:
                        continue
                    nb = pp[P + dy: P + dy + H, P + dx: P + dx + W]
                    dz = dp[P + dy: P + dy + H, P + dx: P + dx + W]
                    add |= nb & (np.abs(dz - d) <= jump)
        add &= cand & ~out
        if not add.any():
            break
        out |= add
    return out


def _curvature_factor(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, flat: float = 0.02) -> float:
    """`min(1, rms / flat)^2` with rms the distance of the 3D points from their best plane.

    A wall, a floor remnant or a box face lies in a plane up to the sensor's noise (a few
    millimetres); a body is round (the torso's points lie 3-5 cm from their plane). At most
    2,000 points (evenly spaced) are fitted.
    """
    P = np.stack([xs, ys, zs], 1)
    if P.shape[0] > 2000:
        P = P[:: -(-P.shape[0] // 2000)]
    if P.shape[0] < 4:
        return 1.0
    sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
    rms = float(sv[-1]) / np.sqrt(P.shape[0])
    return min(1.0, rms / flat) ** 2


def _pick_person(lab: np.ndarray, stats: np.ndarray, d: np.ndarray, fx: float, max_extent: float,
                 min_pixels: int) -> int:
    """Label of the component that looks most like a person among those of person size; 0 if none
    is (a wall, or a person merged with the scene: no person rather than a wall's pose).

    The score is the metric area times the squared metric height times `1.1 - fill` (fill:
    the share of its bounding box the component covers) times `_curvature_factor`: tall, not
    box-shaped, not flat components win over furniture (a box fills its bounding box), over
    pieces of walls (flat; with sensor noise the person falls apart into pieces, and a strip
    of side wall, tall and not filling its box, beat them in 28 of 60 noisy rooms) and over
    small pieces.
    """
    import cv2

    best, best_area = 0, -1.0
    for c in range(1, stats.shape[0]):
        n = int(stats[c, cv2.CC_STAT_AREA])
        if n < min_pixels // 4:  # a far person may be cut into pieces; they are joined afterwards
            continue
        vs, us = np.nonzero(lab == c)
        zs = d[vs, us].astype(np.float64)
        z = float(np.median(zs))
        # metric extent of the 3D points (2-98 % ranges: a few stray pixels do not count)
        xs, ys = (us - 0.5 * lab.shape[1]) / fx * zs, (vs - 0.5 * lab.shape[0]) / fx * zs
        w, h, dz = (float(np.subtract(*np.percentile(a, [98, 2]))) for a in (xs, ys, zs))
        fill = n / max(int(stats[c, cv2.CC_STAT_WIDTH]) * int(stats[c, cv2.CC_STAT_HEIGHT]), 1)
        score = n * z * z * h * h * (1.1 - fill) * _curvature_factor(xs, ys, zs)
        if w <= max_extent and h <= max_extent and dz <= 0.5 * max_extent and score > best_area:
            best, best_area = c, score
    return best
