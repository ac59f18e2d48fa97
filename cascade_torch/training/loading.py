"""Loading a trained model from a model file or a trainer checkpoint."""
from pathlib import Path

from ..io.atomic import PathLike
from ..io.checkpoint import CheckpointError, load_checkpoint
from .module import CascadeModule


def _is_zip(path: Path) -> bool:
    # torch.save writes a zip archive; the cascade's model files are safetensors.
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


def load_model(path: PathLike):
    """A `CascadedPoseRegressor` from a model file (the cascade's `save`) or a trainer `last.ckpt`.

    The kind is told by the name (`.ckpt`) or the first bytes (a zip archive), so that a
    damaged trainer checkpoint is reported as one, not as a bad safetensors file.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: empty, truncated, damaged (checksum mismatch), not a model file,
            or a model of another skeleton.
    """
    from ..model.cascade import CascadedPoseRegressor

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(p)!r} does not exist")
    if p.suffix == ".ckpt" or _is_zip(p):
        from ..skeleton.definition import skeleton_signature
        ckpt = load_checkpoint(p)
        if ckpt.get("skeleton") != skeleton_signature():
            raise CheckpointError(f"checkpoint {str(p)!r} was written for another skeleton")
        try:
            return CascadeModule.model_from_state(ckpt["module"])
        except (KeyError, TypeError, RuntimeError) as e:
            raise CheckpointError(f"checkpoint {str(p)!r} holds no usable model state: "
                                  f"{type(e).__name__}: {e}") from None
    return CascadedPoseRegressor.load(p)
