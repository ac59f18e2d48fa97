"""The `python -m cascade_torch.train` command line."""

import logging
import sys
from typing import Any, Mapping, Optional

from omegaconf import DictConfig

from ..config import CONF_DIR
from ..training.train import train

log = logging.getLogger("cascade_torch.train")
def _summary(result: Mapping[str, Any]) -> str:
    f = result.get("files", {})
    return "\n".join([
        f"test ({result.get('protocol')}): mean joint error {result.get('mean_joint_error_cm', float('nan')):.2f} cm, "
        f"under 4 cm {result.get('frac_under_4cm', float('nan')):.2f}, under 6 cm "
        f"{result.get('frac_under_6cm', float('nan')):.2f}, bone length error "
        f"{result.get('bone_length_error_cm', float('nan')):.1e} cm, {result.get('n_frames')} frames; "
        f"training {result.get('train_time_s', 0.0):.1f} s, total {result.get('total_time_s', 0.0):.1f} s",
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

    from ..config.constraints import ConfigError
    from .args import error_line, expected_errors

    @hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
    def _run(cfg: DictConfig) -> Optional[float]:
        try:
            result = train(cfg)
        except ConfigError as e:
            log.error("bad config: %s", e)
            print(f"error: bad config value: {e}", file=sys.stderr)
            sys.exit(2)
        except expected_errors() as e:  # a damaged or unreadable file met after the config checks
            log.error("%s", e)
            print(error_line(e), file=sys.stderr)
            sys.exit(2)
        if result.get("status") == "finished":
            print(_summary(result), flush=True)
        # The value a sweeper (e.g. Optuna) would minimise.
        return result.get("mean_joint_error_cm")

    _run()
