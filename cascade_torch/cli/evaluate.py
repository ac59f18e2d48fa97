"""The `python -m cascade_torch.evaluate` command line."""
import json
import logging
import sys

from omegaconf import DictConfig

from ..config import CONF_DIR
from ..evaluation.evaluate import evaluate
from .args import run_job

log = logging.getLogger("cascade_torch.evaluate")


def main() -> None:
    """CLI entry (Hydra)."""
    import hydra

    from ..evaluation.metrics import bones_text, summary_text

    @hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="evaluate")
    def _run(cfg: DictConfig) -> None:
        result = run_job(evaluate, cfg, log)
        sys.stderr.flush()
        print(bones_text(result))
        print(summary_text(result, f"{result['split']} split ({result['protocol']} protocol)"))
        print(f"per joint:    {result['per_joint_table']}")
        print(json.dumps(result), flush=True)

    _run()
