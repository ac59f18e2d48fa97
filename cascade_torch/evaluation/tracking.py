"""Tracking evaluation: an exported model run frame to frame over held-out sequences.
"""

import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from ..runtime.infer import Estimator, InferError


def evaluate_tracking(model: Estimator, dataset: Path, split: str = "test", protocol: str = "clip",
                      max_frames: int = 2000, max_jump: float = 0.5, reinit_every: Sequence[int] = (0, 10),
                      progress: bool = True, resequence: bool = True) -> Dict[str, Any]:
    """Mean joint error and speed with and without tracking on a dataset's held-out clips.

    Frames are visited sequence by sequence (a clip's view) in frame order, one at a time
    (as from a sensor).
    Without tracking every frame starts from the mean-shift A-pose. With tracking a
    frame starts from the previous frame's estimate; the first frame of a sequence, a frame
    after a root jump of more than `max_jump` metres and (for `reinit_every` = n > 0)
    every n-th frame start from the A-pose again. One tracking run per entry of
    `reinit_every`.

    The dataset tools give every frame its own body and placement, so a clip's frames in
    order are not a camera sequence. With `resequence` (the default) each sequence is
    rendered again with the body, root position and heading of its first frame and the
    joint angles (and root pitch and roll) of every frame: the person moves as in the
    capture, in place.

    The model is given each body's bones calibrated from its T-pose frame
    (`scoring.calibration_bones`; the true bones, said under `bones`, for a dataset
    without calibration frames). The model must run at the dataset's camera
    (`Estimator.set_camera`, `infer camera=NAME`).

    Raises:
        InferError: the dataset was rendered at another camera than the model runs at.
    """
    from tqdm.auto import tqdm

    from ..data.dataset import DepthDataset

    ds = DepthDataset(dataset, split=split, protocol=protocol)
    dc, mc = ds.camera.to_dict(), model.camera
    keys = ("width", "height", "fx", "fy", "cx", "cy")
    if any(abs(float(mc[k]) - float(dc[k])) > 1e-3 for k in keys):
        raise InferError(f"dataset {dataset} was rendered at camera {[dc[k] for k in keys]} ({', '.join(keys)}), "
                         f"the model runs at {[mc[k] for k in keys]}: pass camera=NAME (conf/camera/) or "
                         f"camera.fx=... camera.fy=... camera.cx=... camera.cy=... matching the dataset")
    # the bones the model is given: each body's calibrated ones (its T-pose frame), as in
    # `evaluate`; the true ones (said in the result) for a dataset without calibration frames
    from ..skeleton.definition import Skeleton
    from .scoring import calibration_bones

    est, bones_info = calibration_bones(ds, Skeleton.default())
    given = est if est is not None else ds.bones
    # one sequence per (clip, view): every view of a clip has its own body and placement
    clips, views, frs = ds.clips.numpy(), ds.views.numpy(), ds.frames.numpy()
    order = np.lexsort((frs, views, clips))[:max_frames]
    seq = clips.astype(np.int64) * (int(views.max()) + 1 if len(views) else 1) + views
    res: Dict[str, Any] = {"camera": {k: float(mc[k]) for k in keys}, "split": split, "protocol": protocol, "n_frames": int(order.shape[0]),
                           "n_clips": int(np.unique(clips[order]).shape[0]),
                           "n_sequences": int(np.unique(seq[order]).shape[0]), "max_jump_m": max_jump,
                           **{k: v for k, v in bones_info.items() if k != "calibration"},
                           "calibration": bones_info["calibration"]}
    if resequence:
        # every frame takes its sequence's first body, root position and heading (the DOF
        # `place` sets); pitch, roll and joint angles stay the frame's. Computed once; the
        # depth is rendered per batch (holding every image would take ~0.9 MB a frame).
        from ..render.raster import render

        first: Dict[int, int] = {}
        for i in order:
            first.setdefault(int(seq[i]), int(i))
        f0 = torch.as_tensor([first[int(seq[i])] for i in order])
        qs = ds.q
        q_all = qs[torch.as_tensor(order)]
        q_all[:, 0:3], q_all[:, 4] = qs[f0, 0:3], qs[f0, 4]
        bones_all = ds.bones[f0]
        given_all = given[f0]
        joints_all = Skeleton.default().joints(q_all.double(), bones_all.double()).float()

    def batch(k: int) -> Dict[str, Tensor]:
        """Frames `order[k: k + 64]`."""
        if not resequence:
            b = ds.batch(order[k: k + 64])
            b["given"] = given[torch.as_tensor(order[k: k + 64])]
            return b
        q, bones = q_all[k: k + 64], bones_all[k: k + 64]
        return {"depth": render(q, bones, ds.camera)[0], "q": q, "bones": bones, "joints": joints_all[k: k + 64],
                "given": given_all[k: k + 64]}

    res["resequenced"] = bool(resequence)
    modes = [("single_frame", -1)] + [(f"tracking_reinit_{n}" if n > 0 else "tracking", int(n)) for n in reinit_every]
    for name, every in modes:
        errs: List[float] = []
        t_total = 0.0
        q_prev: Optional[Tensor] = None
        prev_seq, n_tracked, n_reinit = -1, 0, 0
        for k in tqdm(range(0, order.shape[0], 64), desc=name, disable=not progress):
            b = batch(k)
            for i in range(b["depth"].shape[0]):
                c = int(seq[order[k + i]])
                if c != prev_seq or every < 0 or (every > 0 and n_tracked >= every):
                    q_prev, prev_seq, n_tracked = None, c, 0
                x = b["depth"][i: i + 1]
                t0 = time.perf_counter()
                gb = b["given"][i]
                q, J = model(x, q_prev, gb)
                if q_prev is not None and float((q[0, :3] - q_prev[0, :3]).norm()) > max_jump:
                    q, J = model(x, None, gb)
                    n_reinit += 1
                    n_tracked = 0
                elif q_prev is not None:
                    n_tracked += 1
                t_total += time.perf_counter() - t0
                q_prev = q
                errs.append(float((J[0].double() - b["joints"][i].double()).norm(dim=-1).mean()) * 100.0)
        e = np.asarray(errs)
        res[name] = {"mean_joint_error_cm": float(e.mean()), "median_joint_error_cm": float(np.median(e)),
                     "frac_under_4cm": float((e < 4).mean()), "frac_under_6cm": float((e < 6).mean()),
                     "fps": len(errs) / max(t_total, 1e-9), "jump_reinits": n_reinit}
    return res
