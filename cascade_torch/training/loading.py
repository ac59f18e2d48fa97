"""Loading a trained model from a model file or a trainer checkpoint."""
from pathlib import Path

from ..io.atomic import PathLike
from ..io.checkpoint import CHECKPOINT_FORMAT, load_checkpoint
from .module import CascadeModule


def _is_trainer_checkpoint(path: Path) -> bool:
    # torch.save writes a zip archive; the cascade's model files are not trainer checkpoints.
    if path.suffix != ".ckpt":
        return False
    try:
        return load_checkpoint(path).get("format") == CHECKPOINT_FORMAT
    except ValueError:
        return False


def load_model(path: PathLike):
    """A `CascadedPoseRegressor` from a model file (the cascade's `save`) or a trainer `last.ckpt`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a model of this skeleton, or unreadable.
    """
    from ..model.cascade import CascadedPoseRegressor

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(p)!r} does not exist")
    if _is_trainer_checkpoint(p):
        from ..skeleton.definition import skeleton_signature
        ckpt = load_checkpoint(p)
        if ckpt.get("skeleton") != skeleton_signature():
            raise ValueError(f"checkpoint {str(p)!r} was written for another skeleton")
        return CascadeModule.model_from_state(ckpt["module"])
    return CascadedPoseRegressor.load(p)
