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

import math
import re
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence

from omegaconf import DictConfig, ListConfig, OmegaConf

__all__ = [
    "ConfigError",
    "validate_train_config",
    "validate_evaluate_config",
    "KNOWN_OBJECTIVES",
    "PROTOCOLS",
]

KNOWN_OBJECTIVES: Sequence[str] = ("pose_gradient", "joint_position", "euler")
"""The objectives of the paper's §5.2 (used when `cascade_torch.objectives` does not list its own)."""

PROTOCOLS: Sequence[str] = ("clip", "random_frame")
SPLITS: Sequence[str] = ("train", "val", "test")


class ConfigError(ValueError):
    """A config value is wrong; `key` is the dotted config key, the message says what was expected."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"{key}: {message}")


# ------------------------------------------------------------------------- accessors
_MISSING = object()


def _get(cfg: Any, key: str, default: Any = _MISSING) -> Any:
    """Value at dotted `key` (resolved), or `default` when absent."""
    node = cfg
    for part in key.split("."):
        if isinstance(node, (DictConfig, Mapping)) and part in node:
            node = node[part]
        else:
            return default
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))


def _int(cfg: Any, key: str, lo: Optional[int] = None, hi: Optional[int] = None, nullable: bool = False) -> None:
    v = _get(cfg, key)
    if v is _MISSING or (v is None and nullable):
        return
    rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
    if not _is_int(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ConfigError(key, f"expected an integer {rng}{' or null' if nullable else ''}, got {v!r}")


def _num(cfg: Any, key: str, lo: float, hi: float = math.inf, lo_open: bool = False, hi_open: bool = False,
         nullable: bool = False, unit: str = "") -> None:
    v = _get(cfg, key)
    if v is _MISSING or (v is None and nullable):
        return
    ok = _is_num(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        rng = f"{left}{lo}, {hi}{right}" if hi != math.inf else (f"> {lo}" if lo_open else f">= {lo}")
        raise ConfigError(key, f"expected a number {rng}{unit}{' or null' if nullable else ''}, got {v!r}")


def _choice(cfg: Any, key: str, choices: Iterable[str], nullable: bool = False) -> None:
    v = _get(cfg, key)
    if v is _MISSING or (v is None and nullable):
        return
    choices = list(choices)
    if v not in choices:
        raise ConfigError(key, f"expected one of {choices}, got {v!r}")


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
def _objectives() -> List[str]:
    try:
        from ..model import objectives

        for name in ("OBJECTIVES", "KNOWN_OBJECTIVES", "OBJECTIVE_NAMES"):
            known = getattr(objectives, name, None)
            if known:
                return list(known)
    except ImportError:
        pass
    return list(KNOWN_OBJECTIVES)


def _forest_kinds() -> List[str]:
    try:
        from ..learners.forest import KINDS

        return list(KINDS)
    except ImportError:
        return ["random", "extra"]


def check_seed(cfg: Any, key: str = "seed") -> None:
    # The dataset builder takes seeds in [0, 2**31); scikit-learn in [0, 2**32).
    _int(cfg, key, 0, 2**31 - 1)


def check_learner(cfg: Any, prefix: str = "learner") -> None:
    """Forest settings: counts and fractions in range."""
    p = prefix
    _int(cfg, f"{p}.n_trees", 1)
    _int(cfg, f"{p}.max_depth", 1, nullable=True)
    v = _get(cfg, f"{p}.min_samples_leaf")
    if v is not _MISSING and not ((_is_int(v) and v >= 1) or (_is_num(v) and 0 < v <= 0.5 and not _is_int(v))):
        raise ConfigError(f"{p}.min_samples_leaf", f"expected an integer >= 1 or a fraction in (0, 0.5], got {v!r}")
    v = _get(cfg, f"{p}.min_samples_split")
    if v is not _MISSING and not ((_is_int(v) and v >= 2) or (_is_num(v) and 0 < v <= 1 and not _is_int(v))):
        raise ConfigError(f"{p}.min_samples_split", f"expected an integer >= 2 or a fraction in (0, 1], got {v!r}")
    v = _get(cfg, f"{p}.max_features")
    if v is not _MISSING and v is not None and not (
        v in ("sqrt", "log2") or (_is_int(v) and v >= 1) or (_is_num(v) and 0 < v <= 1 and not _is_int(v))
    ):
        raise ConfigError(f"{p}.max_features",
                          f"expected 'sqrt', 'log2', an integer >= 1, a fraction in (0, 1] or null, got {v!r}")
    v = _get(cfg, f"{p}.max_samples")
    if v is not _MISSING and v is not None and not (
        (_is_int(v) and v >= 1) or (_is_num(v) and 0 < v <= 1 and not _is_int(v))
    ):
        raise ConfigError(f"{p}.max_samples", f"expected a fraction in (0, 1], an integer >= 1 or null, got {v!r}")
    _choice(cfg, f"{p}.kind", _forest_kinds())
    v = _get(cfg, f"{p}.n_jobs")
    if v is not _MISSING and v is not None and (not _is_int(v) or v == 0):
        raise ConfigError(f"{p}.n_jobs", f"expected a non-zero integer (-1 = all cores) or null, got {v!r}")


def check_cascade(cfg: Any, prefix: str = "model.cascade") -> None:
    """Objective, stage counts, feature count, probe radius, unary fraction."""
    p = prefix
    _choice(cfg, f"{p}.objective", _objectives())
    counts = []
    for k in ("root_stages", "torso_stages", "limb_stages"):
        _int(cfg, f"{p}.{k}", 0)
        v = _get(cfg, f"{p}.{k}")
        counts.append(v if _is_int(v) else 0)
    if _get(cfg, f"{p}.root_stages") is not _MISSING and sum(counts) == 0:
        raise ConfigError(f"{p}.root_stages", "root_stages + torso_stages + limb_stages must be >= 1, got 0")
    _int(cfg, f"{p}.n_features", 1)
    _num(cfg, f"{p}.probe_radius", 0.0, 5.0, lo_open=True, unit=" metres")
    _num(cfg, f"{p}.unary_fraction", 0.0, 1.0)
    _int(cfg, f"{p}.seed", 0, 2**32 - 1, nullable=True)
    if _get(cfg, f"{p}.state_update", None) == "oob":
        target = str(_get(cfg, "learner._target_", ""))
        bootstrap = _get(cfg, "learner.bootstrap", None)
        kind = _get(cfg, "learner.kind", "random")
        if not target.endswith("ForestLearner") or bootstrap is False or (kind == "extra" and not bootstrap):
            raise ConfigError(f"{p}.state_update", "'oob' needs a bootstrap forest (learner: forest with "
                              f"kind=random or bootstrap=true), got learner {target or '?'} kind={kind} "
                              f"bootstrap={bootstrap}; set {p}.state_update=in_sample")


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
    _int(cfg, f"{prefix}.max_frames", 1, nullable=True)
    _choice(cfg, f"{prefix}.protocol", PROTOCOLS, nullable=True)


def check_camera_body(cfg: Any) -> None:
    if isinstance(_get(cfg, "camera", None), dict):
        _build("camera", cfg.camera)
    if isinstance(_get(cfg, "body", None), dict):
        _build("body", cfg.body)


def check_trainer(cfg: Any) -> None:
    _int(cfg, "trainer.max_stages", 0, nullable=True)
    _int(cfg, "trainer.callbacks.model_checkpoint.every_n_stages", 1)
    _int(cfg, "trainer.callbacks.early_stopping.patience", 1)
    _num(cfg, "trainer.callbacks.early_stopping.min_delta", 0.0)
    _int(cfg, "n_log_images", 0)
    _int(cfg, "threads", 1, nullable=True)


def _thresholds(cfg: Any, key: str = "accuracy_thresholds_cm") -> None:
    t = _get(cfg, key, None)
    if t is None:
        return
    for k in ("start", "stop", "step"):
        if not _is_num(t.get(k)):
            raise ConfigError(f"{key}.{k}", f"expected a number, got {t.get(k)!r}")
    if not (t["step"] > 0 and t["stop"] > t["start"] >= 0):
        raise ConfigError(key, f"expected 0 <= start < stop and step > 0, got {t}")


def skeleton_signature() -> Dict[str, Any]:
    """What identifies the skeleton a checkpoint belongs to: DOF, joint and bone names."""
    from ..skeleton.definition import BONE_NAMES, DOF_NAMES, JOINT_NAMES

    return {"dof_names": list(DOF_NAMES), "joint_names": list(JOINT_NAMES), "bone_names": list(BONE_NAMES)}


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
    check_seed(cfg)
    _choice(cfg, "split", SPLITS + ("all",))
    _choice(cfg, "protocol", PROTOCOLS, nullable=True)
    _int(cfg, "batch_size", 1, nullable=True)
    _int(cfg, "n_images", 0)
    _int(cfg, "threads", 1, nullable=True)
    _thresholds(cfg)
    model = check_model_file(ck, "checkpoint")
    if _get(cfg, "data", None) is not None:
        check_data(cfg)
    return model
