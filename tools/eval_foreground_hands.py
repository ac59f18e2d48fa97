"""Hands held towards the camera: do they stay in `infer`'s person mask?

Renders `frames` people (sampled bodies, placed 1-3.5 m from a `half_res` camera) whose
arms reach towards the camera (each arm with probability 0.7: shoulder raised forward
50-110 degrees, elbow bent up to 40), optionally in a room (`data.scene=room`'s
generator) and with Kinect v2 noise (`render.noise.KinectNoise` defaults), cuts each
frame with `camera.depth_io.extract_foreground` as `infer` does without a background
frame (floor removal on), and prints per setting the hand-pixel recall (labelled hand
pixels inside the mask), the number of frames that lose more than half of a hand's
pixels, person-pixel recall and precision against the labels, and the time per frame.

    PYTHONPATH=. python tools/eval_foreground_hands.py [frames=60] [settings=plain,noise,room,room+noise] [seed=5]

The last stdout line is JSON.
"""

from __future__ import annotations

import json
import math
import sys
import time
from typing import Any, Dict, List

import numpy as np
import torch

from cascade_torch.camera.depth_io import extract_foreground
from cascade_torch.camera.pinhole import Camera
from cascade_torch.data.build import floor_heights, place
from cascade_torch.render.noise import KinectNoise
from cascade_torch.render.raster import render
from cascade_torch.render.scene import add_room, room_depth
from cascade_torch.skeleton.body import PART_NAMES, BodyModel, BodySampler
from cascade_torch.skeleton.definition import Skeleton


def reaching_frames(n: int, seed: int, camera: Camera) -> Dict[str, torch.Tensor]:
    """`n` rendered people with hands reaching towards the camera: depth, labels, poses, bodies, floor."""
    sk = Skeleton.default()
    body = BodyModel(sk)
    dn = list(sk.dof_names)
    g = torch.Generator().manual_seed(seed)

    def u(lo: float, hi: float) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)

    q = sk.a_pose().expand(n, -1).clone().double()
    for side in "lr":
        reach = torch.rand(n, generator=g) < 0.7
        sh, el = dn.index(f"{side}humerus_rx"), dn.index(f"{side}radius_rx")
        q[:, sh] = torch.where(reach, u(-110, -50) * math.pi / 180, q[:, sh])
        q[:, el] = torch.where(reach, u(-40, 0) * math.pi / 180, q[:, el])
    bones = BodySampler(seed=seed + 1).sample(n).double()
    h = torch.zeros(n, dtype=torch.float64)
    qp = place(q, h, bones, body, camera, g, distance=(1.0, 3.5)).float()
    depth, labels = render(qp, bones, camera)
    return {"depth": depth, "labels": labels, "q": qp, "bones": bones, "floor": floor_heights(qp, h, bones, body)}


def measure(frames: Dict[str, torch.Tensor], camera: Camera, setting: str, seed: int) -> Dict[str, Any]:
    """Hand-pixel recall etc. of `extract_foreground` on the frames under `setting` (plain, noise, room, room+noise)."""
    depth, labels = frames["depth"], frames["labels"]
    if "room" in setting:
        room = room_depth(camera, frames["q"][:, 0:3], frames["floor"], torch.Generator().manual_seed(seed + 2))
        depth, labels = add_room(depth, labels, room)
    if "noise" in setting:
        depth, labels = KinectNoise()(depth, labels, camera, torch.Generator().manual_seed(seed + 3))
    hands = [PART_NAMES.index(p) for p in ("lhand", "rhand")]
    hit = tot = tp = fp = fn = bad = 0
    t = 0.0
    for i in range(depth.shape[0]):
        d, lab = depth[i].numpy(), labels[i].numpy()
        t0 = time.perf_counter()
        fg = extract_foreground(d, camera.near, camera.far, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy,
                                floor=True)
        t += time.perf_counter() - t0
        hm, pm = np.isin(lab, hands) & (d < 50), (lab > 0) & (d < 50)
        hit, tot = hit + int((hm & fg.mask).sum()), tot + int(hm.sum())
        tp, fp, fn = tp + int((fg.mask & pm).sum()), fp + int((fg.mask & ~pm).sum()), fn + int((~fg.mask & pm).sum())
        bad += int(hm.sum() > 0 and (hm & fg.mask).sum() < 0.5 * hm.sum())
    n = depth.shape[0]
    return {"setting": setting, "frames": n, "hand_pixel_recall": hit / max(tot, 1),
            "frames_losing_half_a_hand": bad, "person_recall": tp / max(tp + fn, 1),
            "person_precision": tp / max(tp + fp, 1), "ms_per_frame": 1e3 * t / n}


def main(argv: List[str]) -> List[Dict[str, Any]]:
    a: Dict[str, Any] = {"frames": "60", "settings": "plain,noise,room,room+noise", "seed": "5"}
    for s in argv:
        k, eq, v = s.partition("=")
        if not eq or k not in a:
            raise SystemExit(f"error: unknown argument {s!r}; expected key=value with key one of {sorted(a)}")
        a[k] = v
    cam = Camera(256, 212, 182.75, 182.75, 127.5, 105.5)
    frames = reaching_frames(int(a["frames"]), int(a["seed"]), cam)
    return [measure(frames, cam, s, int(a["seed"])) for s in a["settings"].split(",")]


if __name__ == "__main__":
    res = main(sys.argv[1:])
    for r in res:
        print(f"{r['setting']:10s} {r['frames']} frames: hand pixels in the mask {100 * r['hand_pixel_recall']:.1f} %, "
              f"frames losing more than half a hand {r['frames_losing_half_a_hand']}, person recall "
              f"{100 * r['person_recall']:.1f} %, precision {100 * r['person_precision']:.1f} %, "
              f"{r['ms_per_frame']:.1f} ms/frame")
    print(json.dumps(res))
