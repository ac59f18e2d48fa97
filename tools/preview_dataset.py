"""Mosaic of a dataset's depth frames with the ground-truth skeleton drawn on top.

    python tools/preview_dataset.py DATASET OUT.png [--n 16] [--split all] [--protocol clip]
                                    [--scale 0.5] [--seed 0] [--labels]

Each tile is one frame: depth colour-mapped (cv2.applyColorMap) over its own
foreground range, 1st to 99th percentile (near = red, far = blue; background
black), or with `--labels` the body-part labels; the ground-truth joints are
projected with the dataset's camera and joined to their parents
(`Skeleton.parents`): the body's left side in green, right in magenta, centre in
white. The caption gives the clip id, frame and depth range. Frames are drawn at
random (seeded) from the chosen split.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from cascade_torch import BACKGROUND
from cascade_torch.data import DepthDataset
from cascade_torch.skeleton.definition import Skeleton


def _tile(depth: np.ndarray, labels: np.ndarray, uv: np.ndarray, parents: list, names: list,
          caption: str, show_labels: bool) -> np.ndarray:
    fg = depth < BACKGROUND
    img = np.zeros(depth.shape + (3,), np.uint8)
    lo = hi = 0.0
    if show_labels:
        rng = np.random.default_rng(3)
        lut = rng.integers(60, 256, size=(256, 3)).astype(np.uint8)
        lut[0] = 0
        img = lut[labels]
    elif fg.any():
        # Percentiles, so that a few flying pixels (sensor noise) do not flatten the colours.
        lo, hi = (float(v) for v in np.percentile(depth[fg], [1.0, 99.0]))
        norm = np.zeros(depth.shape, np.uint8)
        norm[fg] = np.clip(255.0 * (depth[fg] - lo) / max(hi - lo, 1e-6), 0, 255).astype(np.uint8)
        img = cv2.applyColorMap(255 - norm, cv2.COLORMAP_JET)
        img[~fg] = 0
    for j, p in enumerate(parents):
        if p < 0:
            continue
        n = names[j]
        col = (80, 255, 80) if n.startswith("l") else (255, 80, 255) if n.startswith("r") and n != "root" else (255, 255, 255)
        a = tuple(int(round(x)) for x in uv[j])
        b = tuple(int(round(x)) for x in uv[p])
        cv2.line(img, a, b, col, 2, cv2.LINE_AA)
    for j in range(len(parents)):
        cv2.circle(img, tuple(int(round(x)) for x in uv[j]), 3, (0, 255, 255), -1, cv2.LINE_AA)
    cv2.putText(img, caption, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    if not show_labels and fg.any():
        cv2.putText(img, f"{lo:.2f}-{hi:.2f} m", (4, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return img


def preview(dataset: str, out: str, n: int = 16, split: str = "all", protocol: str = "clip",
            scale: float = 0.5, seed: int = 0, show_labels: bool = False) -> np.ndarray:
    """Write the mosaic of `n` frames of `dataset` to `out` (PNG); returns the image (H, W, 3) BGR."""
    ds = DepthDataset(dataset, split=split, protocol=protocol)
    if len(ds) == 0:
        raise ValueError(f"split {split!r} of {dataset} has no frames")
    n = min(n, len(ds))
    idx = np.sort(np.random.default_rng(seed).choice(len(ds), size=n, replace=False))
    b = ds.batch(idx)
    sk = Skeleton.default()
    uv, _ = ds.camera.project(b["joints"].to(torch.float32))
    tiles = []
    for i in range(n):
        clip = ds.clip_ids[int(b["clip"][i])]
        cap = f"{Path(clip).stem[-28:]} f{int(b['frame'][i])}"
        t = _tile(b["depth"][i].numpy(), b["labels"][i].numpy(), uv[i].numpy(), sk.parents.tolist(),
                  sk.joint_names, cap, show_labels)
        if scale != 1.0:
            t = cv2.resize(t, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        tiles.append(t)
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    h, w = tiles[0].shape[:2]
    mosaic = np.full((rows * h + (rows - 1) * 2, cols * w + (cols - 1) * 2, 3), 40, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        mosaic[r * (h + 2): r * (h + 2) + h, c * (w + 2): c * (w + 2) + w] = t
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), mosaic):
        raise OSError(f"could not write {out}")
    return mosaic


def main(argv: list | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", help="dataset folder written by cascade_torch.data.build")
    ap.add_argument("out", help="output PNG")
    ap.add_argument("--n", type=int, default=16, help="frames in the mosaic")
    ap.add_argument("--split", default="all", choices=["train", "val", "test", "all"])
    ap.add_argument("--protocol", default="clip", choices=["clip", "random_frame"])
    ap.add_argument("--scale", type=float, default=0.5, help="tile scale (1 = 512 x 424 for Kinect v2)")
    ap.add_argument("--seed", type=int, default=0, help="which frames are drawn")
    ap.add_argument("--labels", action="store_true", help="show body-part labels instead of depth")
    a = ap.parse_args(argv)
    if a.n < 1:
        ap.error(f"--n must be >= 1, got {a.n}")
    if not 0.05 <= a.scale <= 4:
        ap.error(f"--scale must be in [0.05, 4], got {a.scale}")
    preview(a.dataset, a.out, a.n, a.split, a.protocol, a.scale, a.seed, a.labels)
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
