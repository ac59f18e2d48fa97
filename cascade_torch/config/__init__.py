"""Configuration: where the Hydra configs live, and start-up validation of every command's settings."""
from pathlib import Path
from typing import Any

CONF_DIR: str = str(Path(__file__).resolve().parents[2] / "conf")
"""The repository's `conf/` folder: the one source of every default."""

# Class paths that configs written before the package moved into folders name (run folders,
# the config stored in `last.ckpt`); `migrate_targets` points them at today's classes.
LEGACY_TARGETS = {
    "cascade_torch.camera.Camera": "cascade_torch.camera.pinhole.Camera",
    "cascade_torch.body.BodySampler": "cascade_torch.skeleton.body.BodySampler",
    "cascade_torch.noise.KinectNoise": "cascade_torch.render.noise.KinectNoise",
    "cascade_torch.cascade.CascadeConfig": "cascade_torch.model.cascade.CascadeConfig",
    "cascade_torch.cascade.LinearLearner": "cascade_torch.learners.linear.LinearLearner",
    "cascade_torch.model.cascade.LinearLearner": "cascade_torch.learners.linear.LinearLearner",
    "cascade_torch.trainer.Trainer": "cascade_torch.training.trainer.Trainer",
    "cascade_torch.trainer.ModelCheckpoint": "cascade_torch.training.callbacks.ModelCheckpoint",
    "cascade_torch.trainer.ProgressBar": "cascade_torch.training.callbacks.ProgressBar",
    "cascade_torch.trainer.PoseImageLogger": "cascade_torch.training.callbacks.PoseImageLogger",
    "cascade_torch.trainer.EarlyStopping": "cascade_torch.training.callbacks.EarlyStopping",
    "cascade_torch.trainer.TensorBoardLogger": "cascade_torch.training.loggers.TensorBoardLogger",
}


def migrate_targets(node: Any) -> Any:
    """Rewrite, in place, every `_target_` of an old config (a DictConfig or nested dicts/lists) to today's path."""
    if hasattr(node, "items"):
        for k, v in list(node.items()):
            if k == "_target_" and isinstance(v, str) and v in LEGACY_TARGETS:
                node[k] = LEGACY_TARGETS[v]
            else:
                migrate_targets(v)
    elif isinstance(node, (list, tuple)) or type(node).__name__ == "ListConfig":
        for v in node:
            migrate_targets(v)
    return node
