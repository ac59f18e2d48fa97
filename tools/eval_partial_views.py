"""Partial views: a model's error with everything below the pelvis blanked, and `in_view`.

Every held-out frame of a dataset is estimated twice, whole and with every image row
from the pelvis down blanked (the row of the root joint's projection, rounded up: what a
person at a desk or cut by the bottom image border shows), one frame at a time as
`infer` runs. Printed per view: the mean joint error of the upper-body joints (root,
spine, head, clavicles, arms, hands and their end sites), of the hands (hand joints and
hand ends), of the legs (hips down) and of all joints; and how often `infer`'s
`in_view` (`runtime.confidence.joints_in_view`) calls leg joints (knees, ankles, toes)
and hips in view (and how many leg joints it calls in view whose true position lies
in the blanked rows), plus the mean `quality` figure and its cost per frame.

    PYTHONPATH=. python tools/eval_partial_views.py model=MODEL.ts dataset=DS [split=test]
        [max_frames=400] [threads=1]

The last stdout line is JSON.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import torch

from cascade_torch.data.dataset import DepthDataset
from cascade_torch.render.truncate import blank_below
from cascade_torch.runtime.confidence import BodyAgreement, joints_in_view
from cascade_torch.runtime.infer import Estimator

UPPER = ["root", "upperback", "head", "head_end", "lclavicle", "lhumerus", "lradius", "lhand", "lhand_end",
         "rclavicle", "rhumerus", "rradius", "rhand", "rhand_end"]
HANDS = ["lhand", "lhand_end", "rhand", "rhand_end"]
HIPS = ["lfemur", "rfemur"]
LEGS_BELOW_HIP = ["ltibia", "lfoot", "ltoes", "ltoes_end", "rtibia", "rfoot", "rtoes", "rtoes_end"]


def _args(argv: List[str]) -> Dict[str, Any]:
    a: Dict[str, Any] = {"model": None, "dataset": None, "split": "test", "max_frames": 400, "threads": 1}
    for s in argv:
        k, eq, v = s.partition("=")
        if not eq or k not in a:
            raise SystemExit(f"error: unknown argument {s!r}; expected key=value with key one of {sorted(a)}")
        a[k] = int(v) if k in ("max_frames", "threads") else v
    if a["model"] is None or a["dataset"] is None:
        raise SystemExit("error: model=FILE and dataset=DIR are required")
    return a


def main(argv: List[str]) -> Dict[str, Any]:
    a = _args(argv)
    torch.set_num_threads(a["threads"])
    model = Estimator(Path(a["model"]))
    ds = DepthDataset(a["dataset"], split=a["split"])
    cam = model.camera
    names = model.joint_names
    idx = {k: [names.index(n) for n in v] for k, v in
           (("upper", UPPER), ("hands", HANDS), ("legs", HIPS + LEGS_BELOW_HIP), ("all", names))}
    hips, below = [names.index(n) for n in HIPS], [names.index(n) for n in LEGS_BELOW_HIP]
    root = names.index("root")
    n = min(len(ds), int(a["max_frames"]))
    agree = BodyAgreement(cam)
    errs: Dict[str, Dict[str, List[float]]] = {v: {k: [] for k in idx} for v in ("full", "upper_only")}
    iv: Dict[str, Dict[str, List[float]]] = {v: {"legs_below_hip": [], "legs_below_hip_hidden": [], "hips": [],
                                                 "upper": []}
                                             for v in ("full", "upper_only")}
    quality: Dict[str, List[float]] = {"full": [], "upper_only": []}
    t_model, t_q, n_q = 0.0, 0.0, 0
    for k in range(0, n, 32):
        b = ds.batch(np.arange(k, min(k + 32, n)))
        truth = b["joints"].double()
        v_root = cam["fy"] * truth[:, root, 1] / truth[:, root, 2] + cam["cy"]
        rows = torch.ceil(v_root).long()
        v_true = cam["fy"] * truth[..., 1] / truth[..., 2] + cam["cy"]  # (B, J) rows of the true joints
        views = {"full": b["depth"], "upper_only": blank_below(b["depth"], b["labels"], rows)[0]}
        for name, depth in views.items():
            qs, Js = [], []
            for i in range(depth.shape[0]):
                t0 = time.perf_counter()
                q, J = model(depth[i: i + 1])
                t_model += time.perf_counter() - t0
                qs.append(q)
                Js.append(J[0].double())
                e = (J[0].double() - truth[i]).norm(dim=-1) * 100.0
                for g, ji in idx.items():
                    errs[name][g].append(float(e[ji].mean()))
                vis = joints_in_view(J[0].numpy(), depth[i].numpy(), cam, model.parents)
                iv[name]["legs_below_hip"].append(float(vis[below].mean()))
                # in view although the true joint lies in the blanked rows (or beyond the image)
                hidden = (v_true[i] >= float(rows[i])) if name == "upper_only" else (v_true[i] >= cam["height"] - 0.5)
                iv[name]["legs_below_hip_hidden"].append(float((vis[below] & hidden[below].numpy()).sum()))
                iv[name]["hips"].append(float(vis[hips].mean()))
                iv[name]["upper"].append(float(vis[idx["upper"]].mean()))
            t0 = time.perf_counter()
            quality[name] += agree(torch.cat(qs), depth.numpy(), depth.numpy())
            t_q += time.perf_counter() - t0
            n_q += len(qs)
    res: Dict[str, Any] = {"model": str(a["model"]), "dataset": str(a["dataset"]), "frames": n}
    for name in errs:
        res[name] = {f"{g}_cm": round(math.fsum(v) / len(v), 2) for g, v in errs[name].items()}
        res[name].update({f"in_view_{g}": round(math.fsum(v) / len(v), 4) for g, v in iv[name].items()
                          if g != "legs_below_hip_hidden"})
        # joints, not a share: leg joints called in view whose true position the view does not show
        res[name]["hidden_legs_in_view"] = int(math.fsum(iv[name]["legs_below_hip_hidden"]))
        res[name]["quality_mean"] = round(math.fsum(quality[name]) / len(quality[name]), 4)
    res["upper_only_over_full"] = {g: round(res["upper_only"][f"{g}_cm"] / res["full"][f"{g}_cm"], 3)
                                   for g in ("upper", "hands", "all")}
    res["ms_per_frame"] = {"model": round(1e3 * t_model / max(n_q, 1), 3), "quality": round(1e3 * t_q / max(n_q, 1), 3)}
    return res


if __name__ == "__main__":
    r = main(sys.argv[1:])
    for v in ("full", "upper_only"):
        print(f"{v:10s} upper {r[v]['upper_cm']:.2f} cm, hands {r[v]['hands_cm']:.2f} cm, legs {r[v]['legs_cm']:.2f} cm, "
              f"all {r[v]['all_cm']:.2f} cm; in view: legs below the hips {100 * r[v]['in_view_legs_below_hip']:.1f} %, "
              f"hips {100 * r[v]['in_view_hips']:.1f} %, upper body {100 * r[v]['in_view_upper']:.1f} %, "
              f"hidden leg joints called in view {r[v]['hidden_legs_in_view']}; "
              f"quality {r[v]['quality_mean']:.3f}")
    print(json.dumps(r))
