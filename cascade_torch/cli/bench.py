"""The `python -m cascade_torch.bench` command line."""

import io
import json
import os
import sys
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import torch

from ..runtime.bench import DEFAULT_CAMERA, load_model_file, measure, profile_stages, profile_table
from ..runtime.export import build_module, export_aoti, sample_frames, script_module
from ..testing.synthetic import synthetic_model
from .args import CliError, as_bool, error_line, expected_errors, optional_str, parse_overrides

SPEC = {
    "model": (optional_str, None),
    "checkpoint": (optional_str, None),
    "compiled": (optional_str, None),
    "batch_size": (int, 512),
    "threads": (int, 2),
    "seconds": (float, 3.0),
    "frames": (int, 8),
    "profile": (as_bool, False),
    "eager": (as_bool, True),
    "synthetic": (optional_str, None),
    "save_synthetic": (optional_str, None),
}


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parse_overrides(argv, SPEC, "cascade_torch.bench")
        try:
            # the fork-split batches need as many inter-op threads as parts (settable once, early)
            torch.set_num_interop_threads(max(1, args["threads"]))
        except RuntimeError:
            pass
        res = run(args)
    except expected_errors() as e:  # bad file, truncated, empty, damaged: one line, no traceback
        print(error_line(e), file=sys.stderr)
        return 2
    keys = ("fps_single_frame_1thread", "fps_batched", "batch_size", "ms_per_frame_p50", "ms_per_frame_p99",
            "threads")
    out = {k: res.get(k) for k in keys}
    out.update({k: v for k, v in res.items() if k not in keys})
    print(json.dumps(out))
    return 0


def run(args: Dict[str, Any]) -> Dict[str, Any]:
    given = [k for k in ("model", "checkpoint", "synthetic") if args[k] is not None]
    if len(given) != 1:
        raise CliError("cascade_torch.bench: give exactly one of model=FILE, checkpoint=PATH or "
                       "synthetic=paper|small")
    if args["batch_size"] < 1 or args["threads"] < 1 or args["frames"] < 1 or not args["seconds"] > 0:
        raise CliError("cascade_torch.bench: batch_size, threads, frames >= 1 and seconds > 0 expected")
    variants: Dict[str, Dict[str, Any]] = {}
    bs, th, sec = args["batch_size"], args["threads"], args["seconds"]
    if args["model"] is not None:
        m = load_model_file(Path(args["model"]))
        cam = m["meta"].get("camera", DEFAULT_CAMERA)
        frames = sample_frames(cam, args["frames"])
        batched = m["batch"] is None
        variants[m["kind"]] = measure(m["kind"], m["fn"], frames, bs, th, sec, batched=batched)
        main = m["kind"]
    else:
        if args["synthetic"] is not None:
            sizes = {"paper": dict(root_stages=5, torso_stages=10, limb_stages=5, n_trees=16, max_depth=15,
                                   n_features=400, n_samples=20000, n_jobs=2),
                     "small": dict(root_stages=2, torso_stages=3, limb_stages=2, n_trees=4, max_depth=8,
                                   n_features=64, n_samples=2000)}
            if args["synthetic"] not in sizes:
                raise CliError(f"synthetic must be one of {sorted(sizes)}, got {args['synthetic']!r}")
            print(f"building a synthetic {args['synthetic']}-sized model (random forests, timing only)", flush=True)
            model = synthetic_model(**sizes[args["synthetic"]])
            if args["save_synthetic"]:
                model.save(args["save_synthetic"])
        else:
            from ..training.loading import load_model

            model = load_model(Path(args["checkpoint"])).eval()
        frames = sample_frames(model.camera_dict, args["frames"])
        module = build_module(model).eval()
        buf = io.BytesIO()  # measure exactly what export writes: save and load the archive
        torch.jit.save(script_module(module, freeze=True), buf)
        buf.seek(0)
        scripted = torch.jit.load(buf)
        if args["eager"]:
            variants["eager"] = measure("eager", model, frames, bs, th, sec)
        variants["torchscript"] = measure("torchscript", scripted, frames, bs, th, sec)
        main = "torchscript"
        comp = args["compiled"]
        if comp is not None and comp.lower() != "false":
            if comp.lower() == "true":
                path = Path(os.environ.get("TMPDIR", "/tmp")) / f"cascade_bench_{os.getpid()}.pt2"
                export_aoti(module, path, frames)
            else:
                path = Path(comp)
            from torch._inductor import aoti_load_package

            pkg = aoti_load_package(str(path))
            variants["compiled"] = measure("compiled", lambda x: pkg(x), frames, bs, th, sec, batched=False)
        if args["profile"] and hasattr(module, "stages") and hasattr(module, "initial_pose"):
            print("one frame, one thread:")
            print(profile_table(profile_stages(module, frames)))
            per_thread = max(1, bs // th)
            print(f"\n{per_thread} frames on one thread (one part of the batched run), ms per frame:")
            print(profile_table(profile_stages(module, frames, repeats=3, batch=per_thread)))
    res = dict(variants[main])
    res.pop("variant", None)
    res.setdefault("fps_batched", None)
    res.setdefault("batch_size", bs)
    res.setdefault("threads", th)
    res["main"] = main
    res["variants"] = variants
    res["torch_version"] = torch.__version__
    res["cpu_count"] = os.cpu_count()
    return res
