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

import json
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Sequence, Tuple

import torch
from torch import Tensor

from .export import META_FILE, ExportError, verify_archive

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
    verify_archive(path)  # a damaged file is refused, never timed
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
