"""Trainer checkpoints on disk (`last.ckpt`): the format tag, the one `CheckpointError`, a safe reader.

The reader never unpickles arbitrary objects (`weights_only=True`).
"""

from pathlib import Path
from typing import Any, Dict, Mapping

import torch

from .atomic import PathLike

CHECKPOINT_FORMAT = "cascade_torch.trainer/1"


class CheckpointError(ValueError):
    """A model file or trainer checkpoint that cannot be used here (missing, unreadable, wrong format,
    another run or skeleton, bad tensors)."""


def plain_data(obj: Any) -> Any:
    """Convert logs to JSON/`weights_only`-safe containers (floats, ints, str, lists, dicts)."""
    if isinstance(obj, Mapping):
        return {str(k): plain_data(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain_data(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.item() if obj.numel() == 1 else obj.tolist()
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "ndim", None) == 0:
        return obj.item()  # numpy scalar
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


def load_checkpoint(path: PathLike) -> Dict[str, Any]:
    """Read a trainer checkpoint safely (`weights_only=True`: no arbitrary unpickling).

    Raises:
        CheckpointError: the file is missing, is not a trainer checkpoint, or cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the path and the reason
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read safely: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{str(path)!r} is not a trainer checkpoint (expected format {CHECKPOINT_FORMAT!r})"
        )
    return ckpt
"""Value of the "format" key of every trainer checkpoint (`last.ckpt`)."""
