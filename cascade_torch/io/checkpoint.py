"""Trainer checkpoints on disk (`last.ckpt`): the format tag, the one `CheckpointError`, a safe reader.

The reader never unpickles arbitrary objects (`weights_only=True`) and compares the
content checksum written with the checkpoint (`CHECKSUM_KEY`), so that bytes changed
inside the tensor data are refused instead of being resumed from or exported.
"""

from pathlib import Path
from typing import Any, Dict, Mapping

import torch

from .atomic import PathLike
from .integrity import state_sha256

CHECKPOINT_FORMAT = "cascade_torch.trainer/1"
CHECKSUM_KEY = "sha256"
"""Key of a trainer checkpoint that holds `state_sha256` of everything else in it."""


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


def save_checkpoint(ckpt: Mapping[str, Any], path: PathLike) -> None:
    """Write a trainer checkpoint atomically with its content checksum under `CHECKSUM_KEY`.

    Args:
        ckpt: the checkpoint dict (tensors and plain containers; "format" set by the caller).
        path: destination (`last.ckpt`).
    """
    from .atomic import atomic_torch_save

    out = {k: v for k, v in ckpt.items() if k != CHECKSUM_KEY}
    out[CHECKSUM_KEY] = state_sha256(out)  # verified by load_checkpoint: damage is never resumed from
    atomic_torch_save(out, path)


def load_checkpoint(path: PathLike) -> Dict[str, Any]:
    """Read a trainer checkpoint safely (`weights_only=True`: no arbitrary unpickling).

    Raises:
        CheckpointError: the file is missing, is not a trainer checkpoint, or cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"checkpoint {str(path)!r} is empty (0 bytes)")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":  # torch.save writes a zip archive
        raise CheckpointError(f"{str(path)!r} cannot be read as a trainer checkpoint: not a torch.save zip "
                              f"archive (starts with {magic!r})")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the path and the reason
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {str(path)!r} is damaged or truncated ({size} bytes), it cannot be "
                              f"read safely: {reason}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{str(path)!r} is not a trainer checkpoint (expected format {CHECKPOINT_FORMAT!r})"
        )
    want = ckpt.pop(CHECKSUM_KEY, None)
    if want is not None:  # checkpoints of older versions carry none: nothing to compare
        got = state_sha256(ckpt)
        if got != want:
            raise CheckpointError(f"checkpoint {str(path)!r} is damaged: content checksum mismatch (sha256 "
                                  f"{got[:16]}..., expected {str(want)[:16]}... as written)")
    return ckpt


"""Value of the "format" key of every trainer checkpoint (`last.ckpt`)."""
