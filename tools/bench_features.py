"""Benchmark of the pose-indexed features (features.py): feature values per second.

Builds B synthetic frames (a person-sized blob of foreground at 2-4 m, stored both as
compact crops and, for a smaller batch, as full images), samples F torso features,
and times `compute_features` on both depth sources. Prints one JSON line with the
medians of a few repeats. Usage: `python tools/bench_features.py [--frames N]
[--features F] [--threads T]`.
"""

import argparse
import json
import time
from types import SimpleNamespace

import torch

from cascade_torch import BACKGROUND
from cascade_torch.data.compact import CompactDepth
from cascade_torch.model.features import compute_features, sample_features
from cascade_torch.skeleton.definition import Skeleton


def _camera():
    try:
        from cascade_torch.camera.pinhole import Camera

        return Camera.kinect_v2()
    except Exception:  # camera.py not there yet: the same intrinsics by hand
        return SimpleNamespace(fx=365.5, fy=365.5, cx=255.5, cy=211.5, width=512, height=424)


def _frames(n: int, g: torch.Generator, skel: Skeleton):
    q = skel.a_pose().expand(n, -1).clone()
    q[:, 2] = 2.0 + 2.0 * torch.rand(n, generator=g)
    q[:, 0] = 0.5 * (torch.rand(n, generator=g) - 0.5)
    q[:, 6:] += 0.2 * torch.randn(n, 32, generator=g)
    R, p = skel.frames(q, skel.default_bones())
    return q, R, p


def _compact(n: int, g: torch.Generator) -> CompactDepth:
    w, h = 70, 180
    flat = (2500 + 300 * torch.rand(n * w * h, generator=g)).to(torch.int32)
    flat[torch.rand(n * w * h, generator=g) < 0.4] = 0
    offs = torch.arange(n, dtype=torch.long) * (w * h)
    boxes = torch.tensor([[220, 120, w, h]]).expand(n, 4).clone()
    return CompactDepth(flat.to(torch.uint16), offs, boxes, 424, 512)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--features", type=int, default=400)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    g = torch.Generator().manual_seed(0)
    skel = Skeleton.default()
    cam = _camera()
    spec = sample_features(skel, "torso", a.features, generator=g)
    _, R, p = _frames(a.frames, g, skel)
    src = _compact(a.frames, g)
    nb = min(a.frames, 256)
    img = src.select(torch.arange(nb)).images()
    img[img >= BACKGROUND] = BACKGROUND

    def timed(fn) -> float:
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return sorted(ts)[len(ts) // 2]

    t_compact = timed(lambda: compute_features(spec, R, p, src, cam))
    t_image = timed(lambda: compute_features(spec, R[:nb], p[:nb], img, cam))
    print(json.dumps({
        "feature_values_per_s_compact": round(a.frames * a.features / t_compact),
        "feature_values_per_s_image": round(nb * a.features / t_image),
        "frames": a.frames, "image_frames": nb, "features": a.features, "threads": a.threads,
        "median_s_compact": round(t_compact, 4), "median_s_image": round(t_image, 4),
    }))


if __name__ == "__main__":
    main()
