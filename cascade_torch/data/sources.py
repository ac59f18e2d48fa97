"""Pose sources for the dataset builder: folders of motion capture, or the procedural motion.

A source is a sized, indexable collection of clips. Each `Clip` is a sequence of
poses `q (T, 38)` at 30 fps in the conventions of DESIGN.md, with the subject's
`bones` and, where it is known, the height of the floor under the clip. The
mocap source reads each file through `cascade_torch.mocap` (parse -> resample to
30 fps -> retarget onto our skeleton) only when the builder asks for that clip,
so a build capped by `data.max_frames` reads only the files it uses.
`make_source(cfg)` turns the `data.source` part of the Hydra config into a source.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch

from ..io.atomic import PathLike
from .clips import Clip, ClipSource

__all__ = [
    "Clip",
    "ClipSource",
    "MocapFolderSource",
    "make_source",
    "shared_data_dir",
]


def shared_data_dir() -> Path:
    """The shared real mocap folder: `$CASCADE_MOCAP_DIR`, else `<repo>/../shared/data`.

    Returns the path whether or not it exists (callers report a missing folder
    with its name); the repository root is the folder above the package.
    """
    env = os.environ.get("CASCADE_MOCAP_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


class MocapFolderSource(ClipSource):
    """Clips (ASF/AMC, BVH) from files and folders, read lazily through `cascade_torch.mocap`.

    Each clip is loaded, resampled to `fps` and retargeted onto `skeleton` when
    `load(k)` is called. Clips converted beforehand by `python -m
    cascade_torch.mocap.convert` (`.npz` with q, fps, bones) are read as they are. The clip id is the file's path relative to `root`
    (POSIX separators, suffix kept), so ids are stable across machines.

    Args:
        paths: files or folders (searched recursively); relative ones are taken
            relative to `root`.
        root: base folder for relative `paths` and clip ids; None means
            `shared_data_dir()`.
        fps: rate to resample every clip to.
        skeleton: the target `Skeleton`; None means `Skeleton.default()`.

    Raises:
        FileNotFoundError: a path does not exist (the message names it).
        ValueError: the paths hold no motion clip (the message names them).
    """

    def __init__(self, paths: Union[PathLike, Sequence[PathLike]], root: Optional[PathLike] = None,
                 fps: float = 30.0, skeleton: Optional[torch.nn.Module] = None) -> None:
        from .. import mocap

        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps!r}")
        self.root = Path(root) if root is not None else shared_data_dir()
        items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
        if not items:
            raise ValueError(f"no mocap paths given (root {self.root})")
        full = [Path(p) if Path(p).is_absolute() else self.root / p for p in items]
        for p in full:
            if not p.exists():
                raise FileNotFoundError(f"mocap path does not exist: {p}")
        found = set(mocap.find_clips(full))
        # Clips already converted by `python -m cascade_torch.mocap.convert` (q, fps, bones).
        for p in full:
            if p.is_dir():
                found.update(f for f in p.rglob("*.npz") if f.is_file())
        self.files: List[Path] = sorted(found)
        if not self.files:
            raise ValueError(f"no motion clips (.amc, .bvh, converted .npz) found in {', '.join(str(p) for p in full)}")
        self.fps = float(fps)
        self._skeleton = skeleton
        self._ids = [self._clip_id(f) for f in self.files]

    def _clip_id(self, f: Path) -> str:
        try:
            return f.resolve().relative_to(self.root.resolve()).as_posix()
        except ValueError:
            return f.as_posix()

    @property
    def skeleton(self) -> torch.nn.Module:
        if self._skeleton is None:
            from ..skeleton.definition import Skeleton

            self._skeleton = Skeleton.default()
        return self._skeleton

    @property
    def ids(self) -> List[str]:
        return list(self._ids)

    def load(self, k: int) -> Clip:
        """Read, resample and retarget clip `k`.

        Raises:
            IndexError: k out of range.
            cascade_torch.mocap.MocapParseError: the file cannot be read.
        """
        from .. import mocap

        if not 0 <= k < len(self.files):
            raise IndexError(f"clip index {k} out of range for {len(self.files)} clips")
        path = self.files[k]
        if path.suffix.lower() == ".npz":
            return self._load_converted(k, path)
        retarget = getattr(mocap, "retarget", None)
        if not callable(retarget):  # the name may be the submodule until the package exports it
            from ..mocap.retarget import retarget
        motion = mocap.load(path).resample(self.fps)
        res = retarget(motion, self.skeleton)
        q = torch.as_tensor(np.asarray(res.q), dtype=torch.float32)
        bones = getattr(res, "bones", None)
        bones = None if bones is None else torch.as_tensor(np.asarray(bones), dtype=torch.float32).reshape(-1)
        _require_finite(path, q, bones)
        return Clip(id=self._ids[k], q=q, fps=self.fps, bones=bones, floor_y=None,
                    meta={"source": str(path)})

    def _load_converted(self, k: int, path: Path) -> Clip:
        try:
            with np.load(path, allow_pickle=False) as z:
                q, fps, bones = np.asarray(z["q"]), float(z["fps"]), np.asarray(z["bones"])
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a converted clip with q, fps and bones ({exc})") from exc
        if abs(fps - self.fps) > 1e-6:
            raise ValueError(f"{path}: converted at {fps} fps, expected {self.fps}; convert again with fps={self.fps}")
        qt, bt = torch.as_tensor(q, dtype=torch.float32), torch.as_tensor(bones, dtype=torch.float32).reshape(-1)
        _require_finite(path, qt, bt)
        return Clip(id=self._ids[k], q=qt, fps=self.fps, bones=bt, floor_y=None, meta={"source": str(path)})


def _require_finite(path: Path, q: torch.Tensor, bones: Optional[torch.Tensor]) -> None:
    """Refuse a clip whose poses or bones hold NaN/inf (they would poison the whole dataset).

    Raises:
        ValueError: naming the file and the first bad frame.
    """
    if q.ndim != 2 or q.shape[1] != 38:
        raise ValueError(f"{path}: poses have shape {tuple(q.shape)}, expected (T, 38)")
    bad = ~torch.isfinite(q).all(dim=1)
    if bool(bad.any()):
        raise ValueError(f"{path}: pose of frame {int(bad.nonzero()[0])} is not finite; expected finite q")
    if bones is not None and not bool(torch.isfinite(bones).all()):
        raise ValueError(f"{path}: bone lengths are not finite; expected finite bones")


def make_source(cfg: Mapping[str, Any], seed: int = 0, skeleton: Optional[torch.nn.Module] = None) -> ClipSource:
    """A source from the `data.source` config.

    `kind: procedural` takes `n_clips`, `frames_per_clip` and an optional
    `seed` (default: the build seed); `kind: mocap` takes `paths` (files or
    folders, relative to `root`), `root` (null: the shared data folder) and `fps`.

    Raises:
        ValueError: an unknown kind or a bad setting.
    """
    kind = cfg.get("kind")
    if kind == "procedural":
        from .procedural import ProceduralSource

        s = cfg.get("seed")
        return ProceduralSource(int(cfg.get("n_clips", 64)), int(cfg.get("frames_per_clip", 300)),
                                seed=int(seed if s is None else s), skeleton=skeleton)
    if kind == "mocap":
        paths = cfg.get("paths")
        if paths is None:
            raise ValueError("data.source.paths must list mocap files or folders for kind=mocap")
        if isinstance(paths, str):
            paths = [paths]
        return MocapFolderSource(list(paths), root=cfg.get("root"), fps=float(cfg.get("fps", 30.0)),
                                 skeleton=skeleton)
    raise ValueError(f"data.source.kind must be 'procedural' or 'mocap', got {kind!r}")
