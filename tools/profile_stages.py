"""Where a cascade fit spends its time, phase by phase, on a built dataset.

    python tools/profile_stages.py DATASET [+exp=depth15] [learner.kind=extra ...] [--stages N] [--json OUT]

Composes the `train` config with the given overrides (as `python -m cascade_torch.train`
does), fits the cascade on DATASET's train (and val) split in this process with the run's
`threads`, and times every phase exclusively (a phase nested in another is counted once,
in the inner one): targets, feature extraction (train and validation), tree fitting
(scikit-learn), out-of-bag prediction, forest conversion, the flat forests' predictions,
line search (its FK excluded), forward kinematics / Jacobians, the rest. The table it
prints is what the README's "Scaling out" profile lists; `--json` also writes it.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, Iterator, List, Tuple

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PHASES = ("targets", "features", "val_features", "tree_fit", "oob", "convert", "predict", "line_search", "fk",
          "other")


def _now() -> Tuple[float, float]:
    """(wall, CPU of every thread of this process) seconds."""
    return time.perf_counter(), time.process_time()


class Profile:
    """Exclusive wall and CPU seconds per phase: a phase entered inside another pauses the outer one.

    CPU seconds are what a shared machine cannot inflate much: on an idle machine a phase
    takes about its CPU seconds divided by the threads it keeps busy.
    """

    def __init__(self) -> None:
        self.seconds: Dict[str, float] = collections.defaultdict(float)
        self.cpu: Dict[str, float] = collections.defaultdict(float)
        self.stack: List[List[Any]] = []  # [phase, wall and CPU start of its current slice]

    def _close(self, entry: List[Any], now: Tuple[float, float]) -> None:
        self.seconds[entry[0]] += now[0] - entry[1][0]
        self.cpu[entry[0]] += now[1] - entry[1][1]

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        now = _now()
        if self.stack:
            self._close(self.stack[-1], now)
        self.stack.append([name, now])
        try:
            yield
        finally:
            end = _now()
            self._close(self.stack.pop(), end)
            if self.stack:
                self.stack[-1][1] = end

    def wrap(self, owner: Any, attr: str, name: Any) -> None:
        """Replace `owner.attr` by a timed version; `name` is a phase or a callable of the call's args."""
        fn = getattr(owner, attr)

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.phase(name(*args, **kwargs) if callable(name) else name):
                return fn(*args, **kwargs)

        setattr(owner, attr, timed)


def parse_args(argv: List[str], description: str) -> argparse.Namespace:
    """The command line both profilers take: a dataset, train overrides, --stages, --json."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("dataset", help="a built dataset folder")
    ap.add_argument("overrides", nargs="*", help="train config overrides, e.g. +exp=depth15 learner.kind=extra")
    ap.add_argument("--stages", type=int, default=None, help="fit only this many stages (default: all)")
    ap.add_argument("--json", default=None, help="also write the figures here")
    return ap.parse_args(argv)


def main(argv: List[str]) -> int:
    a = parse_args(argv, __doc__.split("\n\n")[0])

    import torch
    from hydra.utils import instantiate
    from omegaconf import OmegaConf
    from sklearn.ensemble._forest import BaseForest

    from cascade_torch.config.defaults import composed_defaults
    from cascade_torch.data.dataset import DepthDataset
    from cascade_torch.learners import forest
    from cascade_torch.model import cascade
    from cascade_torch.skeleton.definition import Skeleton

    cfg = composed_defaults("train", a.overrides)
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    prof = Profile()
    protocol = str(cfg.data.get("protocol") or "clip")
    train = DepthDataset(a.dataset, split="train", protocol=protocol)
    val = DepthDataset(a.dataset, split="val", protocol=protocol)
    # the fitter computes features for the train states, then for the validation states
    prof.wrap(cascade, "stage_features",
              lambda *a_, **k: "features" if a_[2].shape[0] == len(train) else "val_features")
    prof.wrap(BaseForest, "fit", "tree_fit")
    prof.wrap(forest, "oob_predictions", "oob")
    prof.wrap(forest.FlatForest, "from_sklearn", "convert")
    prof.wrap(cascade, "_as_restored", "convert")
    prof.wrap(forest.FlatForest, "forward", "predict")
    prof.wrap(cascade, "line_search", "line_search")
    for attr in ("frames", "joints", "joints_and_jacobian"):
        prof.wrap(Skeleton, attr, "fk")

    learner = instantiate(OmegaConf.to_container(cfg.learner, resolve=True))
    ccfg = instantiate(OmegaConf.to_container(cfg.model.cascade, resolve=True))
    t0 = time.perf_counter()
    fitter = cascade.CascadeFitter(ccfg, learner, train, val if len(val) else None)
    init_s = time.perf_counter() - t0
    n = fitter.n_stages if a.stages is None else min(a.stages, fitter.n_stages)
    obj = fitter.objective
    prof.wrap(obj, "target", "targets")
    per_stage = []
    t_fit, c_fit = _now()
    for _ in range(n):
        t = time.perf_counter()
        with prof.phase("other"):
            logs = fitter.fit_stage()
        per_stage.append({"stage": logs["stage"], "group": logs["group"], "seconds": time.perf_counter() - t,
                          "val_cm": logs.get("val", {}).get("mean_joint_error_cm")})
    total, cpu_total = (b - a for a, b in zip((t_fit, c_fit), _now()))
    rows = {p: prof.seconds.get(p, 0.0) for p in PHASES}
    cpu_rows = {p: prof.cpu.get(p, 0.0) for p in PHASES}
    print(f"{len(train)} train frames, {len(val)} val frames, {n} stages, overrides {a.overrides}")
    print(f"fitter init (mean shift, compact crops) {init_s:.1f} s; stages {total:.1f} s wall, {cpu_total:.1f} s CPU")
    print(f"{'phase':<14}{'wall s':>10}{'CPU s':>10}{'CPU share':>10}")
    for p, s in rows.items():
        print(f"{p:<14}{s:>10.1f}{cpu_rows[p]:>10.1f}{cpu_rows[p] / max(cpu_total, 1e-9):>10.1%}")
    last = per_stage[-1] if per_stage else {}
    print(f"last val error {last.get('val_cm')} cm")
    if a.json:
        Path(a.json).write_text(json.dumps({"overrides": a.overrides, "n_train": len(train), "n_stages": n,
                                            "init_s": init_s, "stages_s": total, "stages_cpu_s": cpu_total,
                                            "phases_s": rows, "phases_cpu_s": cpu_rows,
                                            "per_stage": per_stage}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
