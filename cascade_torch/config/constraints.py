"""Parameter constraints, declared once (a table per component) and one checker.

In the manner of scikit-learn's `_parameter_constraints`: every table maps a key to
the forms its value may take (`Int`, `Real`, `Options`, `Boolean`, `Pair`, `Triple`,
`Text`, `Mapping_`, or `None` for null). `check` (a mapping of values) and
`check_value` (one value) raise the caller's error, by default `ConfigError`, with
one message form: ``KEY: expected FORM[, FORM] or FORM, got VALUE``. The start-up
validation of every command (`config.validate`, `data.build`) and the classes that
check their own arguments (`CascadeConfig`, `ForestLearner`/`fit_forest`/`FlatForest`,
the body-part baseline) read these tables, so a range is written down once.
Checks that tie several keys together (at least one stage; a precondition only for
objective=pose_gradient; out-of-bag updates need a bootstrap forest) are the `*_rules`
functions next to their table. A value that was once a choice (`Options.retired`) is refused
with what to write instead.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple, Union

import torch

from ..cluster.backend import BACKENDS
from ..model.features import FEATURE_MODES
from ..model.objectives import FEATURE_FRAMES, GN_PRIORS, JOINT_TARGETS, OBJECTIVES, PRECONDITIONERS, TARGETS

__all__ = [
    "ConfigError", "Int", "Real", "Options", "Boolean", "Pair", "Triple", "Text", "Mapping_", "Constraint",
    "describe", "accepts", "check_value", "check", "CASCADE", "FOREST", "SOFT_TREES", "FLAT_FOREST", "DATA",
    "TRAIN", "EVALUATE",
    "BODY_PARTS", "KINDS", "LEAF_DTYPE_NAMES", "PROTOCOLS", "SPLITS", "INIT_POSES", "TARGET_WEIGHTS",
    "STATE_UPDATES", "LINE_SEARCH_LOSSES", "cascade_rules", "forest_rules", "soft_rules",
]


class ConfigError(ValueError):
    """A config value is wrong; `key` is the dotted config key, the message says what was expected."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"{key}: {message}")


# ----------------------------------------------------------------------- value forms
def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(float(v))


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


@dataclass(frozen=True)
class Int:
    """An integer (not a bool) in [lo, hi]; `nonzero` also refuses 0."""

    lo: Optional[int] = None
    hi: Optional[int] = None
    nonzero: bool = False
    note: str = ""

    def accepts(self, v: Any) -> bool:
        return (_is_int(v) and (self.lo is None or v >= self.lo) and (self.hi is None or v <= self.hi)
                and not (self.nonzero and v == 0))

    def describe(self) -> str:
        if self.nonzero:
            rng = "a non-zero integer"
        elif self.lo is not None and self.hi is not None:
            rng = f"an integer in [{self.lo}, {self.hi}]"
        elif self.lo is not None:
            rng = f"an integer >= {self.lo}"
        elif self.hi is not None:
            rng = f"an integer <= {self.hi}"
        else:
            rng = "an integer"
        return rng + self.note


@dataclass(frozen=True)
class Real:
    """A finite number (int or float, not a bool) in the interval from `lo` to `hi`.

    `closed` says which ends belong to it ("both", "left", "right", "neither");
    `fraction` refuses integers (where an integer means a count, as in scikit-learn's
    `min_samples_leaf`); `unit` is appended to the description.
    """

    lo: float = -math.inf
    hi: float = math.inf
    closed: str = "both"
    fraction: bool = False
    unit: str = ""

    def accepts(self, v: Any) -> bool:
        if not _is_real(v) or (self.fraction and _is_int(v)):
            return False
        x = float(v)
        lo_ok = x >= self.lo if self.closed in ("both", "left") else x > self.lo
        hi_ok = x <= self.hi if self.closed in ("both", "right") else x < self.hi
        return lo_ok and hi_ok

    def describe(self) -> str:
        what = "a fraction" if self.fraction else "a number"
        left = "[" if self.closed in ("both", "left") else "("
        right = "]" if self.closed in ("both", "right") else ")"
        if self.lo == -math.inf and self.hi == math.inf:
            rng = f"{what} (finite)"
        elif self.hi == math.inf:
            rng = f"{what} {'>=' if left == '[' else '>'} {_num(self.lo)}"
        elif self.lo == -math.inf:
            rng = f"{what} {'<=' if right == ']' else '<'} {_num(self.hi)}"
        else:
            rng = f"{what} in {left}{_num(self.lo)}, {_num(self.hi)}{right}"
        return rng + self.unit


@dataclass(frozen=True)
class Options:
    """One of `choices` (compared with ==).

    `retired` pairs a value that was once a choice with what to write instead; it is
    still refused, and the message says where it went.
    """

    choices: Tuple[Any, ...]
    retired: Tuple[Tuple[Any, str], ...] = ()

    def accepts(self, v: Any) -> bool:
        try:
            return any(v == c and type(v) is not bool for c in self.choices)
        except Exception:  # noqa: BLE001 - a value that cannot be compared is not a choice
            return False

    def describe(self) -> str:
        return f"one of {list(self.choices)}"

    def hint(self, v: Any) -> str:
        """What replaces `v` if it is a retired choice, else ""."""
        for old, instead in self.retired:
            if isinstance(v, str) and v == old:
                return instead
        return ""


@dataclass(frozen=True)
class Boolean:
    """true or false."""

    def accepts(self, v: Any) -> bool:
        return isinstance(v, bool) or type(v).__name__ == "bool_"

    def describe(self) -> str:
        return "true or false"


@dataclass(frozen=True)
class Pair:
    """[min, max]: two numbers with lo <= min <= max <= hi."""

    lo: float = -math.inf
    hi: float = math.inf

    def accepts(self, v: Any) -> bool:
        if isinstance(v, (str, bytes)) or not hasattr(v, "__len__") or len(v) != 2 or not all(_is_real(x) for x in v):
            return False
        return self.lo <= float(v[0]) <= float(v[1]) <= self.hi

    def describe(self) -> str:
        return f"a pair [min, max] with {_num(self.lo)} <= min <= max <= {_num(self.hi)}"


@dataclass(frozen=True)
class Triple:
    """Three finite numbers, each accepted by `item`."""

    item: Real
    note: str = ""

    def accepts(self, v: Any) -> bool:
        return (not isinstance(v, (str, bytes)) and hasattr(v, "__len__") and len(v) == 3
                and all(self.item.accepts(x) for x in v))

    def describe(self) -> str:
        return f"three numbers, each {self.item.describe().replace('a number ', '')}{self.note}"


@dataclass(frozen=True)
class Numbers:
    """A list of numbers (possibly empty), each accepted by `item`."""

    item: Real

    def accepts(self, v: Any) -> bool:
        return (not isinstance(v, (str, bytes)) and hasattr(v, "__len__")
                and all(self.item.accepts(x) for x in v))

    def describe(self) -> str:
        return f"a list of numbers, each {self.item.describe().replace('a number ', '')}"


@dataclass(frozen=True)
class Text:
    """A non-empty string; `what` says what it names."""

    what: str = "a non-empty string"

    def accepts(self, v: Any) -> bool:
        return isinstance(v, str) and v != ""

    def describe(self) -> str:
        return self.what


@dataclass(frozen=True)
class Mapping_:
    """A mapping (a config node); `what` says what it holds."""

    what: str = "a mapping"

    def accepts(self, v: Any) -> bool:
        return isinstance(v, Mapping)

    def describe(self) -> str:
        return self.what


Form = Union[Int, Real, Options, Boolean, Pair, Triple, Numbers, Text, Mapping_, None]
Constraint = Tuple[Form, ...]
ErrorFactory = Callable[[str, str], Exception]


def accepts(constraint: Constraint, value: Any) -> bool:
    """Whether `value` takes one of the forms of `constraint` (None in it: null is allowed)."""
    return any(value is None if f is None else f.accepts(value) for f in constraint)


def describe(constraint: Constraint) -> str:
    """'FORM, FORM or FORM' of `constraint`, null last."""
    parts = [f.describe() for f in constraint if f is not None] + (["null"] if None in constraint else [])
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " or " + parts[-1]


def check_value(key: str, value: Any, constraint: Constraint, error: ErrorFactory = ConfigError) -> Any:
    """Return `value` if `constraint` accepts it, else raise `error(key, "expected ..., got ...")`
    (followed by "; WHAT TO WRITE INSTEAD" for a retired choice of an `Options` form)."""
    if not accepts(constraint, value):
        hints = [f.hint(value) for f in constraint if isinstance(f, Options)]
        hint = next((h for h in hints if h), "")
        raise error(key, f"expected {describe(constraint)}, got {value!r}" + (f"; {hint}" if hint else ""))
    return value


_ABSENT = object()


def lookup(values: Any, key: str, default: Any = _ABSENT) -> Any:
    """The value at dotted `key` of nested mappings (a `DictConfig` is resolved), or `default`."""
    node = values
    for part in key.split("."):
        try:
            if part not in node:
                return default
            node = node[part]
        except TypeError:
            return default
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(node, (DictConfig, ListConfig)):
            return OmegaConf.to_container(node, resolve=True)
    except ImportError:
        pass
    return node


def check(table: Mapping[str, Constraint], values: Any, prefix: str = "", error: ErrorFactory = ConfigError,
          required: bool = False) -> None:
    """Check every key of `table` present in `values` (dotted keys reach into nested mappings).

    Args:
        table: key -> constraint.
        values: a mapping or config node.
        prefix: prepended (with a dot) to the key in messages, e.g. "learner".
        error: builds the exception from (key, message).
        required: a key of the table missing from `values` is an error too.
    """
    for key, constraint in table.items():
        v = lookup(values, key)
        name = f"{prefix}.{key}" if prefix else key
        if v is _ABSENT:
            if required:
                raise error(name, f"expected {describe(constraint)}, got nothing (the key is missing)")
            continue
        check_value(name, v, constraint, error)


# ------------------------------------------------------------------------------ choices
KINDS: Tuple[str, ...] = ("random", "extra")
"""Forest kinds: scikit-learn's RandomForestRegressor and ExtraTreesRegressor."""
LEAF_DTYPE_NAMES: Tuple[str, ...] = ("float32", "float16")
PROTOCOLS: Tuple[str, ...] = ("clip", "random_frame")
SPLITS: Tuple[str, ...] = ("train", "val", "test")
INIT_POSES: Tuple[str, ...] = ("a_pose", "mean", "perturbed")
TARGET_WEIGHTS: Tuple[str, ...] = ("none", "joint_metric")
STATE_UPDATES: Tuple[str, ...] = ("in_sample", "oob")
LEAF_FITS: Tuple[str, ...] = ("target", "joint")
LINE_SEARCH_LOSSES: Tuple[str, ...] = ("full", "stage")

SEED_31 = Int(0, 2**31 - 1)  # the dataset builder's seeds; the top-level `seed` of every command
SEED_32 = Int(0, 2**32 - 1)  # scikit-learn's random_state
POSITIVE = Real(0.0, math.inf, "neither")
NON_NEGATIVE = Real(0.0)
UNIT = Real(0.0, 1.0)

# ------------------------------------------------------------------------------- tables
CASCADE: Dict[str, Constraint] = {
    "objective": (Options(OBJECTIVES),),
    "root_stages": (Int(0),),
    "torso_stages": (Int(0),),
    "limb_stages": (Int(0),),
    "body_stages": (Int(0),),
    "lead_body_stages": (Int(0),),
    "n_features": (Int(1),),
    "probe_radius": (Real(0.0, 5.0, "right", unit=" metres"),),
    "limb_probe_scale": (Numbers(Real(0.0, 20.0, "neither")),),
    "unary_fraction": (UNIT,),
    "feature_mode": (Options(FEATURE_MODES),),
    "feature_frame": (Options(FEATURE_FRAMES),),
    "feature_clip": (Real(0.0, math.inf, "neither", unit=" metres"),),
    "precondition": (Options(PRECONDITIONERS, retired=(
        ("gauss_newton", "the damped Gauss-Newton target is an objective of its own now: use "
                         "objective=gauss_newton (with precondition=none; precondition only scales "
                         "objective=pose_gradient's Eq. 3 gradient)"),)),),
    "target": (Options(TARGETS),),
    "max_train_samples": (Int(1), None),
    "line_search_loss": (Options(LINE_SEARCH_LOSSES),),
    "gn_damping": (NON_NEGATIVE,),
    "gn_iters": (Int(1),),
    "gn_prior": (Options(GN_PRIORS),),
    "line_search_beta0": (POSITIVE,),
    "line_search_rel_tol": (POSITIVE,),
    "init_bandwidth": (Real(0.0, math.inf, "neither", unit=" metres"),),
    "init_iters": (Int(0),),
    "init_stride": (Int(1),),
    "init_points": (Int(1),),
    "init_depth_offset": (Real(unit=" metres"),),
    "init_height_offset": (Real(unit=" metres"),),
    "learn_root_offset": (Boolean(),),
    "init_pose": (Options(INIT_POSES),),
    "init_noise": (Triple(NON_NEGATIVE, " (root metres, root radians, joint radians)"),),
    "target_weight": (Options(TARGET_WEIGHTS),),
    "state_update": (Options(STATE_UPDATES),),
    "group_joints": (Options(JOINT_TARGETS),),
    "leaf_fit": (Options(LEAF_FITS),),
    "leaf_iters": (Int(1),),
    "seed": (SEED_32,),
}
"""`model.cascade` / `CascadeConfig`."""

FOREST: Dict[str, Constraint] = {
    "kind": (Options(KINDS),),
    "n_trees": (Int(1),),
    "max_depth": (Int(1), None),
    "max_features": (Real(0.0, 1.0, "right", fraction=True), Int(1), Options(("sqrt", "log2")), None),
    "min_samples_leaf": (Int(1), Real(0.0, 0.5, "right", fraction=True)),
    "min_samples_split": (Int(2), Real(0.0, 1.0, "right", fraction=True)),
    "bootstrap": (Boolean(), None),
    "max_samples": (Real(0.0, 1.0, "right", fraction=True), Int(1), None),
    "n_jobs": (Int(nonzero=True, note=" (-1 = all cores)"), None),
    "seed": (SEED_32,),
    "leaf_dtype": (Options(LEAF_DTYPE_NAMES + (torch.float32, torch.float16)),),
    "block_depth": (Int(1, 10), None),
}
"""`learner` (conf/learner/forest*.yaml) / `ForestLearner` / `fit_forest`."""

SOFT_TREES: Dict[str, Constraint] = {
    "n_trees": (Int(1),),
    "depth": (Int(1, 12),),
    "warm_start": (Boolean(),),
    "warm_kind": (Options(KINDS),),
    "bootstrap": (Boolean(),),
    "max_samples": FOREST["max_samples"],
    "max_features": FOREST["max_features"],
    "min_samples_leaf": FOREST["min_samples_leaf"],
    "n_jobs": FOREST["n_jobs"],
    "fk_loss": (Options(("gauss_newton", "exact")),),
    "relinearize_every": (Int(1),),
    "damping": (NON_NEGATIVE,),
    "steps": (Int(1),),
    "hard_steps": (Int(0),),
    "batch_size": (Int(1),),
    "lr": (POSITIVE,),
    "lr_threshold": (NON_NEGATIVE,),
    "tau_start": (POSITIVE,),
    "tau_end": (POSITIVE,),
    "leaf_dtype": FOREST["leaf_dtype"],
    "block_depth": FOREST["block_depth"],
    "seed": (SEED_32,),
}
"""`learner` (conf/learner/soft.yaml) / `learners.soft.SoftTreeLearner`."""

BACKFIT: Dict[str, Constraint] = {
    "enabled": (Boolean(),),
    "epochs": (Int(0),),
    "lr": (POSITIVE,),
    "batch_size": (Int(1),),
    "patience": (Int(1),),
    "reroute_every": (Int(0),),
}
"""`trainer.callbacks.backfit` (conf/trainer/default.yaml) / `model.backfit.BackfitConfig`."""

FLAT_FOREST: Dict[str, Constraint] = {
    "strategy": (Options(("auto", "matmul", "walk")),),
    "n_features": (Int(1),),
    "matmul_max_rows": (Int(0),),
    "block_depth": (Int(1, 10), None),
}
"""`FlatForest`'s own arguments."""

DATA: Dict[str, Constraint] = {
    "output": (Text("the dataset folder to write (a path)"),),
    "max_frames": (Int(1), None),
    "min_joint_motion": (Real(0.0, 2.0, "left", unit=" metres"),),
    "views_per_pose": (Int(1),),
    "floor_quantile": (UNIT,),
    "batch_size": (Int(1),),
    "threads": (Int(1, note=" (null: torch's default)"), None),
    "prefetch": (Int(0, 16, note=" (clips read ahead)"),),
    "workers": (Int(0, 64, note=" (0: render in this process)"),),
    "source": (Mapping_("a mapping with kind: procedural|mocap"),),
    "placement.distance": (Pair(0.0, 100.0),),
    "placement.yaw_deg": (Pair(-180.0, 180.0),),
    "placement.full_circle": (Boolean(),),
    "placement.camera_height": (Pair(0.0, 10.0),),
    "placement.lateral": (Real(0.0, 1.0, unit=" (a fraction)"),),
    "placement.margin_px": (Real(0.0, 100.0, "left", unit=" pixels"),),
    "protocol": (Options(PROTOCOLS), None),
    "on_error": (Options(("stop", "skip")),),
    "verify": (Options(("none", "quick", "full")),),
    "scene": (Options(("room",)), None),
    "calibration": (Boolean(),),
    "truncate": (Real(0.0, 1.0, unit=" (the probability that a frame is cut by an image border)"), None),
    "mirror": (Real(0.0, 1.0, unit=" (the share of frames showing their pose's left-right mirror image)"), None),
}
"""`data` (conf/data/*.yaml), read by `data.build` and checked by `train` / `evaluate`."""

TRAIN: Dict[str, Constraint] = {
    "seed": (SEED_31,),
    "threads": (Int(1), None),
    "n_log_images": (Int(0),),
    "trainer.max_stages": (Int(0), None),
    "trainer.backend": (Options(BACKENDS),),
    "trainer.scheduler": (Text("a Dask scheduler address (tcp://HOST:8786)"), None),
    "trainer.n_workers": (Int(1, 1024, note=" (LocalCluster worker processes)"),),
    "trainer.callbacks.model_checkpoint.every_n_stages": (Int(1),),
    "trainer.callbacks.early_stopping.patience": (Int(1),),
    "trainer.callbacks.early_stopping.min_delta": (NON_NEGATIVE,),
    **{f"trainer.callbacks.backfit.{k}": v for k, v in BACKFIT.items()},
    "model.eval_batch_size": (Int(1),),
    "model.depth_store": (Options(("file", "memory")),),
    "model.spill_dir": (Text("a folder for the temporary depth file"), None),
}
"""Top-level and trainer keys of `train`."""

EVALUATE: Dict[str, Constraint] = {
    "seed": (SEED_31,),
    "split": (Options(SPLITS + ("all",)),),
    "protocol": (Options(PROTOCOLS), None),
    "batch_size": (Int(1), None),
    "n_images": (Int(0),),
    "threads": (Int(1), None),
}
"""Top-level keys of `evaluate`."""

BODY_PARTS: Dict[str, Constraint] = {
    "n_features": (Int(1),),
    "radius": (Real(0.0, math.inf, "neither", unit=" pixel-metres"),),
    "unary_fraction": (UNIT,),
    "n_per_image": (Int(1),),
    "n_points": (Int(1),),
    "n_frames": (Int(1),),
    "kind": (Options(KINDS),),
    "bandwidth": (Real(0.0, math.inf, "neither", unit=" metres"),),
    "sigma": (Real(0.0, math.inf, "neither", unit=" metres"),),
    "iters": (Int(0),),
    "prob_threshold": (Real(0.0, 1.0, "left"),),
    "n_seeds": (Int(1),),
    "max_votes": (Int(1),),
    "chunk": (Int(1),),
    "offset_mode": (Options(("ray", "camera")),),
    "smooth": (Real(0.0, unit=" metres (0 = off)"),),
    "smooth_sources": (Int(1),),
}
"""The body-part baseline's arguments (`baselines.body_parts`)."""


# ------------------------------------------------------------------- cross-key rules
def cascade_rules(values: Any, prefix: str = "", error: ErrorFactory = ConfigError) -> None:
    """At least one stage in total (checked when the stage counts are valid integers);
    a precondition other than "none" only with objective=pose_gradient (the only one that reads it)."""
    counts = [lookup(values, k, 0) for k in ("root_stages", "torso_stages", "limb_stages", "body_stages",
                                                "lead_body_stages")]
    if all(_is_int(c) for c in counts) and sum(counts) == 0:
        raise error(f"{prefix}.root_stages" if prefix else "root_stages",
                    "root_stages + torso_stages + limb_stages + body_stages must be >= 1, got 0")
    objective, precondition = lookup(values, "objective", None), lookup(values, "precondition", "none")
    if objective != "pose_gradient" and precondition != "none":
        raise error(f"{prefix}.precondition" if prefix else "precondition",
                    f"{precondition!r} scales objective=pose_gradient's gradient only, got objective={objective}; "
                    f"set precondition=none")


def forest_rules(values: Any, prefix: str = "", error: ErrorFactory = ConfigError) -> None:
    """`max_samples` draws a bootstrap sample, so it needs one (kind=random or bootstrap=true)."""
    ms, bootstrap = lookup(values, "max_samples", None), lookup(values, "bootstrap", None)
    kind = lookup(values, "kind", KINDS[0])
    if ms is not None and not ((kind == "random") if bootstrap is None else bool(bootstrap)):
        raise error(f"{prefix}.max_samples" if prefix else "max_samples",
                    f"{ms!r} needs bootstrap=True (kind={kind!r}, bootstrap={bootstrap!r})")


def soft_rules(values: Any, prefix: str = "", error: ErrorFactory = ConfigError) -> None:
    """Soft trees: `max_samples` sizes each tree's bootstrap sample, so it needs `bootstrap=true`."""
    ms, bootstrap = lookup(values, "max_samples", None), lookup(values, "bootstrap", False)
    if ms is not None and bootstrap is not True:
        raise error(f"{prefix}.max_samples" if prefix else "max_samples",
                    f"{ms!r} sizes each soft tree's bootstrap sample and needs bootstrap=true, got "
                    f"bootstrap={bootstrap!r}")


def oob_rule(state_update: Any, learner: Any, key: str, error: ErrorFactory = ConfigError) -> None:
    """Out-of-bag state updates need a forest with bootstrap samples, or soft trees with `bootstrap: true`."""
    if state_update != "oob":
        return
    target = str(lookup(learner, "_target_", "") or "")
    bootstrap = lookup(learner, "bootstrap", None)
    if target.endswith("SoftTreeLearner"):
        if bootstrap is not True:
            raise error(key, "'oob' with soft trees needs each tree fitted on its own bootstrap sample: set "
                             f"learner.bootstrap=true (got bootstrap={bootstrap}), or {key}=in_sample")
        return
    kind = lookup(learner, "kind", "random")
    if not target.endswith("ForestLearner") or bootstrap is False or (kind == "extra" and not bootstrap):
        raise error(key, "'oob' needs a bootstrap forest (learner: forest with kind=random or bootstrap=true), "
                         f"got learner {target or '?'} kind={kind} bootstrap={bootstrap}; set {key}=in_sample")


def split_fractions(value: Any, key: str = "data.split", error: ErrorFactory = ConfigError) -> Sequence[float]:
    """The {train, val, test} fractions of `data.split`: each >= 0, with a positive sum."""
    try:
        fr = [float(value.get(k, 0.0)) for k in SPLITS]
    except (TypeError, ValueError, AttributeError):
        raise error(key, f"expected {{train, val, test}} fractions, got {value!r}") from None
    if any(f < 0 for f in fr) or sum(fr) <= 0:
        raise error(key, f"fractions must be >= 0 with a positive sum, got {fr}")
    return fr
