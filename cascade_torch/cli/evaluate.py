"""The `python -m cascade_torch.evaluate` command line."""
import json
import logging
import sys

from omegaconf import DictConfig

from ..config import CONF_DIR
from ..evaluation.evaluate import evaluate

log = logging.getLogger("cascade_torch.evaluate")


def main() -> None:
    """CLI entry (Hydra)."""
    import hydra

    from ..config.constraints import ConfigError
    from .args import error_line, expected_errors
    from ..evaluation.metrics import summary_text

    @hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="evaluate")
    def _run(cfg: DictConfig) -> None:
        try:
            result = evaluate(cfg)
        except ConfigError as e:
            log.error("bad config: %s", e)
            print(f"error: bad config value: {e}", file=sys.stderr)
            sys.exit(2)
        except expected_errors() as e:  # a damaged or unreadable file met after the config checks
            log.error("%s", e)
            print(error_line(e), file=sys.stderr)
            sys.exit(2)
        sys.stderr.flush()
        print(summary_text(result, f"{result['split']} split ({result['protocol']} protocol)"))
        print(f"per joint:    {result['per_joint_table']}")
        print(json.dumps(result), flush=True)

    _run()
