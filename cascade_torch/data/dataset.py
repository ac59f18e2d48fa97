"""The on-disk depth dataset: a compact, memory-mapped format, its writer and its reader.

A dataset is one folder (format version 1):

| file | content |
|---|---|
| `depth.u16` | flat little-endian uint16: each frame's foreground pixels in raster order, millimetres (0 = no reading) |
| `labels.u8` | flat uint8: the same pixels' body-part labels |
| `mask.u8` | flat bytes: each frame's foreground mask over its bounding box, `np.packbits` (big bit order), rows of the box, padded to whole bytes per frame |
| `bbox.npy` | (N, 4) int32 `y0, x0, h, w` of each frame's foreground bounding box (h = w = 0 when empty) |
| `value_offsets.npy` | (N + 1,) int64 element offsets of each frame in `depth.u16` / `labels.u8` |
| `mask_offsets.npy` | (N + 1,) int64 byte offsets of each frame in `mask.u8` |
| `q.npy`, `bones.npy`, `joints.npy` | (N, 38), (N, n_bones), (N, J, 3) float32: pose q*, body shape, 3D joints (camera frame) |
| `clip.npy`, `frame.npy`, `view.npy` | (N,) int32 clip index (line of `clips.txt`), frame in the clip at 30 fps, view number |
| `clips.txt` | one clip id per line |
| `split_clip.npy`, `split_random_frame.npy` | (N,) uint8 split code per frame (0 train, 1 val, 2 test) for the two protocols |
| `camera.npy` | float64 `width, height, fx, fy, cx, cy, near, far` |
| `tpose_depth.u16`, `tpose_labels.u8`, `tpose_mask.u8`, `tpose_bbox.npy`, `tpose_value_offsets.npy`, `tpose_mask_offsets.npy`, `tpose_q.npy` | the T-pose calibration frames (one per body, same encoding as the frames) and their poses; absent in datasets built before them |
| `body.npy` | (N,) int32 each frame's calibration frame (its body); with the `tpose_` files |
| `config.yaml` | the resolved build config |
| `manifest.json` | format, version, counts, split summary, build statistics; written last |

The manifest's `calibration` entry (frames, bodies) says that the calibration frames are
there; a dataset without it loads as before and says so (`DepthDataset.has_calibration`).

Foreground = a depth reading or a body label; storing only those pixels (about
3 bytes each plus 1 bit per box pixel) keeps a 512 x 424 frame near 40 KB.
The writer builds everything in `<name>.partial-<pid>` beside the destination
and renames it when `finish()` has written the manifest; on an exception it
deletes the partial folder. The reader accepts only folders with a manifest
and no `.partial` in their name, so an interrupted build leaves nothing it
reads. Two split protocols: "clip" (whole clips go to train, val or test: the
honest one) and "random_frame" (frames shuffled regardless of clip, the
paper's protocol; neighbouring frames of a clip are nearly identical, so it
measures memory rather than generalisation).
"""

from __future__ import annotations

import json
import mmap
import os
import shutil
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from .. import BACKGROUND
from ..io.atomic import PathLike, clean_stale, file_sha256
from ..io.integrity import sampled_sha256

__all__ = [
    "DatasetError",
    "DatasetWriter",
    "DepthDataset",
    "FORMAT",
    "TPOSE_PREFIX",
    "VERSION",
    "SPLITS",
    "PROTOCOLS",
    "clip_split",
    "decode_frames",
    "drop_pages",
    "encode_frames",
    "random_frame_split",
]

FORMAT = "cascade_torch.depth_dataset"
VERSION = 1
MANIFEST = "manifest.json"
PARTIAL = ".partial"
SPLITS = ("train", "val", "test")
PROTOCOLS = ("clip", "random_frame")
MAX_MM = 65535


class DatasetError(ValueError):
    """A folder is not a complete, readable dataset of this format (the message says why)."""


# ------------------------------------------------------------------ codec


def encode_frames(depth: Tensor, labels: Tensor) -> Dict[str, Any]:
    """Compact encoding of a batch of frames.

    Args:
        depth: (B, H, W) float32 metres, `BACKGROUND` (or >= 65.535 m) where nothing.
        labels: (B, H, W) uint8 body-part labels, 0 = background.

    Returns:
        dict with `bbox` (B, 4) int32 (y0, x0, h, w), `counts` (B,) int64
        foreground pixels, `values` (sum counts,) uint16 millimetres, `labels`
        (sum counts,) uint8, `masks` list of B packed masks (uint8 arrays).
    """
    if depth.dim() != 3 or labels.shape != depth.shape:
        raise ValueError(f"depth and labels must both be (B, H, W), got {list(depth.shape)} and {list(labels.shape)}")
    d = depth.detach().cpu().to(torch.float32)
    lab = labels.detach().cpu().to(torch.uint8)
    B, H, W = d.shape
    lim = MAX_MM / 1000.0 + 0.0005
    # Bounding boxes from row/column reductions (cheap), exact masks only inside them.
    # Readings beyond the uint16 mm range (BACKGROUND) or <= 0 are "no reading".
    rows = ((d.amin(2) < lim) | (lab.amax(2) > 0)).numpy()  # (B, H)
    cols = ((d.amin(1) < lim) | (lab.amax(1) > 0)).numpy()  # (B, W)
    has = rows.any(1)
    y0 = np.where(has, rows.argmax(1), 0)
    y1 = np.where(has, H - rows[:, ::-1].argmax(1), 0)
    x0 = np.where(has, cols.argmax(1), 0)
    x1 = np.where(has, W - cols[:, ::-1].argmax(1), 0)
    bbox = np.stack([y0, x0, y1 - y0, x1 - x0], 1).astype(np.int32)
    dn, ln = d.numpy(), lab.numpy()
    values, labs, masks, counts = [], [], [], np.zeros(B, dtype=np.int64)
    # Per frame, only the bounding box is touched (a few percent of the image).
    for b in range(B):
        dc = dn[b, y0[b]:y1[b], x0[b]:x1[b]]
        lc = ln[b, y0[b]:y1[b], x0[b]:x1[b]]
        m = (dc < lim) | (lc > 0)
        v = dc[m]
        # No reading (beyond range, <= 0) stores 0; readings round to the nearest millimetre.
        mm = np.clip(np.rint(v * np.float32(1000.0)), 0, MAX_MM).astype(np.uint16)
        mm[(v >= lim) | (v <= 0)] = 0
        values.append(mm)
        labs.append(lc[m])
        masks.append(np.packbits(m))
        counts[b] = mm.shape[0]
    return {"bbox": bbox, "counts": counts,
            "values": np.concatenate(values) if B else np.zeros(0, np.uint16),
            "labels": np.concatenate(labs) if B else np.zeros(0, np.uint8), "masks": masks}


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + n) for each (s, n), without a Python loop."""
    lengths = lengths.astype(np.int64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    excl = np.cumsum(lengths) - lengths
    return np.repeat(starts.astype(np.int64) - excl, lengths) + np.arange(total, dtype=np.int64)


def decode_frames(bbox: np.ndarray, mask_bytes: np.ndarray, mask_len: np.ndarray, values: np.ndarray,
                  labels: np.ndarray, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Images from the compact encoding, vectorised over the batch.

    Args:
        bbox: (B, 4) int (y0, x0, h, w).
        mask_bytes: concatenated packed masks of the B frames, uint8.
        mask_len: (B,) bytes of each frame's mask.
        values: concatenated foreground depths (uint16 mm) of the B frames.
        labels: concatenated foreground labels (uint8).
        height, width: image size.

    Returns:
        depth (B, H, W) float32 metres with `BACKGROUND` where nothing; labels (B, H, W) uint8.
    """
    B = bbox.shape[0]
    hw = (bbox[:, 2].astype(np.int64) * bbox[:, 3].astype(np.int64))
    bits = np.unpackbits(mask_bytes)
    bit_start = 8 * (np.cumsum(mask_len) - mask_len)
    sel = bits[_ranges(bit_start, hw)]
    on = np.flatnonzero(sel)
    frame = np.repeat(np.arange(B, dtype=np.int64), hw)[on]
    local = on - (np.cumsum(hw) - hw)[frame]
    w = bbox[frame, 3].astype(np.int64)
    yy = bbox[frame, 0].astype(np.int64) + local // w
    xx = bbox[frame, 1].astype(np.int64) + local % w
    flat = (frame * height + yy) * width + xx
    if flat.shape[0] != values.shape[0]:
        raise DatasetError(f"masks mark {flat.shape[0]} foreground pixels but {values.shape[0]} values were read")
    depth = np.full(B * height * width, BACKGROUND, dtype=np.float32)
    v = values.astype(np.float32) / 1000.0
    depth[flat] = np.where(values > 0, v, np.float32(BACKGROUND))
    lab = np.zeros(B * height * width, dtype=np.uint8)
    lab[flat] = labels
    return (torch.from_numpy(depth.reshape(B, height, width)), torch.from_numpy(lab.reshape(B, height, width)))


def drop_pages(a: np.ndarray, start: np.ndarray, stop: np.ndarray) -> None:
    """Hand back the pages of a read-only memory-mapped file that elements [start, stop) touched.

    Reading a frame through `np.memmap` leaves its pages mapped into the process, where they
    count as its resident memory until the mapping closes: 17.5 KB a training frame (depth
    and masks) once a split's crops were decoded, 2.8 GB for the 159 K frames of
    `+exp=depth15`. `MADV_DONTNEED` on a read-only shared mapping only unmaps them; the
    kernel keeps them in its page cache while it has room, and a later read maps them again
    with the same bytes. Anything that is not a file mapping (an in-memory array, a
    platform without `madvise`) is left alone.

    Args:
        a: a 1-D array, `np.memmap` of a whole file (offset 0) or not.
        start, stop: element positions (any shape); the span from the least start to the
            greatest stop is released.
    """
    mm = getattr(a, "_mmap", None)
    if mm is None or not hasattr(mm, "madvise") or not hasattr(mmap, "MADV_DONTNEED") or np.size(start) == 0:
        return
    isz = a.itemsize
    lo = int(np.min(start)) * isz // mmap.PAGESIZE * mmap.PAGESIZE
    hi = min(len(mm), -(-int(np.max(stop)) * isz // mmap.PAGESIZE) * mmap.PAGESIZE)
    if hi > lo:
        mm.madvise(mmap.MADV_DONTNEED, lo, hi - lo)


# ------------------------------------------------------------------ splits


def clip_split(frames_per_clip: Sequence[int], fractions: Sequence[float], seed: int) -> np.ndarray:
    """Assign whole clips to train / val / test so that frame counts follow `fractions`.

    Clips are taken in a seeded random order and each goes to the split in whose
    share of the cumulative frame count its middle falls. A split with a
    positive fraction that got no clip takes the smallest clip of the largest
    split (when there are at least as many clips as such splits).

    Args:
        frames_per_clip: (C,) frames of each clip.
        fractions: (3,) train, val, test fractions, >= 0, summing to > 0.
        seed: order seed.

    Returns:
        (C,) uint8 split code per clip.
    """
    n = np.asarray(frames_per_clip, dtype=np.float64)
    f = np.asarray(fractions, dtype=np.float64)
    if f.shape != (3,) or (f < 0).any() or f.sum() <= 0:
        raise ValueError(f"split fractions must be three numbers >= 0 with a positive sum, got {list(fractions)}")
    f = f / f.sum()
    C = n.shape[0]
    out = np.zeros(C, dtype=np.uint8)
    if C == 0:
        return out
    order = np.random.default_rng(seed).permutation(C)
    total = max(n.sum(), 1.0)
    mid = (np.cumsum(n[order]) - n[order] / 2.0) / total
    edges = np.cumsum(f)[:2]
    out[order] = np.searchsorted(edges, mid, side="right").clip(0, 2).astype(np.uint8)
    for s in range(3):
        if f[s] > 0 and not (out == s).any():
            counts = np.bincount(out, minlength=3)
            big = int(np.argmax(counts))
            if counts[big] <= 1:
                continue
            members = np.flatnonzero(out == big)
            out[members[np.argmin(n[members])]] = s
    return out


def random_frame_split(n_frames: int, fractions: Sequence[float], seed: int) -> np.ndarray:
    """The paper's protocol: frames shuffled and cut by `fractions`, ignoring clips.

    Returns:
        (n_frames,) uint8 split code per frame.
    """
    f = np.asarray(fractions, dtype=np.float64)
    if f.shape != (3,) or (f < 0).any() or f.sum() <= 0:
        raise ValueError(f"split fractions must be three numbers >= 0 with a positive sum, got {list(fractions)}")
    f = f / f.sum()
    perm = np.random.default_rng(seed).permutation(n_frames)
    cut = np.round(np.cumsum(f)[:2] * n_frames).astype(np.int64)
    out = np.empty(n_frames, dtype=np.uint8)
    out[perm[: cut[0]]] = 0
    out[perm[cut[0]: cut[1]]] = 1
    out[perm[cut[1]:]] = 2
    return out


# ------------------------------------------------------------------ writer


def _is_dataset(path: Path) -> bool:
    return (path / MANIFEST).is_file()


VERIFY_LEVELS = ("none", "quick", "full")
"""How much of a dataset is checked on open: nothing; sizes and a sampled hash of every
data file (about 1 MiB read per file); the SHA-256 of every byte."""


def file_checksums(folder: Path) -> Dict[str, Dict[str, Any]]:
    """Size, SHA-256 and sampled SHA-256 of every data file in a dataset folder (not the manifest).

    The digests depend on the bytes only, so the same config and seed give the same manifest.
    """
    out: Dict[str, Dict[str, Any]] = {}
    for f in sorted(folder.iterdir()):
        if f.is_file() and f.name != MANIFEST and not f.name.endswith(".tmp"):
            out[f.name] = {"bytes": f.stat().st_size, "sha256": file_sha256(f), "sampled_sha256": sampled_sha256(f)}
    return out


def verify_files(path: PathLike, manifest: Mapping[str, Any], level: str = "quick") -> None:
    """Compare a dataset folder's data files with the checksums of its manifest.

    Args:
        path: the dataset folder.
        manifest: its parsed manifest; one written before checksums existed (no
            "files" entry) is accepted unchecked.
        level: one of `VERIFY_LEVELS`.

    Raises:
        DatasetError: a file is missing, has another size (truncated), or its content
            does not match (damaged), naming the file; or `level` is unknown.
    """
    if level not in VERIFY_LEVELS:
        raise DatasetError(f"verify must be one of {list(VERIFY_LEVELS)}, got {level!r}")
    files = manifest.get("files")
    if level == "none" or not isinstance(files, Mapping):
        return
    p = Path(path)
    for name, want in sorted(files.items()):
        f = p / name
        if not f.is_file():
            raise DatasetError(f"{p} is damaged: {name} is missing (listed in its {MANIFEST})")
        size = f.stat().st_size
        if size != want.get("bytes"):
            raise DatasetError(f"{p} is damaged: {name} has {size} bytes, its {MANIFEST} says {want.get('bytes')} "
                               f"(truncated or overwritten)")
        key, digest = ("sha256", file_sha256) if level == "full" else ("sampled_sha256", sampled_sha256)
        if want.get(key) is not None and digest(f) != want[key]:
            raise DatasetError(f"{p} is damaged: checksum mismatch of {name} ({key} differs from its {MANIFEST}"
                               f"{'' if level == 'full' else '; quick check of sampled blocks'})")


TPOSE_PREFIX = "tpose_"
"""File-name prefix of the calibration frames' stream (`tpose_depth.u16`, `tpose_bbox.npy`, ...)."""


class _StreamWriter:
    """One stream of encoded frames: `<prefix>depth.u16`, `labels.u8`, `mask.u8` and, at
    `finish`, the arrays `<prefix>bbox`, `value_offsets`, `mask_offsets`."""

    def __init__(self, folder: Path, prefix: str, height: int, width: int) -> None:
        self.prefix, self.height, self.width = prefix, height, width
        self.depth = open(folder / f"{prefix}depth.u16", "wb")
        self.labels = open(folder / f"{prefix}labels.u8", "wb")
        self.mask = open(folder / f"{prefix}mask.u8", "wb")
        self.bbox: List[np.ndarray] = []
        self.counts: List[np.ndarray] = []
        self.mask_len: List[int] = []
        self.n = 0

    def write(self, enc: Mapping[str, Any]) -> int:
        """Append the frames of one `encode_frames` result; returns how many."""
        B = int(enc["bbox"].shape[0])
        bb = enc["bbox"]
        if B and (bb[:, 0].min() < 0 or (bb[:, 0] + bb[:, 2]).max() > self.height
                  or bb[:, 1].min() < 0 or (bb[:, 1] + bb[:, 3]).max() > self.width):
            raise ValueError(f"bounding boxes exceed the {self.height} x {self.width} image")
        self.depth.write(enc["values"].astype("<u2").tobytes())
        self.labels.write(enc["labels"].tobytes())
        for m in enc["masks"]:
            self.mask.write(m.tobytes())
            self.mask_len.append(int(m.shape[0]))
        self.bbox.append(enc["bbox"])
        self.counts.append(enc["counts"])
        self.n += B
        return B

    def close(self) -> None:
        for f in (self.depth, self.labels, self.mask):
            if not f.closed:
                f.close()

    def finish(self) -> Dict[str, np.ndarray]:
        """Close the files; the stream's arrays by file stem."""
        self.close()
        counts = np.concatenate(self.counts) if self.counts else np.zeros(0, np.int64)
        mask_len = np.asarray(self.mask_len, dtype=np.int64)
        p = self.prefix
        return {f"{p}bbox": np.concatenate(self.bbox) if self.bbox else np.zeros((0, 4), np.int32),
                f"{p}value_offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                f"{p}mask_offsets": np.concatenate([[0], np.cumsum(mask_len)]).astype(np.int64)}


class DatasetWriter:
    """Streams batches of rendered frames into a partial folder and publishes it atomically.

    Use as a context manager: an exception inside the block deletes the partial
    folder. `finish()` writes the per-frame arrays, the splits, the config and,
    last, the manifest, then renames the folder to `path` (replacing an older
    dataset there; refusing to replace anything else).

    Args:
        path: destination folder.
        camera: the camera the frames were rendered with (`to_dict()` or the 8 numbers).
        n_dof, n_joints, n_bones: per-frame array widths.
    """

    def __init__(self, path: PathLike, camera: Mapping[str, float], n_dof: int = 38, n_joints: int = 24,
                 n_bones: int = 24) -> None:
        self.path = Path(path)
        if self.path.exists() and not (self.path.is_dir() and (_is_dataset(self.path) or not any(self.path.iterdir()))):
            raise FileExistsError(f"output {self.path} exists and is not a dataset of this format; "
                                  f"refusing to replace it (choose another data.output)")
        self.camera = {k: float(camera[k]) for k in ("width", "height", "fx", "fy", "cx", "cy", "near", "far")}
        self.height, self.width = int(self.camera["height"]), int(self.camera["width"])
        self.path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale(self.path.parent, self.path.name)  # partial folders of builds that were killed
        self.tmp = self.path.parent / f"{self.path.name}{PARTIAL}-{os.getpid()}"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir()
        self._frames = _StreamWriter(self.tmp, "", self.height, self.width)
        # T-pose calibration frames, one per body (opened on the first `add_calibration`)
        self._tpose: Optional[_StreamWriter] = None
        self._tpose_q: List[np.ndarray] = []
        self._body: List[np.ndarray] = []
        self._arrays: Dict[str, List[np.ndarray]] = {k: [] for k in ("q", "bones", "joints", "clip", "frame", "view")}
        self._dims = {"q": (n_dof,), "bones": (n_bones,), "joints": (n_joints, 3)}
        self.n_frames = 0
        self.done = False

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self.done:
            self.abort()

    def abort(self) -> None:
        """Close and delete the partial folder."""
        for st in (self._frames, self._tpose):
            if st is not None:
                st.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def add(self, depth: Tensor, labels: Tensor, q: Tensor, bones: Tensor, joints: Tensor,
            clip: Tensor, frame: Tensor, view: Tensor) -> None:
        """Append B frames.

        Args:
            depth: (B, H, W) float32 metres. labels: (B, H, W) uint8.
            q: (B, 38). bones: (B, n_bones). joints: (B, J, 3).
            clip, frame, view: (B,) integers.
        """
        if tuple(depth.shape[1:]) != (self.height, self.width):
            raise ValueError(f"frames must be ({self.height}, {self.width}), got {list(depth.shape[1:])}")
        self.add_encoded(encode_frames(depth, labels), q, bones, joints, clip, frame, view)

    def add_encoded(self, enc: Mapping[str, Any], q: Tensor, bones: Tensor, joints: Tensor,
                    clip: Tensor, frame: Tensor, view: Tensor) -> None:
        """Append B frames already encoded by `encode_frames` (e.g. in a worker process)."""
        B = self._frames.write(enc)
        for name, x, dt in (("q", q, np.float32), ("bones", bones, np.float32), ("joints", joints, np.float32),
                            ("clip", clip, np.int32), ("frame", frame, np.int32), ("view", view, np.int32)):
            a = torch.as_tensor(x).detach().cpu().numpy().astype(dt)
            if name in self._dims and a.shape != (B,) + self._dims[name]:
                raise ValueError(f"{name} must have shape {[B, *self._dims[name]]}, got {list(a.shape)}")
            if name not in self._dims and a.shape != (B,):
                raise ValueError(f"{name} must have shape [{B}], got {list(a.shape)}")
            self._arrays[name].append(a)
        self.n_frames += B

    def add_calibration(self, enc: Mapping[str, Any], q: Tensor, body: Optional[Tensor] = None) -> None:
        """Append T-pose calibration frames of the bodies of the frames added last.

        Every body of a dataset gets one calibration frame (the paper's subject
        calibration, §3): the person in a T-pose, rendered with that body. `body` gives,
        for each of the last `len(body)` frames added, the index of its calibration
        frame; None: the B calibration frames belong to the last B frames, in order
        (every frame its own body, as `data.build` renders).

        Args:
            enc: B T-pose frames encoded by `encode_frames`.
            q: (B, 38) their poses.
            body: optional (M,) int calibration index of each of the last M frames.

        Raises:
            ValueError: shapes that do not match, or more frames claimed than were added.
        """
        if self._tpose is None:
            self._tpose = _StreamWriter(self.tmp, TPOSE_PREFIX, self.height, self.width)
        start = self._tpose.n
        B = self._tpose.write(enc)
        a = torch.as_tensor(q).detach().cpu().numpy().astype(np.float32)
        if a.shape != (B,) + self._dims["q"]:
            raise ValueError(f"q must have shape {[B, *self._dims['q']]}, got {list(a.shape)}")
        self._tpose_q.append(a)
        idx = (np.arange(start, start + B, dtype=np.int32) if body is None
               else torch.as_tensor(body).detach().cpu().numpy().astype(np.int32).reshape(-1))
        done = sum(x.shape[0] for x in self._body)
        if idx.shape[0] > self.n_frames - done:
            raise ValueError(f"calibration indices for {idx.shape[0]} frames, but only {self.n_frames - done} "
                             f"frames have none yet")
        if idx.shape[0] and (idx.min() < 0 or idx.max() >= self._tpose.n):
            raise ValueError(f"body indices must be in [0, {self._tpose.n}), got [{idx.min()}, {idx.max()}]")
        self._body.append(idx)

    def finish(self, clip_ids: Sequence[str], fractions: Sequence[float], seed: int,
               config_yaml: str = "", manifest_extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
        """Write the remaining files and the manifest, then publish the folder at `path`.

        Args:
            clip_ids: one id per clip index used in `clip`.
            fractions: train, val, test fractions for both split protocols.
            seed: seed of the splits.
            config_yaml: the resolved config to store.
            manifest_extra: more (JSON-serialisable) entries for the manifest.

        Returns:
            The manifest as written.
        """
        t = self.tmp
        N = self.n_frames
        cat = lambda k, shape, dt: (np.concatenate(self._arrays[k]) if self._arrays[k]  # noqa: E731
                                    else np.zeros((0,) + shape, dtype=dt))
        arrays = {
            "q": cat("q", self._dims["q"], np.float32), "bones": cat("bones", self._dims["bones"], np.float32),
            "joints": cat("joints", self._dims["joints"], np.float32), "clip": cat("clip", (), np.int32),
            "frame": cat("frame", (), np.int32), "view": cat("view", (), np.int32),
        }
        arrays.update(self._frames.finish())
        calibration: Optional[Dict[str, Any]] = None
        if self._tpose is not None:
            n_body = sum(x.shape[0] for x in self._body)
            if n_body != N:
                raise ValueError(f"{N} frames but calibration indices for {n_body}: every frame needs its body")
            arrays.update(self._tpose.finish())
            arrays[TPOSE_PREFIX + "q"] = np.concatenate(self._tpose_q)
            arrays["body"] = np.concatenate(self._body) if N else np.zeros(0, np.int32)
            calibration = {"frames": int(self._tpose.n), "bodies": int(np.unique(arrays["body"]).shape[0]),
                           "pose": "t_pose"}
        clip = arrays["clip"]
        n_clips = len(clip_ids)
        if N and (clip.min() < 0 or clip.max() >= n_clips):
            raise ValueError(f"clip indices must be in [0, {n_clips}), got range [{clip.min()}, {clip.max()}]")
        per_clip = np.bincount(clip, minlength=n_clips) if N else np.zeros(n_clips, np.int64)
        clip_code = clip_split(per_clip, fractions, seed)
        arrays["split_clip"] = clip_code[clip] if N else np.zeros(0, np.uint8)
        arrays["split_random_frame"] = random_frame_split(N, fractions, seed)
        cam = self.camera
        arrays["camera"] = np.array([cam[k] for k in ("width", "height", "fx", "fy", "cx", "cy", "near", "far")],
                                    dtype=np.float64)
        for name, a in arrays.items():
            np.save(t / f"{name}.npy", a, allow_pickle=False)
        (t / "clips.txt").write_text("".join(f"{c}\n" for c in clip_ids), encoding="utf-8")
        (t / "config.yaml").write_text(config_yaml, encoding="utf-8")
        splits: Dict[str, Any] = {}
        for proto, codes in (("clip", arrays["split_clip"]), ("random_frame", arrays["split_random_frame"])):
            splits[proto] = {}
            for s, name in enumerate(SPLITS):
                sel = codes == s
                splits[proto][name] = {"frames": int(sel.sum()), "clips": int(np.unique(clip[sel]).shape[0])}
        splits["clip_ids"] = {name: [clip_ids[c] for c in np.flatnonzero(clip_code == s) if per_clip[c] > 0]
                              for s, name in enumerate(SPLITS)}
        data_bytes = sum(f.stat().st_size for f in t.iterdir() if f.is_file())
        manifest: Dict[str, Any] = {
            "format": FORMAT, "version": VERSION, "n_frames": N, "n_clips": n_clips,
            "height": self.height, "width": self.width, "camera": cam,
            "fractions": [float(x) for x in fractions], "split_seed": int(seed), "splits": splits,
            "bytes": data_bytes, "bytes_per_frame": data_bytes / max(N, 1),
            "files": file_checksums(t),
        }
        if calibration is not None:
            manifest["calibration"] = calibration
        if manifest_extra:
            manifest.update(manifest_extra)
        tmp_manifest = t / (MANIFEST + ".tmp")
        tmp_manifest.write_text(json.dumps(manifest, indent=1), encoding="utf-8")
        os.replace(tmp_manifest, t / MANIFEST)
        self._publish()
        self.done = True
        return manifest

    def _publish(self) -> None:
        old = None
        if self.path.exists():
            old = self.path.parent / f"{self.path.name}.old-{os.getpid()}"
            os.replace(self.path, old)
        os.replace(self.tmp, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------ reader


class DepthDataset(torch.utils.data.Dataset):
    """A finished dataset folder, memory mapped, restricted to one split.

    Args:
        path: the dataset folder.
        split: "train", "val", "test" or "all".
        protocol: "clip" (whole clips held out: measures generalisation) or
            "random_frame" (the paper's split of shuffled frames: neighbouring
            frames of a clip land on both sides, so it measures memory).
        verify: checksums compared on open, one of `VERIFY_LEVELS` (default "quick":
            sizes and sampled blocks; "full": every byte).

    Attributes:
        camera: the `Camera` the frames were rendered with.
        indices: (N,) int64 frame numbers of this split in the folder.
        clip_ids: all clip ids of the folder (index = `clip` values).
        manifest: the parsed manifest.

    Raises:
        FileNotFoundError: `path` does not exist.
        DatasetError: not a finished dataset of this format (no manifest, a
            partial build, another version, missing or truncated files, a file whose
            content does not match the checksum in the manifest).
        ValueError: unknown split or protocol.
    """

    def __init__(self, path: PathLike, split: str = "train", protocol: str = "clip", verify: str = "quick") -> None:
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"dataset folder does not exist: {p}")
        if not p.is_dir():
            raise DatasetError(f"dataset path is not a folder: {p}")
        if PARTIAL in p.name:
            raise DatasetError(f"{p} is the partial output of an unfinished build, not a dataset")
        if not _is_dataset(p):
            raise DatasetError(f"{p} is not a finished dataset: no {MANIFEST} (written last by the builder; "
                               f"a build that stopped early leaves none)")
        if split not in SPLITS + ("all",):
            raise ValueError(f"split must be one of {list(SPLITS) + ['all']}, got {split!r}")
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {list(PROTOCOLS)}, got {protocol!r}")
        try:
            m = json.loads((p / MANIFEST).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{p / MANIFEST} cannot be read: {exc}") from exc
        if not isinstance(m, dict) or m.get("format") != FORMAT or m.get("version") != VERSION:
            m = m if isinstance(m, dict) else {}
            raise DatasetError(f"{p}: format {m.get('format')!r} version {m.get('version')!r}, "
                               f"expected {FORMAT!r} version {VERSION}")
        verify_files(p, m, verify)
        self.path, self.split, self.protocol, self.manifest = p, split, protocol, m
        N = int(m["n_frames"])
        self.height, self.width = int(m["height"]), int(m["width"])

        def load(name: str) -> np.ndarray:
            f = p / f"{name}.npy"
            if not f.is_file():
                raise DatasetError(f"{p}: missing {f.name}")
            try:
                a = np.load(f, mmap_mode="r", allow_pickle=False)
            except ValueError as exc:
                raise DatasetError(f"{f} cannot be read: {exc}") from exc
            return a

        self._bbox = load("bbox")
        self._voff = load("value_offsets")
        self._moff = load("mask_offsets")
        self._q, self._bones, self._joints = load("q"), load("bones"), load("joints")
        self._clip, self._frame, self._view = load("clip"), load("frame"), load("view")
        codes = load(f"split_{protocol}")
        for name, a in (("bbox", self._bbox), ("q", self._q), ("clip", self._clip), (f"split_{protocol}", codes)):
            if a.shape[0] != N:
                raise DatasetError(f"{p}: {name}.npy has {a.shape[0]} rows, manifest says {N} frames")
        if self._voff.shape[0] != N + 1 or self._moff.shape[0] != N + 1:
            raise DatasetError(f"{p}: offset tables must have {N + 1} entries")

        def raw(name: str, dtype: Any, n: int) -> np.ndarray:
            f = p / name
            size = f.stat().st_size if f.is_file() else -1
            itemsize = np.dtype(dtype).itemsize
            if size != n * itemsize:
                raise DatasetError(f"{f}: {size} bytes, expected {n * itemsize} (missing or truncated)")
            if n == 0:
                return np.zeros(0, dtype=dtype)
            return np.memmap(f, dtype=dtype, mode="r", shape=(n,))

        self._depth = raw("depth.u16", np.dtype("<u2"), int(self._voff[-1]))
        self._labels = raw("labels.u8", np.uint8, int(self._voff[-1]))
        self._mask = raw("mask.u8", np.uint8, int(self._moff[-1]))
        # T-pose calibration frames (datasets built before they existed have none)
        self.has_calibration = isinstance(m.get("calibration"), dict)
        if self.has_calibration:
            tp = TPOSE_PREFIX
            K = int(m["calibration"]["frames"])
            self._t_bbox, self._t_q = load(tp + "bbox"), load(tp + "q")
            self._t_voff, self._t_moff = load(tp + "value_offsets"), load(tp + "mask_offsets")
            self._body = load("body")
            if self._body.shape != (N,):
                raise DatasetError(f"{p}: body.npy has shape {list(self._body.shape)}, expected [{N}]")
            for name, a, n in ((tp + "bbox", self._t_bbox, K), (tp + "q", self._t_q, K),
                               (tp + "value_offsets", self._t_voff, K + 1), (tp + "mask_offsets", self._t_moff, K + 1)):
                if a.shape[0] != n:
                    raise DatasetError(f"{p}: {name}.npy has {a.shape[0]} rows, expected {n} "
                                       f"({K} calibration frames in the manifest)")
            if N and (int(np.min(self._body)) < 0 or int(np.max(self._body)) >= K):
                raise DatasetError(f"{p}: body.npy indices must lie in [0, {K})")
            self._t_depth = raw(tp + "depth.u16", np.dtype("<u2"), int(self._t_voff[-1]))
            self._t_labels = raw(tp + "labels.u8", np.uint8, int(self._t_voff[-1]))
            self._t_mask = raw(tp + "mask.u8", np.uint8, int(self._t_moff[-1]))
        cam = load("camera")
        from ..camera.pinhole import Camera

        w, h, fx, fy, cx, cy, near, far = (float(x) for x in cam)
        self.camera = Camera(width=int(w), height=int(h), fx=fx, fy=fy, cx=cx, cy=cy, near=near, far=far)
        self.clip_ids: List[str] = (p / "clips.txt").read_text(encoding="utf-8").splitlines()
        all_codes = np.asarray(codes)
        self.indices = (np.arange(N, dtype=np.int64) if split == "all"
                        else np.flatnonzero(all_codes == SPLITS.index(split)).astype(np.int64))

    # ------------------------------------------------------------- whole arrays
    @property
    def q(self) -> Tensor:
        """(N, 38) float32 ground-truth poses of this split."""
        return torch.from_numpy(np.ascontiguousarray(self._q[self.indices]))

    @property
    def bones(self) -> Tensor:
        """(N, n_bones) float32 body shapes of this split."""
        return torch.from_numpy(np.ascontiguousarray(self._bones[self.indices]))

    @property
    def joints(self) -> Tensor:
        """(N, J, 3) float32 ground-truth joint positions (camera frame) of this split."""
        return torch.from_numpy(np.ascontiguousarray(self._joints[self.indices]))

    @property
    def clips(self) -> Tensor:
        """(N,) int64 clip index (into `clip_ids`) of each frame of this split."""
        return torch.from_numpy(np.asarray(self._clip[self.indices]).astype(np.int64))

    @property
    def frames(self) -> Tensor:
        """(N,) int64 frame number within the clip (30 fps) of each frame of this split."""
        return torch.from_numpy(np.asarray(self._frame[self.indices]).astype(np.int64))

    @property
    def views(self) -> Tensor:
        """(N,) int64 view number of each frame of this split (one rendering of a clip's poses:
        its own body and placement, so one view of a clip is one continuous sequence)."""
        return torch.from_numpy(np.asarray(self._view[self.indices]).astype(np.int64))

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def _rows(self, idx: Union[int, Sequence[int], np.ndarray, Tensor]) -> np.ndarray:
        i = np.asarray(idx.cpu().numpy() if isinstance(idx, Tensor) else idx, dtype=np.int64).reshape(-1)
        n = len(self)
        if ((i < -n) | (i >= n)).any():
            bad = i[(i < -n) | (i >= n)][0]
            raise IndexError(f"index {bad} out of range for a split of {n} frames")
        return self.indices[i % max(n, 1)]

    def batch(self, indices: Union[Sequence[int], np.ndarray, Tensor]) -> Dict[str, Tensor]:
        """Frames `indices` (positions in this split) decoded together.

        Returns:
            dict: `depth` (B, H, W) float32 metres (`BACKGROUND` where nothing),
            `labels` (B, H, W) uint8, `q` (B, 38), `bones` (B, n_bones),
            `joints` (B, J, 3) float32, `clip`, `frame`, `index` (B,) int64
            (`index` = frame number in the folder).
        """
        rows = self._rows(indices)
        depth, labels = self._decode(rows, self._bbox, self._voff, self._moff, self._depth, self._labels,
                                     self._mask)
        return {
            "depth": depth, "labels": labels,
            "q": torch.from_numpy(np.ascontiguousarray(self._q[rows])),
            "bones": torch.from_numpy(np.ascontiguousarray(self._bones[rows])),
            "joints": torch.from_numpy(np.ascontiguousarray(self._joints[rows])),
            "clip": torch.from_numpy(np.asarray(self._clip[rows]).astype(np.int64)),
            "frame": torch.from_numpy(np.asarray(self._frame[rows]).astype(np.int64)),
            "index": torch.from_numpy(rows.copy()),
        }

    def _decode(self, rows: np.ndarray, bbox: np.ndarray, voff: np.ndarray, moff: np.ndarray, values: np.ndarray,
                labels: np.ndarray, mask: np.ndarray) -> tuple[Tensor, Tensor]:
        vs, ve = voff[rows], voff[rows + 1]
        ms, me = moff[rows], moff[rows + 1]
        vidx = _ranges(vs, ve - vs)
        midx = _ranges(ms, me - ms)
        out = decode_frames(np.asarray(bbox[rows]), np.asarray(mask[midx]), me - ms, np.asarray(values[vidx]),
                            np.asarray(labels[vidx]), self.height, self.width)
        # the pages just read would otherwise stay in this process's resident memory
        for a, lo, hi in ((values, vs, ve), (labels, vs, ve), (mask, ms, me)):
            drop_pages(a, lo, hi)
        return out

    # ------------------------------------------------------------- calibration frames
    def _need_calibration(self) -> None:
        if not self.has_calibration:
            raise DatasetError(f"{self.path} has no T-pose calibration frames (built before they existed, or with "
                               f"data.calibration=false); build it again to calibrate its bodies")

    @property
    def bodies(self) -> Tensor:
        """(N,) int64 calibration frame (body) of each frame of this split.

        Raises:
            DatasetError: the dataset has no calibration frames (`has_calibration`).
        """
        self._need_calibration()
        return torch.from_numpy(np.asarray(self._body[self.indices]).astype(np.int64))

    def calibration_batch(self, bodies: Union[Sequence[int], np.ndarray, Tensor]) -> Dict[str, Tensor]:
        """The T-pose calibration frames of `bodies` (indices as in `bodies`), decoded together.

        Each is the body of its frames in a T-pose (arms sideways, a few degrees of
        jitter), rendered at the same camera height and distance, facing the camera
        within 15 degrees, with the same sensor model as the frames.

        Returns:
            dict: `depth` (K, H, W) float32 metres, `labels` (K, H, W) uint8, `q` (K, 38) float32.

        Raises:
            DatasetError: the dataset has no calibration frames. IndexError: a body out of range.
        """
        self._need_calibration()
        k = np.asarray(bodies.cpu().numpy() if isinstance(bodies, Tensor) else bodies, dtype=np.int64).reshape(-1)
        K = int(self._t_bbox.shape[0])
        if ((k < 0) | (k >= K)).any():
            raise IndexError(f"calibration frame {int(k[(k < 0) | (k >= K)][0])} out of range for {K} frames")
        depth, labels = self._decode(k, self._t_bbox, self._t_voff, self._t_moff, self._t_depth, self._t_labels,
                                     self._t_mask)
        return {"depth": depth, "labels": labels, "q": torch.from_numpy(np.ascontiguousarray(self._t_q[k]))}

    def foreground_crops(self, indices: Optional[Union[Sequence[int], np.ndarray, Tensor]] = None,
                         chunk: int = 4096) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frames `indices` (positions in this split; all if None) as dense foreground crops.

        The folder stores only foreground pixels plus a packed mask per bounding box;
        random access to pixels (probe features) needs each box expanded once into a
        dense crop, about 2 bytes per box pixel, with 0 where the box holds background.
        This is the layout `data.compact.CompactDepth` reads.

        Args:
            indices: positions in the split, in order; all frames if None.
            chunk: frames decoded per numpy pass (bounds the temporaries).

        Returns:
            flat: (T,) uint16 millimetres, the crops back to back (row-major each).
            offsets: (B,) int64 start of each crop in `flat`.
            boxes: (B, 4) int64 (x0, y0, w, h) of each crop.
        """
        sel = np.arange(len(self), dtype=np.int64) if indices is None else np.asarray(
            indices.cpu().numpy() if isinstance(indices, Tensor) else indices, dtype=np.int64)
        frames = self.indices[sel]
        bbox = np.asarray(self._bbox[frames]).astype(np.int64)  # y0, x0, h, w
        hw = bbox[:, 2] * bbox[:, 3]
        offsets = np.concatenate([[0], np.cumsum(hw)]).astype(np.int64)
        flat = np.zeros(int(offsets[-1]), dtype=np.uint16)
        for a in range(0, frames.shape[0], chunk):
            fr = frames[a: a + chunk]
            vs, ve = self._voff[fr], self._voff[fr + 1]
            ms, me = self._moff[fr], self._moff[fr + 1]
            bits = np.unpackbits(np.asarray(self._mask[_ranges(ms, me - ms)]))
            h = hw[a: a + chunk]
            on = bits[_ranges(8 * (np.cumsum(me - ms) - (me - ms)), h)].astype(bool)
            dense = np.zeros(int(h.sum()), dtype=np.uint16)
            dense[on] = np.asarray(self._depth[_ranges(vs, ve - vs)])
            flat[offsets[a]: offsets[a] + dense.shape[0]] = dense
            # release the chunk's file pages (`drop_pages`), or the split stays resident twice
            drop_pages(self._depth, vs, ve)
            drop_pages(self._mask, ms, me)
        boxes = np.stack([bbox[:, 1], bbox[:, 0], bbox[:, 3], bbox[:, 2]], 1).copy()
        return flat, offsets[:-1].copy(), boxes

    def __getitem__(self, i: int) -> Dict[str, Any]:
        """One frame: like `batch([i])` without the batch dimension; `clip` is the clip id string."""
        b = self.batch([i])
        out: Dict[str, Any] = {k: v[0] for k, v in b.items()}
        out["clip_index"] = int(out["clip"])
        out["clip"] = self.clip_ids[out["clip_index"]]
        out["frame"] = int(out["frame"])
        out["index"] = int(out["index"])
        return out

    def __getstate__(self) -> Dict[str, Any]:
        # Pickling a memmap copies its data; DataLoader workers reopen the files instead.
        return {"path": str(self.path), "split": self.split, "protocol": self.protocol}

    def __setstate__(self, state: Mapping[str, Any]) -> None:
        self.__init__(state["path"], state["split"], state["protocol"])

    def __repr__(self) -> str:
        return (f"DepthDataset({str(self.path)!r}, split={self.split!r}, protocol={self.protocol!r}, "
                f"frames={len(self)})")
