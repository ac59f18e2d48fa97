"""The `python -m cascade_torch.train` command line."""

import logging
from typing import Any, Mapping, Optional

from omegaconf import DictConfig

from ..config import CONF_DIR
from ..training.train import train
from ..evaluation.metrics import bones_text
from .args import run_job

log = logging.getLogger("cascade_torch.train")


def _summary(result: Mapping[str, Any]) -> str:
    f = result.get("files", {})
    return "\n".join([
        f"test ({result.get('protocol')}): mean joint error {result.get('mean_joint_error_cm', float('nan')):.2f} cm, "
        f"under 4 cm {result.get('frac_under_4cm', float('nan')):.2f}, under 6 cm "
        f"{result.get('frac_under_6cm', float('nan')):.2f}, bone length error "
        f"{result.get('bone_length_error_cm', float('nan')):.1e} cm, {result.get('n_frames')} frames; "
        f"training {result.get('train_time_s', 0.0):.1f} s, total {result.get('total_time_s', 0.0):.1f} s",
        bones_text(result),
        f"run folder:   {f.get('run_dir')}",
        f"model:        {f.get('model')}",
        f"checkpoint:   {f.get('checkpoint')}",
        f"metrics:      {f.get('metrics')}",
        f"per joint:    {f.get('per_joint_table')}",
        f"tensorboard:  tensorboard --logdir {f.get('tensorboard')}",
        f"evaluate:     python -m cascade_torch.evaluate checkpoint={f.get('model')}",
    ])


def main() -> None:
    """CLI entry (Hydra)."""
    import hydra

    @hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
    def _run(cfg: DictConfig) -> Optional[float]:
        result = run_job(train, cfg, log)
        if result.get("status") == "finished":
            print(_summary(result), flush=True)
        # The value a sweeper (e.g. Optuna) would minimise.
        return result.get("mean_joint_error_cm")

    _run()
