"""The TensorBoard logger: scalars, hyper-parameters and pictures of a run.
"""

import math
import struct
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch

from ..io.atomic import PathLike


LEARNER_CURVE_TAG = "learner/loss"
"""TensorBoard tag of the per-step loss curves of the learners' own fits (soft trees)."""


def learner_curve_points(curve: Mapping[str, Sequence[Any]], stage_step: int) -> List[Tuple[int, float]]:
    """The (TensorBoard step, loss) points of one stage's learner curve.

    Fit step j of the stage logged at stage step s (1, 2, ...) goes to step ``s * 10**k + j``,
    ``10**k`` the first power of ten above the fit's last step (80 steps: 100): the x axis reads
    as the stage then the step (``325``: stage 3, step 25), the stages' curves follow one
    another on one chart, and every point of stage s lies at or after step s. That last
    property is what the trainer's resume needs: it purges the steps from its checkpoint's
    stage count + 1 on, which drops the killed process's next stage whole (none of its points
    is left to be logged twice), and then logs again the purged points of the stages it
    restored, from their checkpointed logs (none is lost).

    Args:
        curve: ``{"step": [j, ...], "loss": [value, ...]}`` (``learner_curve`` of a stage's logs).
        stage_step: the stage's step, as its scalars were logged.
    """
    steps = [int(j) for j in curve.get("step", [])]
    losses = [float(v) for v in curve.get("loss", [])]
    if not steps or len(steps) != len(losses):
        return []
    stride = 10 ** len(str(max(0, max(steps))))
    return [(int(stage_step) * stride + j, v) for j, v in zip(steps, losses)]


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
        """Purge events at steps >= `step` when the writer opens (used on resume).

        Besides TensorBoard's own purge marker (which only its UI honours), the event
        files already on disk are rewritten without those events, so that any reader
        of the folder sees each stage once.
        """
        self._purge_step = step
        if step is not None and self._writer is None:
            drop_events_from(self.log_dir, step)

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


def _records(data: bytes) -> List[bytes]:
    """The payloads of a TFRecord file (length, masked CRC, data, masked CRC); stops at a torn tail."""
    out, pos = [], 0
    while pos + 12 <= len(data):
        (n,) = struct.unpack("<Q", data[pos:pos + 8])
        end = pos + 12 + n + 4
        if end > len(data):
            break  # the killed process was writing this record: drop it
        out.append(data[pos + 12:pos + 12 + n])
        pos = end
    return out


def drop_events_from(log_dir: PathLike, step: int) -> int:
    """Rewrite the event files in `log_dir` without the events at steps >= `step`.

    The events a killed run logged after its last checkpoint are logged again by the
    resumed run; without this every reader but TensorBoard's UI would see them twice.
    Files are replaced atomically; the file-version header events (step 0) are kept.

    Returns:
        the number of events dropped.
    """
    try:
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.summary.writer.record_writer import masked_crc32c
    except ImportError:  # pragma: no cover - tensorboard comes with the logger's dependency
        return 0
    from ..io.atomic import atomic_write_bytes

    dropped = 0
    for f in sorted(Path(log_dir).glob("events.out.tfevents.*")) if Path(log_dir).is_dir() else []:
        kept, n_drop = [], 0
        for rec in _records(f.read_bytes()):
            ev = Event()
            try:
                ev.ParseFromString(rec)
            except Exception:  # noqa: BLE001 - a damaged record is dropped with the rest of the tail
                break
            # session-log markers (the purge marker itself) and the version header stay
            if ev.step >= step and ev.HasField("summary"):
                n_drop += 1
                continue
            kept.append(rec)
        if n_drop:
            out = b"".join(struct.pack("<Q", len(r)) + struct.pack("<I", masked_crc32c(struct.pack("<Q", len(r))))
                           + r + struct.pack("<I", masked_crc32c(r)) for r in kept)
            atomic_write_bytes(f, out)
            dropped += n_drop
    return dropped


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
