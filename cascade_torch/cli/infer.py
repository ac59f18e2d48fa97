"""The `python -m cascade_torch.infer` command line."""

import json
import sys
from pathlib import Path
from typing import Optional, Sequence

import torch

from ..camera.depth_io import list_inputs
from ..evaluation.tracking import evaluate_tracking
from ..runtime.infer import CAMERA_KEYS, Estimator, resolve_camera, run_inference
from .args import CliError, as_bool, error_line, expected_errors, optional_str, parse_overrides

SPEC = {
    "model": (Path, ...),
    "init_model": (optional_str, None),
    "input": (optional_str, None),
    "out": (optional_str, None),
    "tracking": (as_bool, False),
    "camera": (optional_str, None),
    **{f"camera.{k}": ((int if k in ("width", "height") else float), None) for k in CAMERA_KEYS},
    "background": (optional_str, None),
    "calibrate": (optional_str, None),
    "units": (str, "auto"),
    "near": (lambda v: None if v in ("null", "") else float(v), None),
    "far": (lambda v: None if v in ("null", "") else float(v), None),
    "min_pixels": (int, 300),
    "floor": (as_bool, True),
    "quality": (as_bool, True),
    "overlay": (as_bool, True),
    "video": (as_bool, False),
    "fps": (float, 30.0),
    "max_jump": (float, 0.5),
    "reinit_every": (int, 0),
    "threads": (int, 1),
    "dataset": (optional_str, None),
    "split": (str, "test"),
    "protocol": (str, "clip"),
    "max_frames": (int, 2000),
    "resequence": (as_bool, True),
    "progress": (as_bool, True),
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        a = parse_overrides(argv, SPEC, "cascade_torch.infer")
        torch.set_num_threads(max(1, a["threads"]))
        model = Estimator(a["model"])
        if a["init_model"] is not None:
            model.set_start(Estimator(Path(a["init_model"])))
        overrides = {k: a[f"camera.{k}"] for k in CAMERA_KEYS if a[f"camera.{k}"] is not None}
        if a["camera"] is not None or overrides:
            model.set_camera(resolve_camera(model.camera, a["camera"], overrides))
        if a["dataset"] is not None:
            every = sorted({0, 10, a["reinit_every"]})
            res = evaluate_tracking(model, Path(a["dataset"]), a["split"], a["protocol"], a["max_frames"],
                                    max_jump=a["max_jump"], reinit_every=every, progress=a["progress"],
                                    resequence=a["resequence"])
        else:
            if a["input"] is None or a["out"] is None:
                raise CliError("cascade_torch.infer: input=PATH and out=DIR are required (or dataset=PATH)")
            res = run_inference(model, list_inputs(a["input"]), Path(a["out"]), tracking=a["tracking"],
                                background=Path(a["background"]) if a["background"] else None, units=a["units"],
                                near=a["near"], far=a["far"], min_pixels=a["min_pixels"], overlay=a["overlay"],
                                video=a["video"], fps=a["fps"], max_jump=a["max_jump"],
                                reinit_every=a["reinit_every"], progress=a["progress"], floor=a["floor"],
                                calibrate=Path(a["calibrate"]) if a["calibrate"] else None,
                                quality=a["quality"])
            for n in res["notes"]:
                print(f"note: {n}", file=sys.stderr)
    except expected_errors() as e:  # bad file, truncated, empty, damaged: one line, no traceback
        print(error_line(e), file=sys.stderr)
        return 2
    print(json.dumps(res))
    return 0
