"""Mosaic of a dataset's depth frames with the ground-truth skeleton drawn on top.

    python tools/preview_dataset.py DATASET OUT.png [--n 16] [--split all] [--protocol clip]
                                    [--scale 0.5] [--seed 0] [--labels]

Each tile is one frame: depth colour-mapped over its own foreground range, 1st
to 99th percentile (near = red, far = blue; background black; the package's
`evaluation.draw`), or with `--labels` the body-part labels; the ground-truth joints are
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
from cascade_torch.evaluation.draw import JOINT_RGB, colour_depth, draw_skeleton, side_colours, to_bgr, write_caption
from cascade_torch.skeleton.definition import Skeleton


def _tile(depth: np.ndarray, labels: np.ndarray, uv: np.ndarray, parents: list, names: list,
          caption: str, show_labels: bool) -> np.ndarray:
    """One RGB tile: depth (or part labels) with the true skeleton and a caption."""
    fg = depth < BACKGROUND
    if show_labels:
        lut = np.random.default_rng(3).integers(60, 256, size=(256, 3)).astype(np.uint8)
        lut[0] = 0
        img = lut[labels]
    else:
        img = colour_depth(depth, fg)
    draw_skeleton(img, uv, parents, side_colours(names), joint_colour=JOINT_RGB)
    write_caption(img, caption)
    if not show_labels and fg.any():
        lo, hi = (float(v) for v in np.percentile(depth[fg], [1.0, 99.0]))
        write_caption(img, f"{lo:.2f}-{hi:.2f} m", line=1)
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
    mosaic = to_bgr(mosaic)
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
