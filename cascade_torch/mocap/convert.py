"""Convert motion-capture clips to joint coordinates of our skeleton, one `.npz` per clip.

Usage::

    python -m cascade_torch.mocap.convert input=PATH output=DIR [fps=30] [jobs=2] [on_error=stop|skip]

`input` is a file, a folder (searched recursively; an AMC finds the ASF beside it)
or a list `input=[A,B]`. Each clip is read, resampled to `fps`, retargeted, and
written as `<output>/<path relative to its input folder>.npz` with `q (T, 38)`,
`fps`, `bones`, `source`, `joint_names` and the per-frame direction errors; each file
is written under a temporary name and renamed, so no partial `.npz` is left, and a
clip whose retargeted poses are not finite is never written. A bad clip is reported
on stderr with its name: `on_error=stop` (the default) stops there with exit status
2; `on_error=skip` goes on with the others and exits with 1 if any failed. The last
stdout line is one JSON object (strict JSON: a figure that cannot be computed is
`null`, never a bare NaN): clips, frames, direction_error_deg_median,
direction_error_deg_p95, rigid_end_error_deg_median, frames_per_second, failed, errors.
"""

import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from omegaconf import OmegaConf
from tqdm import tqdm

from ..io.atomic import atomic_write
from . import find_clips, load
from .errors import MocapParseError
from .retarget import RetargetError, retarget

_SKELETON = None
ON_ERROR = ("stop", "skip")


class ConvertError(ValueError):
    """A clip failed and `on_error=stop` was asked for; the message names the clip."""


def finite_or_none(x: float) -> Optional[float]:
    """`x` as a float, or None where it is NaN/inf (strict JSON has no NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _job(args: Tuple[str, str, float]) -> Dict:
    """Convert one clip; returns a summary dict (or the error text)."""
    global _SKELETON
    src, dst, fps = args
    import torch

    from ..skeleton.definition import Skeleton

    torch.set_num_threads(1)
    if _SKELETON is None:
        _SKELETON = Skeleton.default()
    try:
        motion = load(src).resample(fps)
        res = retarget(motion, _SKELETON)
        # the last gate before the disk: never write a NaN pose, whatever got past the readers
        if not (np.isfinite(res.q).all() and np.isfinite(res.bones).all()):
            bad = int(np.flatnonzero(~np.isfinite(res.q).all(axis=1))[0]) if not np.isfinite(res.q).all() else -1
            raise RetargetError(f"retargeted poses are not finite (first bad frame {bad}); expected finite q")
    except (MocapParseError, RetargetError, ValueError, OSError) as exc:
        return {"source": src, "error": f"{type(exc).__name__}: {exc}"}
    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.savez(
                fh, q=res.q, fps=np.float32(fps), bones=res.bones, source=np.str_(src),
                joint_names=np.array(motion.joint_names),
                direction_error_deg=res.direction_error_deg.astype(np.float16),
            )

    atomic_write(dst, write)
    return {"source": src, "frames": int(res.q.shape[0]), "err": res.direction_error_deg.ravel(),
            "rigid": res.rigid_error_deg.ravel()}


def plan(inputs: Sequence[str], output: str) -> List[Tuple[str, str]]:
    """(clip, destination .npz) pairs for every clip under `inputs`."""
    pairs = []
    for item in inputs:
        root = Path(item)
        for clip in find_clips(root):
            rel = clip.relative_to(root) if root.is_dir() else Path(clip.name)
            pairs.append((str(clip), str(Path(output) / rel.with_suffix(".npz"))))
    return pairs


def convert(inputs: Sequence[str], output: str, fps: float = 30.0, jobs: int = 2, on_error: str = "stop") -> Dict:
    """Convert every clip under `inputs` into `output`; returns the summary (see module doc).

    Args:
        on_error: "stop" raises `ConvertError` at the first bad clip; "skip" reports it
            on stderr and goes on.

    Raises:
        ConvertError: a clip failed and `on_error` is "stop".
        FileNotFoundError: no clips. ValueError: bad fps or on_error.
    """
    if not fps > 0 or not np.isfinite(fps):
        raise ValueError(f"fps must be a positive finite number, got {fps}")
    if on_error not in ON_ERROR:
        raise ValueError(f"on_error must be one of {list(ON_ERROR)}, got {on_error!r}")
    todo = plan(inputs, output)
    if not todo:
        raise FileNotFoundError(f"no .amc or .bvh clips under {list(inputs)}")
    t0 = time.perf_counter()
    results = []
    args = [(s, d, fps) for s, d in todo]
    bar = tqdm(total=len(args), desc="convert", unit="clip", file=sys.stderr)
    if jobs > 1:
        # fork where it exists: workers start in milliseconds, and the parent has run no
        # torch op yet, so no thread pool is copied half-initialised
        method = "fork" if sys.platform.startswith("linux") else "spawn"
        with ProcessPoolExecutor(jobs, mp_context=get_context(method)) as pool:
            for r in pool.map(_job, args, chunksize=2):
                results.append(r)
                bar.update()
                if "error" in r and on_error == "stop":
                    pool.shutdown(wait=True, cancel_futures=True)
                    break
    else:
        for a in args:
            results.append(_job(a))
            bar.update()
            if "error" in results[-1] and on_error == "stop":
                break
    bar.close()
    failed = [r for r in results if "error" in r]
    if failed and on_error == "stop":
        raise ConvertError(f"clip {failed[0]['source']} failed: {failed[0]['error']} "
                           f"(stopped; on_error=skip converts the other clips)")
    wall = time.perf_counter() - t0
    ok = [r for r in results if "error" not in r]
    for r in results:
        if "error" in r:
            print(f"convert: {r['source']}: {r['error']}", file=sys.stderr)
    err = np.concatenate([r["err"] for r in ok]) if ok else np.zeros(1)
    rigid = np.concatenate([r["rigid"] for r in ok]) if ok else np.zeros(1)
    frames = sum(r["frames"] for r in ok)
    return {
        "clips": len(ok), "frames": frames,
        "direction_error_deg_median": finite_or_none(np.median(err)),
        "direction_error_deg_p95": finite_or_none(np.percentile(err, 95)),
        "rigid_end_error_deg_median": finite_or_none(np.median(rigid)),
        "frames_per_second": finite_or_none(frames / wall) if wall > 0 else None,
        "failed": len(failed), "errors": [r["source"] for r in failed], "output": str(output),
    }


def main(argv: Optional[Sequence[str]] = None) -> int:
    cfg = OmegaConf.from_cli(list(sys.argv[1:] if argv is None else argv))
    unknown = set(cfg.keys()) - {"input", "output", "fps", "jobs", "on_error"}
    if unknown or "input" not in cfg or "output" not in cfg:
        print("usage: python -m cascade_torch.mocap.convert input=PATH|[A,B] output=DIR [fps=30] [jobs=2] "
              "[on_error=stop|skip]"
              + (f"; unknown keys {sorted(unknown)}" if unknown else ""), file=sys.stderr)
        return 2
    inputs = cfg.input if OmegaConf.is_list(cfg.input) else [cfg.input]
    try:
        summary = convert([str(i) for i in inputs], str(cfg.output), float(cfg.get("fps", 30.0)),
                          int(cfg.get("jobs", 2)), str(cfg.get("on_error", "stop")))
    except (FileNotFoundError, ValueError, OSError) as exc:  # ConvertError, MocapParseError are ValueErrors
        print(f"convert: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, allow_nan=False))
    return 1 if summary["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
