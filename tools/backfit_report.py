"""Back-fit a finished run in memory and print, per epoch, the training frames' error both ways.

    python tools/backfit_report.py RUN_DIR [epochs=6] [lr=0.001] [batch_size=256] [patience=10] [reroute_every=0]

Rebuilds the run's data and fitter from `RUN_DIR/run_config.yaml`, restores the stages of
`RUN_DIR/checkpoints/last.ckpt` and runs `CascadeFitter.backfit` on them (nothing is written).
Every epoch line gives the training frames' mean joint error (cm, true bones) with the routing
held where the fitted cascade sent them (what the back-fit minimises) and with it recomputed from
the new poses (what the model does on them), and the validation errors likewise. The last line is
one JSON object with the curves. A checkpoint that is already back-fitted starts from its
back-fitted leaves.
"""
from __future__ import annotations

import json
import sys
from typing import Any, Dict, List

import torch


def main(argv: List[str]) -> int:
    if not argv or "=" in argv[0]:
        print(__doc__)
        return 2
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from cascade_torch.evaluation.metrics import exact_mean
    from cascade_torch.io.checkpoint import load_checkpoint
    from cascade_torch.model.backfit import BackfitConfig, replay
    from cascade_torch.training.datamodule import DepthDataModule
    from cascade_torch.training.module import CascadeModule

    run = argv[0]
    given: Dict[str, Any] = dict(a.split("=", 1) for a in argv[1:])
    defaults = BackfitConfig()
    cfg = BackfitConfig(**{k: type(getattr(defaults, k))(v) for k, v in given.items()})
    torch.set_num_threads(1)
    conf = OmegaConf.load(f"{run}/run_config.yaml")
    dm = DepthDataModule.from_config(conf)
    dm.prepare_data()
    dm.setup("fit")
    module = CascadeModule(cascade=instantiate(conf.model.cascade), learner=instantiate(conf.learner))
    module.setup(dm, "fit")
    module.load_state_dict(load_checkpoint(f"{run}/checkpoints/last.ckpt")["module"])
    fitter = module.fitter
    tr = fitter._train

    def replayed_train_error() -> float:
        state, _ = replay(fitter.objective, list(fitter.model.stages), tr.state0, tr.frames, fitter.camera)
        J = fitter.objective.joints(state, tr.frames.bones)
        return exact_mean((J.double() - tr.gt.double()).norm(dim=-1)) * 100.0

    rows: List[Dict[str, float]] = []

    def on_epoch(logs: Dict[str, Any]) -> None:
        # the validation callback has just put this epoch's leaves into the stages
        row = {"epoch": logs["epoch"], "train_fixed_cm": logs["train_error_cm"],
               "train_replayed_cm": replayed_train_error(), "val_fixed_cm": logs.get("val_error_cm_fixed", float("nan")),
               "val_replayed_cm": logs.get("val_error_cm", float("nan"))}
        rows.append(row)
        print("epoch {epoch}: train {train_fixed_cm:.3f} cm routing held, {train_replayed_cm:.3f} cm recomputed; "
              "val {val_fixed_cm:.3f} / {val_replayed_cm:.3f} cm".format(**row), flush=True)

    out = fitter.backfit(cfg, on_epoch=on_epoch)
    print(json.dumps({"run": run, "config": vars(cfg), "best_epoch": out["best_epoch"], "curve": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
