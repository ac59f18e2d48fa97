"""Where a cascade fit's memory goes: resident memory per phase and the size of what it keeps.

    python tools/profile_memory.py DATASET [+exp=depth15] [model/stages=s1_2_1 ...] [--stages N] [--json OUT]

Composes the `train` config with the given overrides (as `python -m cascade_torch.train`
does) and fits the cascade on DATASET's train (and val) split in this process, like
`tools/profile_stages.py`. For every phase (opening the depth of a split, the initial pose,
targets, feature extraction, tree fitting, out-of-bag prediction, forest conversion,
prediction, line search) it records the resident set size before and after and the peak
in between (Linux: `/proc/self/clear_refs` resets the kernel's high-water mark, `VmHWM`
reads it), and per stage the bytes of the objects that stay: the depth of each split held
in memory, the per-frame state, every stage's forest. Divided by the training frames,
this is the per-frame breakdown of the README's "Scaling out" section.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import json
import sys
from pathlib import Path
from typing import Any, Dict, Iterator, List

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from profile_stages import parse_args  # noqa: E402  (the same command line)

MB = 1024.0 ** 2


def _status_kb(key: str) -> int:
    """A `/proc/self/status` entry in KiB (VmRSS: now, VmHWM: the peak since the last reset)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def _reset_peak() -> None:
    # "5" resets the peak RSS (VmHWM) to the current RSS (Linux >= 4.0)
    Path("/proc/self/clear_refs").write_text("5")


class MemoryProfile:
    """Peak and end RSS per phase; a phase entered inside another counts towards both peaks."""

    def __init__(self) -> None:
        self.peak_mb: Dict[str, float] = collections.defaultdict(float)
        self.grow_mb: Dict[str, float] = collections.defaultdict(float)
        self.stack: List[List[Any]] = []  # [phase, RSS at entry (KiB), peak seen (KiB)]
        self.wrapped: List[Any] = []  # (owner, attribute, original), for `unwrap`

    def _seen(self) -> None:
        hwm = _status_kb("VmHWM")
        for e in self.stack:
            e[2] = max(e[2], hwm)

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        self._seen()
        rss = _status_kb("VmRSS")
        self.stack.append([name, rss, rss])
        _reset_peak()
        try:
            yield
        finally:
            self._seen()
            e = self.stack.pop()
            self.peak_mb[name] = max(self.peak_mb[name], e[2] / 1024.0)
            self.grow_mb[name] = max(self.grow_mb[name], (e[2] - e[1]) / 1024.0)
            _reset_peak()

    def wrap(self, owner: Any, attr: str, name: Any) -> None:
        fn = getattr(owner, attr)

        @functools.wraps(fn)
        def measured(*args: Any, **kwargs: Any) -> Any:
            with self.phase(name(*args, **kwargs) if callable(name) else name):
                return fn(*args, **kwargs)

        self.wrapped.append((owner, attr, fn))
        setattr(owner, attr, measured)

    def unwrap(self) -> None:
        """Put back what `wrap` replaced (last first)."""
        while self.wrapped:
            owner, attr, fn = self.wrapped.pop()
            setattr(owner, attr, fn)


def _nbytes(obj: Any) -> int:
    """Bytes of the tensors / arrays directly held by `obj` (a tensor, a CompactDepth, a module)."""
    import numpy as np
    import torch

    if obj is None:
        return 0
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, torch.nn.Module):
        return sum(_nbytes(b) for b in obj.buffers()) + sum(_nbytes(p) for p in obj.parameters())
    if hasattr(obj, "flat") and hasattr(obj, "offsets"):  # CompactDepth
        return sum(_nbytes(getattr(obj, k)) for k in ("flat", "offsets", "bboxes", "indices"))
    return 0


def main(argv: List[str]) -> int:
    a = parse_args(argv, __doc__.split("\n\n")[0])

    import torch

    from cascade_torch.config.defaults import composed_defaults

    cfg = composed_defaults("train", a.overrides)
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    prof = MemoryProfile()
    try:
        return _run(a, cfg, prof)
    finally:
        prof.unwrap()


def _run(a: argparse.Namespace, cfg: Any, prof: MemoryProfile) -> int:
    """The fit of `main`, measured by `prof`."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf
    from sklearn.ensemble._forest import BaseForest

    from cascade_torch.data.compact import CompactDepth, SpilledDepth
    from cascade_torch.data.dataset import DepthDataset
    from cascade_torch.learners import forest
    from cascade_torch.model import cascade

    rss0 = _status_kb("VmRSS") / 1024.0
    protocol = str(cfg.data.get("protocol") or "clip")
    train = DepthDataset(a.dataset, split="train", protocol=protocol)
    val = DepthDataset(a.dataset, split="val", protocol=protocol)
    n_train, n_val = len(train), len(val)
    prof.wrap(CompactDepth, "from_dataset", lambda ds, *a_, **k: f"depth_{ds.split}")
    prof.wrap(SpilledDepth, "from_dataset", lambda ds, *a_, **k: f"depth_{ds.split}")
    prof.wrap(cascade, "root_mode", "init_pose")
    prof.wrap(cascade, "stage_features",
              lambda *a_, **k: "features" if a_[2].shape[0] == n_train else "val_features")
    prof.wrap(BaseForest, "fit", "tree_fit")
    prof.wrap(forest, "oob_predictions", "oob")
    prof.wrap(forest.FlatForest, "from_sklearn", "convert")
    prof.wrap(forest.FlatForest, "forward", "predict")
    prof.wrap(cascade, "line_search", "line_search")
    learner = instantiate(OmegaConf.to_container(cfg.learner, resolve=True))
    ccfg = instantiate(OmegaConf.to_container(cfg.model.cascade, resolve=True))
    with prof.phase("fitter_init"):
        fitter = cascade.CascadeFitter(ccfg, learner, train, val if n_val else None,
                                       depth_store=str(cfg.model.get("depth_store", "memory")),
                                       spill_dir=cfg.model.get("spill_dir"))
        prof.wrap(fitter.objective, "target", "targets")
    kept: Dict[str, float] = {
        "depth_train": _nbytes(fitter.train.depth) / MB,
        "depth_val": _nbytes(fitter.val.depth) / MB if fitter.val is not None else 0.0,
        "frame_arrays_train": sum(_nbytes(x) for x in (fitter.train.q_star, fitter.train.bones,
                                                       fitter.train.joints)) / MB,
        "track_state_train": sum(_nbytes(x) for x in (fitter._train.state, fitter._train.state0,
                                                      fitter._train.star, fitter._train.gt)) / MB,
    }
    n = fitter.n_stages if a.stages is None else min(a.stages, fitter.n_stages)
    per_stage = []
    for _ in range(n):
        with prof.phase("stage"):
            logs = fitter.fit_stage()
        st = fitter.model.stages[-1]
        reg = st.regressor
        buf = {k: _nbytes(b) for k, b in reg.named_buffers()}
        per_stage.append({"stage": logs["stage"], "group": logs["group"], "forest_mb": _nbytes(reg) / MB,
                          "forest_buffers_mb": {k: v / MB for k, v in sorted(buf.items(), key=lambda kv: -kv[1])
                                                if v > 0.01 * MB},
                          "n_leaves": int(reg.leaf_value.shape[0]), "out_dim": int(reg.leaf_value.shape[1]),
                          "rss_mb": _status_kb("VmRSS") / 1024.0})
    forests = sum(s["forest_mb"] for s in per_stage)
    print(f"{n_train} train frames, {n_val} val frames, {n} stages, overrides {a.overrides}")
    print(f"RSS at start {rss0:.0f} MB, at the end {_status_kb('VmRSS') / 1024.0:.0f} MB")
    print(f"{'phase':<14}{'peak MB':>10}{'rise MB':>10}{'rise KB/frame':>15}")
    for p in prof.peak_mb:
        print(f"{p:<14}{prof.peak_mb[p]:>10.0f}{prof.grow_mb[p]:>10.0f}{prof.grow_mb[p] * 1024 / n_train:>15.1f}")
    print("kept (MB, KB per training frame):")
    for k, v in kept.items():
        print(f"  {k:<20}{v:>9.1f}{v * 1024 / n_train:>9.2f}")
    print(f"  {'forests':<20}{forests:>9.1f}{forests * 1024 / n_train:>9.2f}  ({n} stages)")
    for s in per_stage:
        top = ", ".join(f"{k} {v:.1f}" for k, v in list(s["forest_buffers_mb"].items())[:5])
        print(f"  stage {s['stage']:>2} {s['group']:<10} {s['forest_mb']:7.1f} MB, {s['n_leaves']} leaves x "
              f"{s['out_dim']}, RSS after {s['rss_mb']:.0f} MB; {top}")
    if a.json:
        Path(a.json).write_text(json.dumps({"overrides": a.overrides, "n_train": n_train, "n_val": n_val,
                                            "peak_mb": prof.peak_mb, "rise_mb": prof.grow_mb, "kept_mb": kept,
                                            "per_stage": per_stage}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
