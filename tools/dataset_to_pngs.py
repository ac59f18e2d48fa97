"""Frames of a dataset folder written as a depth camera's recording: 16-bit PNG millimetres.

What `infer input=FOLDER` reads from a real camera (0 = no reading), so that the whole
path of `docs/real_cameras.md` can be tried without one. `blank_below_pelvis=true` blanks
every row from the pelvis down (a person at a desk); the true joints go to `truth.json`.

    PYTHONPATH=. python tools/dataset_to_pngs.py dataset=DS out=DIR [split=test] [first=0] [count=16]
        [step=1] [blank_below_pelvis=false]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Dict, List

import cv2
import numpy as np
import torch

from cascade_torch.data.dataset import DepthDataset
from cascade_torch.render.truncate import blank_below


def main(argv: List[str]) -> Dict[str, Any]:
    a: Dict[str, Any] = {"dataset": None, "out": None, "split": "test", "first": "0", "count": "16", "step": "1",
                         "blank_below_pelvis": "false"}
    for s in argv:
        k, eq, v = s.partition("=")
        if not eq or k not in a:
            raise SystemExit(f"error: unknown argument {s!r}; expected key=value with key one of {sorted(a)}")
        a[k] = v
    if a["dataset"] is None or a["out"] is None:
        raise SystemExit("error: dataset=DIR and out=DIR are required")
    ds = DepthDataset(a["dataset"], split=a["split"])
    idx = np.arange(int(a["first"]), len(ds), int(a["step"]))[: int(a["count"])]
    b = ds.batch(idx)
    depth = b["depth"]
    if a["blank_below_pelvis"] == "true":
        c = ds.camera
        root = b["joints"][:, 0].double()  # joint 0 is the root (pelvis)
        depth = blank_below(depth, b["labels"], torch.ceil(c.fy * root[:, 1] / root[:, 2] + c.cy).long())[0]
    out = Path(a["out"])
    out.mkdir(parents=True, exist_ok=True)
    mm = np.where(depth.numpy() < 50, np.round(depth.numpy() * 1000.0), 0).astype(np.uint16)
    for k, i in enumerate(idx):
        cv2.imwrite(str(out / f"frame_{k:05d}.png"), mm[k])
    (out / "truth.json").write_text(json.dumps({"frames": [int(i) for i in idx],
                                                "joints": b["joints"].tolist()}))
    return {"frames": len(idx), "out": str(out), "camera": ds.camera.to_dict()}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:])))
