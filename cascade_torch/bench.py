"""Speed benchmark of the estimator: one frame on one thread, and batched.

    python -m cascade_torch.bench model=FILE.ts            # an exported TorchScript file only
    python -m cascade_torch.bench model=FILE.pt2           # an AOTInductor package (batch 1)
    python -m cascade_torch.bench checkpoint=PATH [compiled=FILE.pt2|true] [profile=true]
        [batch_size=512] [threads=2] [seconds=3] [frames=8]

With a checkpoint it measures, in one run, the eager `CascadedPoseRegressor`, the
TorchScript export (built in memory exactly as `export` does) and, if given, an
AOTInductor package (`compiled=FILE.pt2`, or `compiled=true` to compile one now,
which takes minutes). Inputs are realistic: bodies rendered with `render.py` for the
model's camera (a flat blob if rendering is unavailable), cycled so that every call
sees a different frame. Each variant is warmed up, then timed for `seconds`:
single-frame latency percentiles with `torch.set_num_threads(1)`, and throughput on
batches of `batch_size` with `threads` threads, both as one call with `threads` intra-op
threads and as `threads` concurrent single-threaded calls on parts of the batch
(`fps_batched` is the better of the two; both are in the JSON). `profile=true` adds per-stage
tables (initialisation, FK, features, forest, update) of the TorchScript runtime, for one
frame and for one thread's part of a batch.

The last stdout line is JSON: `fps_single_frame_1thread`, `fps_batched`,
`batch_size`, `ms_per_frame_p50`, `ms_per_frame_p99`, `threads` of the main variant
(TorchScript, or the given model file), plus `variants` with every variant's figures.
"""

import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .export import (CliError, ExportError, META_FILE, as_bool, build_module, export_aoti, optional_str,
                     parse_overrides, script_module, sample_frames)

DEFAULT_CAMERA = {"width": 512, "height": 424, "fx": 365.5, "fy": 365.5, "cx": 255.5, "cy": 211.5,
                  "near": 0.5, "far": 4.5}


def _percentile(xs: Sequence[float], p: float) -> float:
    s = sorted(xs)
    if not s:
        return float("nan")
    k = min(len(s) - 1, max(0, int(round(p / 100.0 * (len(s) - 1)))))
    return s[k]


def time_single(fn: Callable[[Tensor], Any], frames: Tensor, seconds: float, warmup: int = 10,
                min_calls: int = 20) -> Dict[str, float]:
    """Latency of one frame at a time on one thread (frames cycled)."""
    torch.set_num_threads(1)
    n = frames.shape[0]
    singles = [frames[i: i + 1].contiguous() for i in range(n)]
    with torch.no_grad():
        for i in range(warmup):
            fn(singles[i % n])
        lat: List[float] = []
        t_end = time.perf_counter() + seconds
        i = 0
        t0 = time.perf_counter()
        while time.perf_counter() < t_end or len(lat) < min_calls:
            t = time.perf_counter()
            fn(singles[i % n])
            lat.append(time.perf_counter() - t)
            i += 1
        total = time.perf_counter() - t0
    return {"fps": len(lat) / total, "ms_p50": 1e3 * _percentile(lat, 50), "ms_p99": 1e3 * _percentile(lat, 99),
            "calls": len(lat)}


class ForkSplit(torch.nn.Module):
    """Runs a scripted estimator on `parts` slices of a batch in parallel (`torch.jit.fork`).

    The forked calls run on PyTorch's inter-op thread pool with the GIL released; with
    one intra-op thread each, every operation stays single-threaded.
    """

    parts: int

    def __init__(self, module: torch.nn.Module, parts: int) -> None:
        super().__init__()
        self.m = module
        self.parts = int(parts)

    def forward(self, x: Tensor) -> Tuple[Tensor, Tensor]:
        chunks = torch.tensor_split(x, self.parts)
        futs = [torch.jit.fork(self.m, c) for c in chunks]
        qs: List[Tensor] = []
        js: List[Tensor] = []
        for f in futs:
            q, j = torch.jit.wait(f)
            qs.append(q)
            js.append(j)
        return torch.cat(qs), torch.cat(js)


def time_batched(fn: Callable[[Tensor], Any], frames: Tensor, batch_size: int, threads: int, seconds: float,
                 warmup: int = 2, min_runs: int = 3, mode: str = "intra") -> Dict[str, float]:
    """Throughput on batches of `batch_size` frames with `threads` threads.

    mode "intra": one call on the whole batch, `torch.set_num_threads(threads)` (PyTorch
    splits each operation). mode "split": the batch is cut into `threads` parts that run
    concurrently through `ForkSplit` (a scripted module: `fn` must be a ScriptModule) with
    one intra-op thread each, so no operation waits for a descheduled worker thread,
    which on a loaded machine is the difference between a slowdown and a speed-up.
    """
    reps = -(-batch_size // frames.shape[0])
    batch = frames.repeat(reps, 1, 1)[:batch_size].contiguous()
    if mode == "intra" or threads == 1:
        torch.set_num_threads(threads)
        call = lambda: fn(batch)  # noqa: E731
    else:
        torch.set_num_threads(1)
        split = torch.jit.script(ForkSplit(fn, threads))
        call = lambda: split(batch)  # noqa: E731
    with torch.no_grad():
        for _ in range(warmup):
            call()
        runs: List[float] = []
        t_end = time.perf_counter() + seconds
        while time.perf_counter() < t_end or len(runs) < min_runs:
            t = time.perf_counter()
            call()
            runs.append(time.perf_counter() - t)
    med = _percentile(runs, 50)
    return {"fps": batch_size / med, "ms_per_batch_p50": 1e3 * med, "runs": len(runs)}


def load_model_file(path: Path) -> Dict[str, Any]:
    """A TorchScript (`.ts`/`.pt`) or AOTInductor (`.pt2`) file, with its metadata if present."""
    if not path.is_file():
        raise ExportError(f"model file {str(path)!r} does not exist")
    if path.suffix == ".pt2":
        from torch._inductor import aoti_load_package

        mod = aoti_load_package(str(path))
        meta_path = path.with_suffix(".json")
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        return {"fn": lambda x: mod(x), "meta": meta, "kind": "compiled", "batch": meta.get("aoti_batch", 1)}
    extra = {META_FILE: ""}
    try:
        mod = torch.jit.load(str(path), _extra_files=extra)
    except RuntimeError as e:
        raise ExportError(f"{path} is not a TorchScript file: {e}") from None
    meta = json.loads(extra[META_FILE]) if extra[META_FILE] else {}
    return {"fn": mod, "meta": meta, "kind": "torchscript", "batch": None}


def measure(name: str, fn: Callable[[Tensor], Any], frames: Tensor, batch_size: int, threads: int,
            seconds: float, single: bool = True, batched: bool = True) -> Dict[str, Any]:
    out: Dict[str, Any] = {"variant": name}
    if single:
        s = time_single(fn, frames, seconds)
        out.update(fps_single_frame_1thread=s["fps"], ms_per_frame_p50=s["ms_p50"], ms_per_frame_p99=s["ms_p99"],
                   single_calls=s["calls"])
    if batched:
        b = time_batched(fn, frames, batch_size, threads, seconds, mode="intra")
        out.update(fps_batched_intra_op=b["fps"])
        best = b
        if threads > 1 and isinstance(fn, torch.jit.ScriptModule):
            try:
                b2 = time_batched(fn, frames, batch_size, threads, seconds, mode="split")
            except RuntimeError as e:  # a module that cannot be wrapped: report the intra-op figure
                print(f"{name}: no fork-split run ({str(e).splitlines()[0]})", flush=True)
            else:
                out.update(fps_batched_split=b2["fps"])
                best = b2 if b2["fps"] > b["fps"] else b
        out.update(fps_batched=best["fps"], ms_per_batch_p50=best["ms_per_batch_p50"], batch_size=batch_size,
                   threads=threads)
    print(f"{name:12s} " + "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                     for k, v in out.items() if k != "variant"), flush=True)
    return out


# --------------------------------------------------------------------------- synthetic models
def synthetic_model(root_stages: int = 5, torso_stages: int = 10, limb_stages: int = 5, n_trees: int = 16,
                    max_depth: int = 15, n_features: int = 400, n_samples: int = 20000, seed: int = 0,
                    n_jobs: int = 1, objective: str = "pose_gradient", reuse: bool = True, step_scale: float = 0.02,
                    feature_mode: str = "depth_difference"):
    """A cascade of the requested size whose forests are fitted to random targets.

    For timing and for tests of the runtime only: its estimates mean nothing. The
    stages have the real structure (groups, DOF, Eq. 8 feature specs, FlatForests of
    `n_trees` trees of depth `max_depth` grown on `n_samples` samples of synthetic
    depth-difference features: mostly small, some +-97.5 m probe-off-body values), so
    op counts, tree sizes and memory match a trained model of that size. With
    `reuse`, stages with the same output size share one fitted forest (faster to build);
    `step_scale` sets the size of the leaf values (radians / metres); `feature_mode` is the
    stages' feature definition (see `features.combine_probes`).

    Returns:
        `CascadedPoseRegressor` (Kinect v2 camera).
    """
    import numpy as np

    from .camera import Camera
    from .cascade import CascadedPoseRegressor, CascadeConfig, Stage
    from .features import sample_features
    from .learners.forest import fit_forest
    from .skeleton import Skeleton

    skel = Skeleton.default()
    cfg = CascadeConfig(objective=objective, root_stages=root_stages, torso_stages=torso_stages,
                        limb_stages=limb_stages, n_features=n_features, seed=seed)
    model = CascadedPoseRegressor(Camera.kinect_v2(), objective, skel,
                                  config=dict(cfg.to_dict(), synthetic="random forests for timing only"))
    rng = np.random.default_rng(seed)
    cache: Dict[int, Any] = {}
    for i, g in enumerate(cfg.stage_groups()):
        dofs = skel.groups[g]
        D = len(dofs)
        if D not in cache or not reuse:
            X = rng.normal(0.0, 0.05, size=(n_samples, n_features)).astype(np.float32)
            off = rng.random((n_samples, n_features)) < 0.2
            X[off] = np.float32(97.5) * np.sign(rng.normal(size=int(off.sum()))).astype(np.float32)
            W = rng.normal(size=(n_features, D)).astype(np.float32) / np.sqrt(n_features)
            Y = (np.tanh(X * 5.0) @ W + 0.1 * rng.normal(size=(n_samples, D))).astype(np.float32) * step_scale
            cache[D] = fit_forest(X, Y, n_trees=n_trees, max_depth=max_depth, max_features=0.3, n_jobs=n_jobs,
                                  seed=seed + i)
        spec = sample_features(skel, g, n_features, generator=torch.Generator().manual_seed(seed * 1000 + i))
        model.stages.append(Stage(g, torch.tensor(dofs), spec, cache[D], 0.5, feature_mode=feature_mode))
    return model.eval()


# --------------------------------------------------------------------------- profile
def profile_stages(module: torch.nn.Module, frames: Tensor, repeats: int = 30, batch: int = 1) -> List[Dict[str, Any]]:
    """Time the parts of a scripted (not frozen) `FastCascade` on `batch` frames, one thread.

    Returns rows `{"part", "stage", "ms"}` (per frame): init, per fused stage FK /
    features / forest / update, final FK.
    """
    torch.set_num_threads(1)
    s = torch.jit.script(module.eval())
    d = frames.repeat(-(-batch // frames.shape[0]), 1, 1)[:batch].contiguous()
    padded = batch == 1

    def t(fn: Callable[[], Any]) -> float:
        for _ in range(3):
            fn()
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(repeats):
                fn()
            best = min(best, (time.perf_counter() - t0) / repeats)
        return best * 1e3 / batch

    rows: List[Dict[str, Any]] = []
    with torch.no_grad():
        rows.append({"part": "init (mean shift)", "stage": "-", "ms": t(lambda: s.initial_pose(d))})
        q, _ = s.initial_pose(d)
        zb = module.default_bones.unsqueeze(0).expand(batch, -1)
        if padded:
            dp = torch.constant_pad_nd(d, [1, 1, 1, 1], 100.0).view(1, -1)
            rows.append({"part": "pad image", "stage": "-",
                         "ms": t(lambda: torch.constant_pad_nd(d, [1, 1, 1, 1], 100.0))})
        else:
            dp = d.reshape(batch, -1)
        groups = module.meta.get("stage_groups", [])
        for i, st in enumerate(s.stages):
            name = "+".join(groups[i]) if i < len(groups) else str(i)
            T = st.frames(q, zb, padded)
            X = st.probe(T, dp, padded)
            rows.append({"part": "FK", "stage": f"{i} {name}", "ms": t(lambda: st.frames(q, zb, padded))})
            rows.append({"part": "features", "stage": f"{i} {name}", "ms": t(lambda: st.probe(T, dp, padded))})
            if module.stages[i].kind == 0:
                ids = st.leaves(X)
                rows.append({"part": "forest", "stage": f"{i} {name}", "ms": t(lambda: st.leaves(X))})
                rows.append({"part": "update", "stage": f"{i} {name}", "ms": t(lambda: st.update(q, ids))})
                q = st.update(q, ids)
            else:
                q = st(q, zb, dp, padded)
        rows.append({"part": "final FK", "stage": "-", "ms": t(lambda: s.joints(q))})
    return rows


def profile_table(rows: List[Dict[str, Any]]) -> str:
    """Markdown: totals per part, then per fused stage."""
    parts = ["init (mean shift)", "pad image", "FK", "features", "forest", "update", "final FK"]
    total = sum(r["ms"] for r in rows)
    lines = ["| part | ms per frame | share |", "|---|---:|---:|"]
    for p in parts:
        ms = sum(r["ms"] for r in rows if r["part"] == p)
        if ms:
            lines.append(f"| {p} | {ms:.3f} | {100 * ms / total:.0f} % |")
    lines.append(f"| **sum** | **{total:.3f}** | |")
    lines += ["", "| stage | FK | features | forest | update |", "|---|---:|---:|---:|---:|"]
    stages = []
    for r in rows:
        if r["stage"] != "-" and r["stage"] not in stages:
            stages.append(r["stage"])
    for sname in stages:
        cell = {r["part"]: r["ms"] for r in rows if r["stage"] == sname}
        lines.append(f"| {sname} | " + " | ".join(f"{cell.get(p, 0.0):.3f}" for p in ("FK", "features", "forest",
                                                                                     "update")) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- main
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
            from .module import load_model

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
    except (CliError, ExportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    keys = ("fps_single_frame_1thread", "fps_batched", "batch_size", "ms_per_frame_p50", "ms_per_frame_p99",
            "threads")
    out = {k: res.get(k) for k in keys}
    out.update({k: v for k, v in res.items() if k not in keys})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
