"""Compare the two ways of estimating a test subject's bones from its T-pose calibration frame.

1. `height`: the height-scaled default body (`baselines.calibrate.bones_from_height`),
   each bone linear in the frame's foreground height, fitted on the training bodies'
   T-pose frames: what `evaluate` uses (`evaluation.scoring.calibration_bones`).
2. `body_parts`: the paper's §3 calibration (`baselines.calibrate.calibrate`): a body-part
   forest trained on the training bodies' T-pose frames (their stored part labels), mean
   shift per joint, lengths from neighbouring joint distances, and a length model
   (`fit_length_model`) that weighs them against the height prior.

For a trained run it prints, per method, the calibration's length / radius error on the
test bodies and the model's mean joint error with those bones, beside the true bones. The
last stdout line is JSON.

    PYTHONPATH=. python tools/compare_calibration.py RUN_DIR [split=test] [train_bodies=300] [threads=2]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import torch

from cascade_torch.baselines.body_parts import BodyPartPoseEstimator, fit_part_classifier_chunks
from cascade_torch.baselines.calibrate import calibrate, fit_length_model, length_errors_cm
from cascade_torch.data.dataset import DepthDataset
from cascade_torch.evaluation.metrics import pose_metrics
from cascade_torch.evaluation.scoring import calibration_bones, predict, split_bodies
from cascade_torch.skeleton.definition import Skeleton
from cascade_torch.training.datamodule import DepthDataModule
from cascade_torch.training.loading import load_model

KINECT_V2_FX = 365.5  # the body-part forest's 120 pixel-metre radius was tuned at this focal length


def main(argv: List[str]) -> Dict[str, Any]:
    run = Path(argv[0])
    opts = dict(a.split("=", 1) for a in argv[1:])
    split, n_train = opts.get("split", "test"), int(opts.get("train_bodies", 300))
    torch.set_num_threads(int(opts.get("threads", 2)))
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run / "run_config.yaml")
    dm = DepthDataModule.from_config(cfg)
    ds = DepthDataset(dm.path, split=split, protocol=dm.protocol, verify="none")
    train = DepthDataset(dm.path, split="train", protocol=dm.protocol, verify="none")
    model = load_model(run / "model.safetensors").eval()
    sk = Skeleton.default()
    bs = int(cfg.model.get("eval_batch_size", 256))
    out: Dict[str, Any] = {"run": str(run), "split": split, "n_frames": len(ds)}

    def score(bones: torch.Tensor) -> float:
        p = predict(model, ds, bs, bones=bones)
        return float(pose_metrics(p["joints"], p["gt_joints"], sk)["mean_joint_error_cm"])

    p = predict(model, ds, bs)
    out["true_bones_cm"] = float(pose_metrics(p["joints"], p["gt_joints"], sk)["mean_joint_error_cm"])
    t0 = time.perf_counter()
    est_h, info = calibration_bones(ds, sk)
    out["height"] = {"length_error_cm": info["calibration_bone_error_cm"],
                     "radius_error_cm": info["calibration_radius_error_cm"], "seconds": time.perf_counter() - t0,
                     "mean_joint_error_cm": score(est_h)}

    # the paper's calibration: a T-pose body-part forest on training bodies
    t0 = time.perf_counter()
    t_uniq, _, t_bones = split_bodies(train)
    pick = np.unique(np.linspace(0, t_uniq.shape[0] - 1, min(n_train, t_uniq.shape[0])).round().astype(np.int64))
    tb = train.calibration_batch(t_uniq[pick])
    radius = 120.0 * float(ds.camera.fx) / KINECT_V2_FX
    clf = fit_part_classifier_chunks([(tb["depth"], tb["labels"])], radius=radius, seed=0)
    est = BodyPartPoseEstimator(clf, ds.camera, sk)
    true_tj = sk.joints(tb["q"].double(), t_bones[torch.as_tensor(pick)].double()).float()
    fitted = est.fit_offsets(tb["depth"], true_tj)
    lm = fit_length_model(est, tb["depth"], t_bones[torch.as_tensor(pick)], sk, ds.camera, joints=fitted["joints"])
    fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    uniq, inverse, true_b = split_bodies(ds)
    got = torch.stack([calibrate(ds.calibration_batch(uniq[i:i + 1])["depth"], ds.camera, est, sk, model=lm)
                       for i in range(uniq.shape[0])])
    e = length_errors_cm(got, true_b)
    out["body_parts"] = {"length_error_cm": e["length_error_cm"], "radius_error_cm": e["radius_error_cm"],
                         "fit_seconds": fit_s, "calibrate_ms_per_body": 1e3 * (time.perf_counter() - t0) / len(uniq),
                         "train_bodies": int(pick.shape[0]),
                         "mean_joint_error_cm": score(got[torch.as_tensor(inverse)].contiguous())}
    return out


if __name__ == "__main__":
    res = main(sys.argv[1:])
    for k in ("height", "body_parts"):
        r = res[k]
        print(f"{k}: bone length error {r['length_error_cm']:.2f} cm, radius {r['radius_error_cm']:.2f} cm, "
              f"mean joint error {r['mean_joint_error_cm']:.2f} cm (true bones {res['true_bones_cm']:.2f} cm)")
    print(json.dumps(res))
