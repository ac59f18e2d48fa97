"""Train and score the Kinect-like baseline (§5.3) and the §3 subject calibration.

1. Kinect-like baseline: a body-part forest (`baselines.body_parts`) is fitted on
   rendered frames (procedural poses, sampled bodies and placements; or the train
   split of a dataset folder with `data=DIR`), streamed in chunks so that only the
   sampled pixels' features stay in memory; the joint offsets are learned on the
   first `offset_frames` of them. Held-out frames (other procedural seeds, other
   bodies; or the dataset's test split) are scored: per-pixel part accuracy on the
   classified pixels, and `metrics.pose_metrics` of the mean-shift joints.
2. Calibration: a second forest trained on rendered T-poses of `tpose_train`
   bodies, a length model fitted on them, then `calibrate` on one T-pose frame of
   each of `tpose_test` new bodies: mean absolute length / radius errors (cm),
   beside the joint distances alone, the height prior alone and the default bones.

Progress bars go to stderr (`progress=false` turns them off); a short summary for a
person, then one JSON object as the last line, go to stdout. Settings are `key=value`
arguments:

    PYTHONPATH=. python tools/eval_baselines.py [train_frames=240] [test_frames=50]
        [tpose_train=40] [tpose_test=16] [seed=0] [noise=false] [data=DIR] [threads=2] [progress=true]
        [clf.n_trees=6] [clf.n_per_image=400] [clf.radius=120] [est.n_points=2048] ...

`clf.*` are `fit_part_classifier_chunks` keywords, `est.*` `BodyPartPoseEstimator` ones;
the T-pose forest takes the `clf.*` settings overridden by `tclf.*` ones.
"""

from __future__ import annotations

import ast
import json
import sys
import time
from typing import Any, Dict, Iterator, List, Tuple

import torch
from tqdm.auto import tqdm

from cascade_torch.baselines.body_parts import (
    BodyPartPoseEstimator,
    fit_part_classifier_chunks,
    synthetic_frames,
)
from cascade_torch.skeleton.body import BodyModel
from cascade_torch.baselines.calibrate import (
    bones_from_joints,
    calibrate,
    default_height,
    fit_length_model,
    foreground_height,
    length_errors_cm,
    tpose_frames,
)
from cascade_torch.camera.pinhole import Camera
from cascade_torch.evaluation.metrics import pose_metrics, summary_text
from cascade_torch.skeleton.definition import LENGTH_NAMES, Skeleton

DEFAULTS: Dict[str, Any] = {
    "train_frames": 240, "test_frames": 50, "offset_frames": 40, "chunk": 40,
    "tpose_train": 40, "tpose_test": 16, "seed": 0, "noise": False, "data": None, "protocol": "clip",
    "threads": 2, "progress": True,
}


def parse(argv: List[str]) -> Tuple[Dict[str, Any], Dict[str, Any], Dict[str, Any], Dict[str, Any]]:
    """`key=value` arguments -> (settings, clf kwargs, est kwargs, T-pose clf kwargs)."""
    cfg, clf, est, tclf = dict(DEFAULTS), {}, {}, {}
    for a in argv:
        if "=" not in a:
            raise SystemExit(f"eval_baselines: expected key=value, got {a!r}")
        k, v = a.split("=", 1)
        try:
            val: Any = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            val = {"true": True, "false": False, "null": None, "none": None}.get(v.lower(), v)
        if k.startswith("clf."):
            clf[k[4:]] = val
        elif k.startswith("est."):
            est[k[4:]] = val
        elif k.startswith("tclf."):
            tclf[k[5:]] = val
        elif k in cfg:
            cfg[k] = val
        else:
            raise SystemExit(f"eval_baselines: unknown setting {k!r}; known: {sorted(cfg)} and clf.*, est.*, tclf.*")
    return cfg, clf, est, tclf


def frames_source(cfg: Dict[str, Any], split: str, n: int, seed: int, camera: Camera,
                  noise) -> Iterator[Dict[str, torch.Tensor]]:
    """Chunks of frames: rendered procedural ones, or evenly spaced ones of a dataset split."""
    step = int(cfg["chunk"])
    if cfg["data"]:
        from cascade_torch.data.dataset import DepthDataset

        ds = DepthDataset(cfg["data"], split=split, protocol=cfg["protocol"])
        if len(ds) == 0:
            raise SystemExit(f"eval_baselines: split {split!r} of {cfg['data']} (protocol {cfg['protocol']!r}) "
                             f"has no frames")
        idx = torch.linspace(0, len(ds) - 1, min(n, len(ds))).round().long()
        for s in range(0, idx.numel(), step):
            b = ds.batch(idx[s:s + step])
            yield {k: b[k] for k in ("depth", "labels", "joints", "bones")}
        return
    for i, s in enumerate(range(0, n, step)):
        yield synthetic_frames(min(step, n - s), seed=seed * 1000 + i, camera=camera, noise=noise)


def _chunks(n: int, step: int) -> int:
    return -(-int(n) // int(step))


def main(argv: List[str]) -> Dict[str, Any]:
    cfg, clf_kw, est_kw, tclf_kw = parse(argv)
    quiet = not cfg["progress"]
    torch.set_num_threads(int(cfg["threads"]))
    t_all = time.perf_counter()
    sk = Skeleton.default()
    noise = None
    if cfg["noise"]:
        from cascade_torch.render.noise import KinectNoise

        noise = KinectNoise()
    camera = Camera.kinect_v2()
    if cfg["data"]:
        from cascade_torch.data.dataset import DepthDataset

        camera = DepthDataset(cfg["data"], split="train", protocol=cfg["protocol"]).camera
    T: Dict[str, float] = {"render_s": 0.0}
    seed = int(cfg["seed"])
    clf_kw.setdefault("seed", seed)

    # ---------------------------------------------------------------- Kinect-like baseline
    keep: List[Dict[str, torch.Tensor]] = []
    kept = 0

    def train_chunks():
        nonlocal kept
        it = frames_source(cfg, "train", int(cfg["train_frames"]), 2 * seed + 1, camera, noise)
        bar = tqdm(total=_chunks(cfg["train_frames"], cfg["chunk"]), desc="baseline: render + fit", unit="chunk",
                   disable=quiet)
        while True:
            t0 = time.perf_counter()
            try:
                c = next(it)
            except StopIteration:
                bar.close()
                return
            T["render_s"] += time.perf_counter() - t0
            if kept < int(cfg["offset_frames"]):
                take = min(int(cfg["offset_frames"]) - kept, c["depth"].shape[0])
                keep.append({k: v[:take] for k, v in c.items()})
                kept += take
            yield c["depth"], c["labels"]
            bar.update(1)

    t0 = time.perf_counter()
    clf = fit_part_classifier_chunks(train_chunks(), **clf_kw)
    T["fit_classifier_s"] = time.perf_counter() - t0 - T["render_s"]
    est = BodyPartPoseEstimator(clf, camera, sk, **est_kw)
    t0 = time.perf_counter()
    est.fit_offsets(torch.cat([k["depth"] for k in keep]), torch.cat([k["joints"] for k in keep]))
    T["fit_offsets_s"] = time.perf_counter() - t0
    del keep

    preds, gts, correct, total, per_class_hit, per_class_n = [], [], 0, 0, torch.zeros(23), torch.zeros(23)
    infer_s, n_test = 0.0, 0
    for c in tqdm(frames_source(cfg, "test", int(cfg["test_frames"]), 2 * seed + 2, camera, noise),
                  total=_chunks(cfg["test_frames"], cfg["chunk"]), desc="baseline: test", unit="chunk",
                  disable=quiet):
        t0 = time.perf_counter()
        pts, valid, probs, pos = est.pixel_probabilities(c["depth"])
        modes, mass = est.surface_modes(pts, valid, probs)
        J = est.finish(modes, mass, pts, valid)
        infer_s += time.perf_counter() - t0
        n_test += c["depth"].shape[0]
        lab = c["labels"].reshape(c["labels"].shape[0], -1).gather(1, pos).long()
        hit = (probs.argmax(-1) == lab) & valid
        correct += int(hit.sum())
        total += int(valid.sum())
        per_class_n += torch.bincount(lab[valid], minlength=23)[:23].float()
        per_class_hit += torch.bincount(lab[hit], minlength=23)[:23].float()
        preds.append(J)
        gts.append(c["joints"].float())
    pred, gt = torch.cat(preds), torch.cat(gts)
    m = pose_metrics(pred, gt, sk)
    present = per_class_n[1:] > 0
    out: Dict[str, Any] = {
        "baseline": "kinect_like_body_parts",
        "pixel_accuracy": correct / max(total, 1),
        "pixel_accuracy_class_mean": float((per_class_hit[1:][present] / per_class_n[1:][present]).mean()),
        "majority_class_rate": float(per_class_n[1:].max() / per_class_n[1:].sum()),
        "n_test_pixels": total,
        **m,
        "median_frame_error_cm": float((pred - gt).norm(dim=-1).mean(-1).median() * 100),
    }
    T["ms_per_frame"] = 1000.0 * infer_s / max(n_test, 1)

    # ---------------------------------------------------------------- §3 calibration
    t0 = time.perf_counter()
    tr = tpose_frames(int(cfg["tpose_train"]), seed=2 * seed + 101, camera=camera, noise=noise)
    te = tpose_frames(int(cfg["tpose_test"]), seed=2 * seed + 102, camera=camera, noise=noise)
    T["render_s"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    tkw = dict(clf_kw, **tclf_kw)
    tpose_est = BodyPartPoseEstimator(fit_part_classifier_chunks([(tr["depth"], tr["labels"])], **tkw), camera, sk,
                                      **est_kw)
    fitted = tpose_est.fit_offsets(tr["depth"], tr["joints"])
    model = fit_length_model(tpose_est, tr["depth"], tr["bones"], sk, camera, joints=fitted["joints"])
    T["calibration_fit_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    got = torch.stack([calibrate(te["depth"][i], camera, tpose_est, sk, model=model)
                       for i in tqdm(range(te["depth"].shape[0]), desc="calibrate", unit="subject", disable=quiet)])
    T["calibrate_ms_per_subject"] = 1000.0 * (time.perf_counter() - t0) / te["depth"].shape[0]
    joints = tpose_est(te["depth"])
    raw = torch.stack([bones_from_joints(joints[i], sk) for i in range(joints.shape[0])])
    h = foreground_height(te["depth"], camera)
    nl = len(LENGTH_NAMES)
    prior = sk.default_bones().unsqueeze(0) * (h / default_height(sk)).unsqueeze(1)
    truth = te["bones"]
    e = length_errors_cm(got, truth)
    base = length_errors_cm(sk.default_bones().expand_as(truth), truth)
    out["calibration"] = {
        "length_error_cm": e["length_error_cm"],
        "max_length_error_cm": e["max_length_error_cm"],
        "radius_error_cm": e["radius_error_cm"],
        "per_length_error_cm": {n: float(v) for n, v in
                                zip(LENGTH_NAMES, ((got - truth)[:, :nl].abs().mean(0) * 100).tolist())},
        "length_error_cm_joints_only": length_errors_cm(raw, truth)["length_error_cm"],
        "length_error_cm_height_prior_only": length_errors_cm(prior, truth)["length_error_cm"],
        "length_error_cm_default_bones": base["length_error_cm"],
        "radius_error_cm_default_bones": base["radius_error_cm"],
        "tpose_joint_error_cm": float((joints - te["joints"]).norm(dim=-1).mean() * 100),
        "height_error_cm": float((h.double() - BodyModel(sk).height(truth.double())).abs().mean() * 100),
        "n_subjects": int(truth.shape[0]),
        "model": model.tolist(),
    }
    T["total_s"] = time.perf_counter() - t_all
    out["timings"] = T
    out["config"] = {**cfg, "clf": clf_kw, "est": est_kw, "tclf": tclf_kw,
                     "classifier_backend": clf.backend, "threads": torch.get_num_threads()}
    return out


def summary(out: Dict[str, Any]) -> str:
    """The figures a person reads first (the JSON line holds them all)."""
    c = out["calibration"]
    return "\n".join([
        summary_text(out, "Kinect-like baseline") + f", pixel accuracy {out['pixel_accuracy']:.2f}",
        f"calibration: bone length error {c['length_error_cm']:.2f} cm (default bones "
        f"{c['length_error_cm_default_bones']:.2f} cm), {c['n_subjects']} subjects; "
        f"total {out['timings']['total_s']:.1f} s",
    ])


if __name__ == "__main__":
    result = main(sys.argv[1:])
    sys.stderr.flush()
    print(summary(result))
    print(json.dumps(result))
