"""Start-up validation of the resolved Hydra config of `train` and `evaluate`.

A bad value should stop a run in its first second with a message naming the
config key, not after an hour of rendering and fitting. `validate_train_config`
and `validate_evaluate_config` check every key whose meaning is known here
(seed, learner, cascade, data, camera, body, trainer, checkpoints) and build the
cheap objects (camera, body sampler, cascade config, learner) once so that
their own checks run too; any failure is re-raised as `ConfigError`, a
`ValueError` whose message starts with the dotted key. Nothing here touches the
dataset or fits anything.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Sequence

from omegaconf import DictConfig, OmegaConf

from ..skeleton.definition import skeleton_signature
from .constraints import (CASCADE, DATA, EVALUATE, FOREST, PROTOCOLS, SOFT_TREES, TRAIN, ConfigError,
                          cascade_rules, check, forest_rules, lookup, oob_rule, soft_rules)
from .constraints import _ABSENT as _MISSING
from .constraints import _is_real as _is_num

__all__ = [
    "ConfigError",
    "validate_train_config",
    "validate_evaluate_config",
    "skeleton_signature",
    "KNOWN_OBJECTIVES",
    "PROTOCOLS",
]

KNOWN_OBJECTIVES: Sequence[str] = tuple(CASCADE["objective"][0].choices)  # type: ignore[union-attr]
"""What `model.cascade.objective` takes: the paper's §5.2 objectives and gauss_newton."""


def _get(cfg: Any, key: str, default: Any = _MISSING) -> Any:
    """Value at dotted `key` (resolved), or `default` when absent."""
    return lookup(cfg, key, default)


# "kind: expected ...", "CascadeConfig.objective='x': expected ...", "camera fx must ..."
_KEY_IN_MESSAGE = re.compile(r"^(?:[A-Za-z_]\w*\.)?([A-Za-z_]\w*)\s*(?::|=)|^\w+ ([a-z_]\w*) ")


def _key_of(key: str, node: Any, message: str) -> str:
    """`key.<field>` when the message of a failed constructor starts with one of `node`'s fields."""
    m = _KEY_IN_MESSAGE.match(message)
    if m:
        field = m.group(1) or m.group(2)
        if isinstance(node, (DictConfig, Mapping)) and field in node:
            return f"{key}.{field}"
    return key


def _build(key: str, node: Any, fn: Optional[Callable[[Any], Any]] = None) -> Any:
    """Instantiate `node` (a `_target_` config) and turn its failure into a ConfigError for `key`."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return fn(node) if fn is not None else instantiate(node)
    except InstantiationException as e:
        cause = e.__cause__ if e.__cause__ is not None else e
        raise ConfigError(_key_of(key, node, str(cause)), str(cause)) from e
    except (ValueError, TypeError, KeyError, ImportError, AttributeError) as e:
        raise ConfigError(_key_of(key, node, str(e)), str(e)) from e


# ---------------------------------------------------------------------------- checks
def check_seed(cfg: Any, key: str = "seed") -> None:
    check({key: TRAIN["seed"]}, cfg)


def check_learner(cfg: Any, prefix: str = "learner") -> None:
    """Learner settings (`constraints.FOREST`; soft trees: `SOFT_TREES`): counts and fractions in range."""
    node = _get(cfg, prefix, None)
    if not isinstance(node, dict):
        return
    target = str(node.get("_target_", ""))
    if target.endswith("SoftTreeLearner"):
        check(SOFT_TREES, node, prefix)
        soft_rules(node, prefix)
    if not target.endswith("ForestLearner"):
        return
    check(FOREST, node, prefix)
    forest_rules(node, prefix)


def check_cascade(cfg: Any, prefix: str = "model.cascade") -> None:
    """Every `CascadeConfig` key (`constraints.CASCADE`), at least one stage, oob needs a bootstrap forest."""
    node = _get(cfg, prefix, None)
    if not isinstance(node, dict):
        return
    check(CASCADE, node, prefix)
    cascade_rules(node, prefix)
    oob_rule(node.get("state_update"), _get(cfg, "learner", {}), f"{prefix}.state_update")


def _mocap_paths(cfg: Any) -> None:
    """For a mocap source: the data folder and every listed path must exist."""
    from ..data.sources import shared_data_dir

    if _get(cfg, "data.source.kind", None) != "mocap":
        return
    root = _get(cfg, "data.source.root", None)
    root_path = Path(root) if root else shared_data_dir()
    if not root_path.is_dir():
        key = "data.source.root" if root else "data.source.root (null: $CASCADE_MOCAP_DIR or ../shared/data)"
        raise ConfigError(key, f"the mocap folder {str(root_path)!r} does not exist")
    paths = _get(cfg, "data.source.paths", None)
    if paths is None:
        raise ConfigError("data.source.paths", "expected mocap files or folders for kind=mocap, got null")
    for p in [paths] if isinstance(paths, str) else list(paths):
        full = Path(p) if Path(p).is_absolute() else root_path / p
        if not full.exists():
            raise ConfigError("data.source.paths", f"{str(full)!r} does not exist")


def check_data(cfg: Any, prefix: str = "data") -> None:
    """The dataset folder (if given), the mocap folder, frame counts, protocol."""
    path = _get(cfg, f"{prefix}.path", None)
    if path is not None:
        p = Path(str(path))
        if not p.is_dir():
            raise ConfigError(f"{prefix}.path", f"the dataset folder {str(p)!r} does not exist")
        from ..data.dataset import MANIFEST

        if not (p / MANIFEST).is_file():
            raise ConfigError(f"{prefix}.path", f"{str(p)!r} is not a finished dataset (no {MANIFEST}; build one "
                                                f"with python -m cascade_torch.data.build)")
    else:
        try:
            _mocap_paths(cfg)
        except ImportError:
            pass
    node = _get(cfg, prefix, None)
    if isinstance(node, dict):
        check(DATA, node, prefix)


def check_camera_body(cfg: Any) -> None:
    if isinstance(_get(cfg, "camera", None), dict):
        _build("camera", cfg.camera)
    if isinstance(_get(cfg, "body", None), dict):
        _build("body", cfg.body)


def check_trainer(cfg: Any) -> None:
    check(TRAIN, cfg)
    if _get(cfg, "trainer.backend", "local") == "dask":
        from ..cluster.backend import INSTALL_HINT, dask_available

        if not dask_available():
            raise ConfigError("trainer.backend", f"dask needs Dask distributed, which is not installed: "
                                                 f"{INSTALL_HINT}")


def _thresholds(cfg: Any, key: str = "accuracy_thresholds_cm") -> None:
    t = _get(cfg, key, None)
    if t is None:
        return
    for k in ("start", "stop", "step"):
        if not _is_num(t.get(k)):
            raise ConfigError(f"{key}.{k}", f"expected a number, got {t.get(k)!r}")
    if not (t["step"] > 0 and t["stop"] > t["start"] >= 0):
        raise ConfigError(key, f"expected 0 <= start < stop and step > 0, got {t}")


def check_trainer_checkpoint(path: Any, key: str) -> Dict[str, Any]:
    """A trainer checkpoint (`last.ckpt`) that exists, reads safely and has our skeleton.

    Returns:
        the checkpoint dict.
    """
    from ..io.checkpoint import CheckpointError, load_checkpoint

    try:
        ckpt = load_checkpoint(path)
    except CheckpointError as e:
        raise ConfigError(key, str(e)) from e
    if ckpt.get("skeleton") != skeleton_signature():
        raise ConfigError(key, f"checkpoint {str(path)!r} was written for another skeleton "
                               f"(its DOF / joint / bone names differ from Skeleton.default())")
    return ckpt


def check_model_file(path: Any, key: str = "checkpoint") -> Any:
    """A model file or trainer checkpoint that loads and belongs to our skeleton; returns the model."""
    from ..training.loading import load_model

    p = Path(str(path))
    if not p.is_file():
        raise ConfigError(key, f"checkpoint {str(p)!r} does not exist")
    try:
        return load_model(p)
    except (ValueError, KeyError, OSError, RuntimeError) as e:
        raise ConfigError(key, f"cannot load {str(p)!r}: {e}") from e


# ----------------------------------------------------------------------- entry points
def validate_train_config(cfg: DictConfig) -> Optional[Dict[str, Any]]:
    """Check the resolved `train` config; raise `ConfigError` naming the first bad key.

    Returns:
        the trainer checkpoint to resume from (read and checked), or None.
    """
    try:
        OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    except Exception as e:  # noqa: BLE001 - OmegaConf raises several types, all with the key in the text
        key = getattr(e, "full_key", None) or "config"
        raise ConfigError(str(key), str(e)) from e
    check_seed(cfg)
    check_learner(cfg)
    check_cascade(cfg)
    check_data(cfg)
    check_trainer(cfg)
    _thresholds(cfg)
    check_camera_body(cfg)
    if isinstance(_get(cfg, "model.cascade", None), dict):
        _build("model.cascade", cfg.model.cascade)
    if isinstance(_get(cfg, "learner", None), dict):
        _build("learner", cfg.learner)
    ckpt = _get(cfg, "ckpt_path", None)
    if ckpt is not None:
        return check_trainer_checkpoint(ckpt, "ckpt_path")
    return None


def validate_evaluate_config(cfg: DictConfig) -> Any:
    """Check the resolved `evaluate` config and load the model; raise `ConfigError` naming the key.

    Returns:
        the loaded model.
    """
    ck = _get(cfg, "checkpoint", None)
    if ck is None or OmegaConf.is_missing(cfg, "checkpoint"):
        raise ConfigError("checkpoint", "expected checkpoint=PATH (a model file or a last.ckpt)")
    check(EVALUATE, cfg)
    _thresholds(cfg)
    model = check_model_file(ck, "checkpoint")
    if _get(cfg, "data", None) is not None:
        check_data(cfg)
    return model
