"""The defaults of every setting, read from the Hydra YAML under `conf/` (their one source).

Python code that needs a default outside a Hydra run (a `CascadeConfig()` built in a
test, a `ForestLearner` without arguments, the data builder given a partial data
config) takes it from here: the node of the composed default config, so a default
changed in the YAML changes everywhere and no second value can disagree with it.
Composition is Hydra's own (the defaults lists, `@package` headers, interpolations
such as `seed: ${seed}`), done once per entry config and override list, without
touching Hydra's global state (a test or a `@hydra.main` run may hold it).
"""

from __future__ import annotations

import copy
import functools
from typing import Any, Dict, Sequence, Tuple

from . import CONF_DIR

__all__ = ["composed_defaults", "node_defaults", "cascade_defaults", "learner_defaults", "data_defaults"]


@functools.lru_cache(maxsize=None)
def _composed(config_name: str, overrides: Tuple[str, ...]) -> Any:
    # Hydra's loader directly: `hydra.compose` needs (and would clobber) the global instance.
    from hydra._internal.config_loader_impl import ConfigLoaderImpl
    from hydra._internal.utils import create_config_search_path
    from hydra.types import RunMode

    loader = ConfigLoaderImpl(config_search_path=create_config_search_path(CONF_DIR))
    return loader.load_configuration(config_name=config_name, overrides=list(overrides), run_mode=RunMode.RUN)


def composed_defaults(config_name: str = "train", overrides: Sequence[str] = ()) -> Any:
    """The composed (unresolved) `DictConfig` of `conf/<config_name>.yaml` with `overrides`; a copy."""
    return copy.deepcopy(_composed(config_name, tuple(overrides)))


@functools.lru_cache(maxsize=None)
def _node(key: str, config_name: str, overrides: Tuple[str, ...]) -> Dict[str, Any]:
    from omegaconf import OmegaConf

    cfg = _composed(config_name, overrides)
    node = OmegaConf.select(cfg, key, throw_on_missing=True)
    if node is None:
        raise KeyError(f"{config_name}.yaml (overrides {list(overrides)}) has no key {key!r}")
    out = OmegaConf.to_container(node, resolve=True)
    if not isinstance(out, dict):
        raise TypeError(f"{key!r} of {config_name}.yaml is not a mapping")
    out.pop("_target_", None)
    return out


def node_defaults(key: str, config_name: str = "train", overrides: Sequence[str] = ()) -> Dict[str, Any]:
    """The resolved mapping at dotted `key` of the composed default config, without `_target_`; a copy."""
    return copy.deepcopy(_node(key, config_name, tuple(overrides)))


def cascade_defaults() -> Dict[str, Any]:
    """`model.cascade` of the default `train` config: every `CascadeConfig` field."""
    return node_defaults("model.cascade")


def learner_defaults(option: str = "forest") -> Dict[str, Any]:
    """`learner` of the `train` config with `learner=<option>` (conf/learner/<option>.yaml)."""
    return node_defaults("learner", overrides=(f"learner={option}",))


def data_defaults() -> Dict[str, Any]:
    """`data` of the default `train` config: conf/data/procedural.yaml on conf/data_common/default.yaml,
    which holds every key the builder reads."""
    return node_defaults("data")
