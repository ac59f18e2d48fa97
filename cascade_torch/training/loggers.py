"""The TensorBoard logger: scalars, hyper-parameters and pictures of a run.
"""

import math
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Union

import torch

from ..io.atomic import PathLike


class TensorBoardLogger:
    """TensorBoard event files through `torch.utils.tensorboard.SummaryWriter`.

    Scalars go under their flattened log keys (e.g. `train/error_cm/torso`);
    `log_hyperparams` writes the HParams plugin's experiment and session
    summaries into this run's own folder so that the runs of a sweep line up in
    one table next to their scalars. On resume the writer purges events logged
    at or after `purge_step` by the killed process (TensorBoard's own rule).

    Args:
        save_dir: the run folder; events go to `<save_dir>/<name>`.
        name: sub-folder of the event files.
        flush_secs: how often the writer flushes to disk.
    """

    def __init__(self, save_dir: PathLike, name: str = "tensorboard", flush_secs: int = 10) -> None:
        self.save_dir = Path(save_dir)
        self.name = name
        self.flush_secs = int(flush_secs)
        self._writer = None
        self._purge_step: Optional[int] = None

    @property
    def log_dir(self) -> Path:
        return self.save_dir / self.name if self.name else self.save_dir

    def set_purge_step(self, step: Optional[int]) -> None:
        """Purge events at steps >= `step` when the writer opens (used on resume)."""
        self._purge_step = step

    @property
    def experiment(self):
        """The underlying `SummaryWriter` (opened on first use)."""
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self.log_dir.mkdir(parents=True, exist_ok=True)
            self._writer = SummaryWriter(str(self.log_dir), flush_secs=self.flush_secs,
                                         purge_step=self._purge_step)
        return self._writer

    def log_metrics(self, metrics: Mapping[str, Any], step: int) -> None:
        for k, v in flatten_logs(metrics).items():
            if math.isfinite(v):
                self.experiment.add_scalar(k, v, global_step=step)

    def log_text(self, tag: str, text: str, step: int = 0) -> None:
        # Indented by four spaces TensorBoard's markdown shows it verbatim (YAML keeps its shape).
        self.experiment.add_text(tag, "\n".join("    " + line for line in text.splitlines()), global_step=step)

    def log_image(self, tag: str, image, step: int) -> None:
        """`image`: (H, W, 3) uint8 RGB array or tensor."""
        import numpy as np

        arr = np.asarray(image)
        self.experiment.add_image(tag, arr, global_step=step, dataformats="HWC")

    def log_hyperparams(self, params: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        """Record `params` (flat) with the final `metrics` for the HParams dashboard."""
        from torch.utils.tensorboard.summary import hparams

        clean: Dict[str, Union[int, float, str, bool]] = {}
        for k, v in params.items():
            if isinstance(v, (bool, int, float, str)):
                clean[k] = v
            elif v is None:
                clean[k] = "null"
            else:
                clean[k] = str(v)
        finite = {f"hparams/{k}": float(v) for k, v in metrics.items()
                  if isinstance(v, (int, float)) and math.isfinite(float(v))}
        exp, ssi, sei = hparams(clean, finite)
        w = self.experiment.file_writer
        w.add_summary(exp)
        w.add_summary(ssi)
        w.add_summary(sei)
        for k, v in finite.items():
            self.experiment.add_scalar(k, v, global_step=0)

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def finalize(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def flatten_logs(logs: Mapping[str, Any], prefix: str = "", sep: str = "/") -> Dict[str, float]:
    """Flatten nested stage logs to `{"a/b": float}`, keeping only finite-able numbers.

    Strings and other non-numeric entries are dropped (they are kept, unflattened,
    in the trainer's history); tensors with one element become floats.
    """
    out: Dict[str, float] = {}
    for k, v in logs.items():
        key = f"{prefix}{sep}{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten_logs(v, key, sep))
        elif isinstance(v, bool):
            out[key] = float(v)
        elif isinstance(v, (int, float)):
            out[key] = float(v)
        elif isinstance(v, torch.Tensor) and v.numel() == 1:
            out[key] = float(v.item())
    return out
