"""The cascaded pose regressor (paper §4, Algorithms 1 and 2): model, training, checkpoints.

`CascadedPoseRegressor` is the estimator: mean-shift initialisation (init.py),
then stages in the order of Algorithm 2 - root (5), torso (10), and the four
limbs (5 each, interleaved; a limb's DOF move only that limb's joints, so the
limbs are independent and their order does not matter). A stage computes its
pose-indexed features under the current estimate (features.py), asks its
regressor for a direction and adds `beta` times it to its DOF (Eq. 1 / 5). It is
an `nn.Module` that scripts with `torch.jit.script` and runs batched.

`CascadeFitter` trains it stage by stage (Algorithm 1): targets from the
objective (objectives.py), features sampled with a generator seeded from
`(seed, stage index)`, one learner fit, a line search for beta on the whole
training set, then the train (and validation) states move on. Only one stage's
feature matrix exists at a time. Its `state_dict` holds the stages so far and
the current states, so a resumed fit is bit-identical to an uninterrupted one.

Defaults versus the paper. `CascadeConfig`'s defaults are the best joint-error
target measured on the shared mocap (clip-held-out), which departs from a
literal reading of the paper in four documented, switchable places:
`objective="gauss_newton"` (Newton boosting: the per-frame damped
Gauss-Newton step instead of the raw gradient of Eq. 3, whose translation and
rotation components differ ~50x in scale), `target="stage"` (the residual
against the stage's own ground truth `q^{s,*}` of Algorithm 1, line 3, so the
root stage aims at the true root rather than at a compromise for the A-pose
limbs), `feature_mode="relative"` (probe depth relative to the probe, see
features.py) and `init_pose="mean"` (the training set's mean joint angles
instead of the A-pose). `objective="pose_gradient", precondition="none", target="full",
feature_mode="depth_difference", init_pose="a_pose"` is the paper verbatim.
The line search always minimises Eq. 4 against the true joints
(`line_search_loss="full"`), so the Eq. 2 training loss never increases.

Checkpoints (`save` / `load`) are a safetensors file: tensors plus a JSON header
(config, skeleton names, camera, per-stage metadata). Loading never unpickles.
"""

import dataclasses
import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Tuple, Union

import torch
from torch import Tensor, nn

from .. import __version__
from ..config.constraints import CASCADE, ConfigError, cascade_rules, check
from ..config.defaults import cascade_defaults, node_defaults
from ..data.compact import CompactDepth, DepthSource, SpilledDepth, source_len, source_select
from ..data.dataset import DepthDataset
from ..evaluation.metrics import exact_mean, group_errors_cm
from ..io.checkpoint import CheckpointError
from ..io.integrity import tensors_sha256
from ..learners.protocol import (
    Learner,
    StageContext,
    stage_regressor_class,
    stage_regressor_kinds,
    supports_oob,
    supports_partition,
    supports_stage_context,
    supports_stage_oob,
)
from ..ops.foreground import foreground_points as grid_foreground_points
from ..ops.foreground import grid_rays, mean_shift, person_found
from ..ops.probes import features_from_image, probe_matrix
from ..skeleton.definition import Skeleton
from .features import FEATURE_MODES, FeatureSpec, _intrinsics, sample_features, stage_features
from .inputs import check_camera, check_inputs
from .init import DEFAULT_ROOT, fit_root_offset, foreground_points, pose_from_mode, root_mode
from .leaves import joint_space_leaves, partition_predictions
from .objectives import (
    FEATURE_FRAMES,
    OBJECTIVES,
    Objective,
    line_search,
    make_objective,
    root_feature_frames,
    root_frame_from_joints,
    step_loss,
)

if TYPE_CHECKING:
    from .backfit import BackfitConfig

log = logging.getLogger("cascade_torch.model")

FORMAT = "cascade_torch.cascade"
FORMAT_VERSION = 1
LIMB_GROUPS: Tuple[str, ...] = ("left_arm", "right_arm", "left_leg", "right_leg")


# Header entries that version-1 files written by older code may lack, with the value the
# loader has always given such files. A model must predict as it was trained, so a
# missing entry takes the value of its time, never today's default (conf/ may change).
HEADER_V1_MIGRATION: Dict[str, Any] = {
    "config.feature_frame": "joint",  # files from before feature_frame: probes follow their joint
    "stages.feature_mode": "depth_difference",  # files from before feature_mode: Eq. 6 features
    "stages.feature_clip": 0.5,  # files from before feature_clip
    "config.body_stages": 0,  # files from before whole-body stages
    "config.lead_body_stages": 0,  # files from before whole-body stages ahead of the limbs
    "config.leaf_fit": "target",  # files from before joint-space leaves
    "config.leaf_iters": 1,
    "config.limb_probe_scale": [],
    "config.group_joints": "moved",  # files from before per-round limb probe radii
}
_INIT_KEYS: Dict[str, str] = {"bandwidth": "init_bandwidth", "iters": "init_iters", "stride": "init_stride",
                              "n_points": "init_points"}

# (objective, precondition) as older files and configs store them -> the name of what they
# computed: the damped Gauss-Newton target was `pose_gradient` with that preconditioner.
RENAMED_OBJECTIVES: Dict[Tuple[str, str], str] = {("pose_gradient", "gauss_newton"): "gauss_newton"}


def migrate_objective(config: Dict[str, Any]) -> Dict[str, Any]:
    """A copy of a `CascadeConfig` dict with an objective named as it is today.

    `objective="pose_gradient", precondition="gauss_newton"` becomes
    `objective="gauss_newton", precondition="none"` (the same targets); every objective
    but pose_gradient gets `precondition="none"`, since none of them ever read it (an
    older euler run stores the package default of its time, "gauss_newton"). Anything
    else is returned unchanged, so a current dict passes through as it is.

    Args:
        config: `CascadeConfig.to_dict()` of any version (extra keys such as Hydra's
            `_target_` are kept).

    Returns:
        the migrated copy.
    """
    out = dict(config)
    objective, precondition = out.get("objective"), out.get("precondition")
    if not isinstance(objective, str) or not isinstance(precondition, str):
        return out
    out["objective"] = RENAMED_OBJECTIVES.get((objective, precondition), objective)
    if out["objective"] != "pose_gradient":
        out["precondition"] = "none"
    return out


def migrate_header(header: Dict[str, Any]) -> Dict[str, Any]:
    """A copy of a version-1 checkpoint header with every entry of `HEADER_V1_MIGRATION`
    present and its objective named as today (`migrate_objective`, applied to the config
    and the header's own `objective` entry together)."""
    out = dict(header)
    out["config"] = dict(header.get("config") or {})
    out["stages"] = [dict(st) for st in header.get("stages", [])]
    for path, value in HEADER_V1_MIGRATION.items():
        where, key = path.split(".")
        for entry in ([out["config"]] if where == "config" else out["stages"]):
            entry.setdefault(key, value)
    if "objective" in out:
        # the header's objective is the one inference reads; the config's is its record
        cfg = migrate_objective({**out["config"], "objective": out["objective"]})
        out["objective"] = cfg["objective"]
        if "objective" not in out["config"]:
            del cfg["objective"]
        out["config"] = cfg
    return out


# ------------------------------------------------------------------------- config
def _default(name: str) -> Any:
    """A field whose default is `model.cascade.<name>` of the default train config (conf/)."""
    return dataclasses.field(default_factory=lambda: cascade_defaults()[name])


def _config_error(key: str, message: str) -> ConfigError:
    return ConfigError(f"CascadeConfig.{key}", message)


@dataclass
class CascadeConfig:
    """Settings of the cascade and its training (Hydra: `_target_: cascade_torch.model.cascade.CascadeConfig`).

    Every default is the value in conf/model/cascade.yaml (and its default stage
    preset, conf/model/stages/s5_10_5.yaml): `CascadeConfig()` is the cascade of a
    plain `python -m cascade_torch.train`. The ranges are `config.constraints.CASCADE`.

    Attributes:
        objective: "gauss_newton" (damped Gauss-Newton steps on the joint error, not in
            the paper), "pose_gradient" (the paper's Eq. 3), "joint_position" or "euler"
            (objectives.py).
        root_stages, torso_stages, limb_stages: stage counts (paper: 5, 10, 5 per limb).
        body_stages: whole-body refinement stages after the limbs, each over all 38 DOF
            (not in the paper; 0 = its cascade).
        lead_body_stages: whole-body stages between the torso and the limbs (not in the
            paper): they move the limbs off the initial pose with probes around every joint,
            as the joint-position regressor's root and torso stages do, before the limb
            stages, whose probes only see the neighbourhood of the limb's current estimate.
        n_features: features sampled per stage.
        probe_radius: the limbs' probe-ball radius of Eq. 8, metres.
        limb_probe_scale: factors on `probe_radius` for the limb stages of the first
            rounds (the last factor for later rounds; empty = 1): a limb starts at the
            mean pose, and probes around a hanging arm cannot see a raised one.
        unary_fraction: share of unary (i = j) features.
        feature_mode: "depth_difference" (Eq. 6) or "relative" (features.combine_probes).
        feature_frame: what turns a probe's canonical offset into the camera frame for the
            angle objectives: "joint" (the joint's world transform under the current q,
            Eq. 7) or "root" (the root's rotation and the joint's position: the offset
            turns with the body, not with the limb's current, possibly wrong, angles; the
            joint-position objective always indexes this way).
        feature_clip: clamp of the relative features, metres.
        precondition: pose_gradient only: "none" (paper) or "jacobi" (objectives.PoseGradient);
            "none" for every other objective.
        target: "full" or "stage" ground truth of the gauss_newton and pose_gradient
            targets (objectives.JointResidual).
        max_train_samples: frames per stage the learner is fitted on (a seeded random
            subset; the line search and the state update always use every frame); None = all.
        line_search_loss: "full" (Eq. 4 against the true joints: the training loss of
            Eq. 2 never increases) or "stage" (against the stage's own ground truth,
            consistent with target="stage"; then only that loss is monotone).
        gn_damping: Levenberg-Marquardt damping of objective="gauss_newton" (and of the
            leaf steps of leaf_fit="joint").
        gn_iters: Gauss-Newton steps summed into each target of objective="gauss_newton".
        gn_prior: "zero" or "truth": what gauss_newton's damping pulls towards
            (objectives.GaussNewton).
        line_search_beta0: first trial step of a group's first line search (later
            stages start from the previous beta of their group).
        line_search_rel_tol: relative accuracy of beta at which Brent's method stops.
        init_bandwidth, init_iters, init_stride, init_points: mean-shift initialisation.
        init_depth_offset, init_height_offset: root offset from the mode when not learned.
        learn_root_offset: replace those by the training-set mean of `q*_root - mode`.
        init_pose: "a_pose" (paper §4.3), "mean" (the training set's mean joint
            angles; root rotation 0, so still upright and facing the camera) or
            "perturbed" (a tracking cascade: every training and validation frame starts
            at its true pose plus Gaussian noise of `init_noise`, as a previous frame's
            estimate would; use it with `infer tracking=true`, its single-frame
            figures mean nothing).
        init_noise: standard deviations of "perturbed": root translation (metres per
            axis), root rotation and joint angles (radians).
        target_weight: "none" or "joint_metric": fit the learner on targets whose
            columns are scaled by `sqrt(mean diag(J^T J))` of the stage's DOF (how far
            the joints move per unit of each DOF), so the forest's squared-error splits
            weigh a DOF by its effect on the joints instead of by its unit (metres
            against radians, a wrist against the pelvis); the predictions are scaled
            back, so the model's outputs keep their meaning. No effect on
            joint_position, whose outputs are all metres.
        state_update: how the training poses move after a stage: "in_sample" (the
            fitted learner's predictions on its own training frames, Algorithm 1
            verbatim) or "oob" (each frame moved by the trees that did not see it,
            `learners.forest.oob_predictions`, or for soft trees with bootstrap their
            `fit_stage_oob`; the same for the line search): deep trees
            nearly reproduce their training targets, so in-sample updates leave the
            training poses far closer to the truth than test poses at the same stage,
            and every later stage learns from residuals it will never meet at test time.
        group_joints: joint_position only: what a stage of a group regresses, "moved"
            (every joint its DOF move: root and torso stages move the whole body) or "own"
            (the joints the group sets directly, the angle objectives' hierarchy).
        leaf_fit: "target" (each leaf holds the mean stage target of its frames, what the
            learner fits) or "joint" (angle objectives with a forest: each leaf's value is
            refitted as the damped Gauss-Newton step that lowers its frames' joint error
            together, on the forest's own partition, `model.leaves`).
        leaf_iters: Gauss-Newton re-linearisations of leaf_fit="joint".
        seed: seeds every stage's feature sampling, subsampling and learner.
    """

    objective: str = _default("objective")
    root_stages: int = _default("root_stages")
    torso_stages: int = _default("torso_stages")
    limb_stages: int = _default("limb_stages")
    body_stages: int = _default("body_stages")
    lead_body_stages: int = _default("lead_body_stages")
    n_features: int = _default("n_features")
    probe_radius: float = _default("probe_radius")
    limb_probe_scale: Tuple[float, ...] = _default("limb_probe_scale")
    unary_fraction: float = _default("unary_fraction")
    feature_mode: str = _default("feature_mode")
    feature_frame: str = _default("feature_frame")
    feature_clip: float = _default("feature_clip")
    precondition: str = _default("precondition")
    target: str = _default("target")
    max_train_samples: Optional[int] = _default("max_train_samples")
    line_search_loss: str = _default("line_search_loss")
    gn_damping: float = _default("gn_damping")
    gn_iters: int = _default("gn_iters")
    gn_prior: str = _default("gn_prior")
    line_search_beta0: float = _default("line_search_beta0")
    line_search_rel_tol: float = _default("line_search_rel_tol")
    init_bandwidth: float = _default("init_bandwidth")
    init_iters: int = _default("init_iters")
    init_stride: int = _default("init_stride")
    init_points: int = _default("init_points")
    init_depth_offset: float = _default("init_depth_offset")
    init_height_offset: float = _default("init_height_offset")
    learn_root_offset: bool = _default("learn_root_offset")
    init_pose: str = _default("init_pose")
    init_noise: Tuple[float, float, float] = _default("init_noise")
    target_weight: str = _default("target_weight")
    state_update: str = _default("state_update")
    group_joints: str = _default("group_joints")
    leaf_fit: str = _default("leaf_fit")
    leaf_iters: int = _default("leaf_iters")
    seed: int = _default("seed")

    def __post_init__(self) -> None:
        if not isinstance(self.init_noise, (str, bytes)) and hasattr(self.init_noise, "__iter__"):
            self.init_noise = tuple(self.init_noise)  # a Hydra ListConfig or a JSON list
        if not isinstance(self.limb_probe_scale, (str, bytes)) and hasattr(self.limb_probe_scale, "__iter__"):
            self.limb_probe_scale = tuple(float(v) for v in self.limb_probe_scale)
        self.validate()

    def validate(self) -> None:
        """Raise `ConfigError` (a ValueError) naming the first bad key (`config.constraints.CASCADE`)."""
        values = dataclasses.asdict(self)
        check(CASCADE, values, error=_config_error)
        cascade_rules(values, error=_config_error)

    def stage_groups(self) -> List[str]:
        """Group of every stage in Algorithm 2's order; limbs interleaved per round."""
        return (["root"] * self.root_stages + ["torso"] * self.torso_stages + ["body"] * self.lead_body_stages
                + [g for _ in range(self.limb_stages) for g in LIMB_GROUPS] + ["body"] * self.body_stages)

    def stage_probe_radius(self, stage: int) -> float:
        """Eq. 8's criterion radius of stage `stage` (0-based): `probe_radius`, times the
        `limb_probe_scale` entry of the stage's limb round (the last entry for later rounds)."""
        groups = self.stage_groups()
        if groups[stage] not in LIMB_GROUPS or not self.limb_probe_scale:
            return self.probe_radius
        rnd = groups[: stage].count(groups[stage])
        return self.probe_radius * float(self.limb_probe_scale[min(rnd, len(self.limb_probe_scale) - 1)])

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "CascadeConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"CascadeConfig: unknown keys {unknown}; expected some of {sorted(names)}")
        return cls(**d)


def canonical_(module: nn.Module) -> nn.Module:
    """Give every buffer and parameter of `module` (and its children) the dense row-major
    layout that a checkpoint restores, in place.

    BLAS kernels pick their path by the strides of their operands (a weight returned
    column-major by `torch.linalg.solve` takes another `addmm` path than its row-major
    copy from a file), so a model whose tensors keep whatever layout fitting left them
    in can predict other bits than the same model loaded from disk.

    Returns:
        `module`.
    """
    for m in module.modules():
        for name, t in list(m._buffers.items()):
            if t is not None and not t.is_contiguous():
                m._buffers[name] = t.contiguous()
        for p in m._parameters.values():
            if p is not None and not p.is_contiguous():
                p.data = p.data.contiguous()
    return module


def derived_seed(seed: int, stage: int, purpose: str) -> int:
    """A 31-bit seed for one stage and purpose, stable across runs and platforms."""
    h = hashlib.sha256(f"cascade:{seed}:{stage}:{purpose}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


# ------------------------------------------------------------------- regressors
def _fit_learner(learner: Learner, X: Tensor, Y: Tensor, seed: int) -> nn.Module:
    """One stage's fit: the learner protocol's `fit(X, Y, seed)` (see `learners.protocol`)."""
    return learner.fit(X, Y, seed=seed)


def _regressor_record(reg: nn.Module) -> Tuple[str, Dict[str, Any], Dict[str, Tensor]]:
    """(kind, JSON metadata, tensors) of a regressor for the checkpoint."""
    kind = type(reg).__name__
    tensors = {k: v.detach().contiguous() for k, v in reg.state_dict().items()}
    meta: Dict[str, Any] = {}
    if hasattr(reg, "checkpoint_meta"):
        meta = dict(reg.checkpoint_meta())
    return kind, meta, tensors


def _as_restored(reg: nn.Module) -> nn.Module:
    """The regressor as a checkpoint restores it (same tensors, same layout), so that the
    model in memory, its checkpoint and its file predict the same bits; a regressor of a
    kind checkpoints do not know is only given the canonical layout."""
    kind, meta, tensors = _regressor_record(reg)
    if kind in stage_regressor_kinds():
        return _build_regressor(kind, meta, tensors)
    return canonical_(reg)


def _build_regressor(kind: str, meta: Dict[str, Any], tensors: Dict[str, Tensor]) -> nn.Module:
    """Rebuild a regressor of a registered kind from its tensors (no code from the file runs)."""
    try:
        cls = stage_regressor_class(kind)
    except KeyError:
        raise CheckpointError(f"unknown regressor kind {kind!r} in checkpoint; expected one of "
                              f"{list(stage_regressor_kinds())}") from None
    return cls.from_checkpoint(tensors, meta)


# ------------------------------------------------------------------------ model
class Stage(nn.Module):
    """One cascade stage: features under the current estimate -> regressor -> beta * step.

    Buffers: `dofs` (D,) long state dims it moves, the feature spec (`joint_a`,
    `joint_b`, `offset_a`, `offset_b`), the derived probe matrix (`anchors`, `A`)
    and `beta` (scalar).
    """

    group: str
    feature_mode: int
    feature_clip: float

    def __init__(self, group: str, dofs: Tensor, spec: FeatureSpec, regressor: nn.Module, beta: float,
                 feature_mode: str = "depth_difference", feature_clip: float = 0.5) -> None:
        super().__init__()
        self.group = group
        if feature_mode not in FEATURE_MODES:
            raise ValueError(f"feature_mode must be one of {list(FEATURE_MODES)}, got {feature_mode!r}")
        self.feature_mode = FEATURE_MODES.index(feature_mode)
        self.feature_clip = float(feature_clip)
        self.register_buffer("dofs", torch.as_tensor(dofs, dtype=torch.long).clone())
        for k, v in spec.tensors().items():
            self.register_buffer(k, v.clone())
        anchors, A = probe_matrix(spec.joint_a, spec.joint_b, spec.offset_a, spec.offset_b)
        self.register_buffer("anchors", anchors, persistent=False)
        self.register_buffer("A", A, persistent=False)
        self.register_buffer("beta", torch.tensor(float(beta), dtype=torch.float32))
        self.regressor = regressor
        canonical_(self)

    @torch.jit.unused
    def spec(self) -> FeatureSpec:
        return FeatureSpec(self.joint_a, self.joint_b, self.offset_a, self.offset_b)

    @torch.jit.unused
    def feature_mode_name(self) -> str:
        return FEATURE_MODES[self.feature_mode]

    def features(self, depth: Tensor, R: Tensor, p: Tensor, intrinsics: Tensor) -> Tensor:
        """(B, F) features of full images."""
        return features_from_image(depth, R, p, self.anchors, self.A, intrinsics, self.feature_mode,
                                   self.feature_clip)

    def forward(self, depth: Tensor, R: Tensor, p: Tensor, intrinsics: Tensor) -> Tensor:
        """Step (B, D) = beta * regressor(features)."""
        x = features_from_image(depth, R, p, self.anchors, self.A, intrinsics, self.feature_mode,
                                self.feature_clip)
        return self.beta * self.regressor(x)


CHECKSUM_KEY = "sha256"
"""Header entry of a model file that holds `tensors_sha256` of its tensors and the rest of the header."""


def _canonical_header(header: Dict[str, Any]) -> str:
    """The header as sorted-key JSON without the checksum entry (what the checksum covers)."""
    return json.dumps({k: v for k, v in header.items() if k != CHECKSUM_KEY}, sort_keys=True)


def _check_safetensors_frame(path: str) -> None:
    """Refuse an empty, truncated or non-safetensors file with a plain reason.

    safetensors itself reports a file that is not one of its own as "header too large",
    which misleads; the first 8 bytes are the little-endian header size, so a bound on
    it against the file size tells these cases apart.

    Raises:
        CheckpointError: naming the file and what is wrong with it.
    """
    size = os.path.getsize(path)
    if size == 0:
        raise CheckpointError(f"{path} is empty (0 bytes); expected a model file")
    with open(path, "rb") as f:
        head = f.read(9)
    if head[:2] == b"PK":
        raise CheckpointError(f"{path} is a zip archive (a trainer checkpoint or TorchScript file?), not a "
                              f"safetensors model file; a trainer checkpoint must end in .ckpt")
    if len(head) < 9:
        raise CheckpointError(f"{path} is {size} bytes: too short for a safetensors model file (truncated?)")
    n = int.from_bytes(head[:8], "little")
    if head[8:9] != b"{" or n > size - 8:
        raise CheckpointError(f"{path} is not a safetensors model file or is truncated (its first 8 bytes give a "
                              f"header of {n} bytes in a file of {size} bytes)")


class CascadedPoseRegressor(nn.Module):
    """Depth image -> pose q (B, 38) and joints (B, J, 3) by the paper's Algorithm 2.

    Args:
        camera: a `Camera` (its intrinsics and image size are copied into buffers).
        objective: name of the objective the stages were trained with.
        skeleton: the skeleton (default: `Skeleton.default()`).
        bones: default body (n_bones,) used when `forward` gets none.
        root_offset: (3,) mode -> root offset of the initialisation.
        init_q: (38,) initial pose (default `skeleton.a_pose()`; the root part is replaced).
        init: dict with `bandwidth`, `iters`, `stride`, `n_points`.
        config: the `CascadeConfig` dict (stored in checkpoints); its `feature_frame`
            says how the stages index their features.

    What is not given (objective, init entries, root_offset, config's feature_frame)
    is the `CascadeConfig` default (conf/model/cascade.yaml); a checkpoint always gives
    all of them (`from_parts` fills those an older file lacks, see `migrate_header`).
    """

    objective: str
    feature_frame: str
    height: int
    width: int
    near: float
    far: float
    person_min_points: int
    init_bandwidth: float
    init_iters: int
    init_stride: int
    init_points: int
    j_lf: int
    j_rf: int
    j_root: int
    j_ub: int

    def __init__(self, camera: Any, objective: Optional[str] = None, skeleton: Optional[Skeleton] = None,
                 bones: Optional[Tensor] = None, root_offset: Optional[Tensor] = None,
                 init: Optional[Dict[str, Any]] = None, config: Optional[Dict[str, Any]] = None,
                 init_q: Optional[Tensor] = None) -> None:
        super().__init__()
        self.skeleton = skeleton if skeleton is not None else Skeleton.default()
        intr, H, W = _intrinsics(camera)
        self.camera_dict = {k: float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy")}
        self.camera_dict.update(width=W, height=H, near=float(getattr(camera, "near", 0.5)),
                                far=float(getattr(camera, "far", 4.5)))
        self.height, self.width = H, W
        self.near, self.far = float(self.camera_dict["near"]), float(self.camera_dict["far"])
        self.person_min_points = int(node_defaults("person", "runtime")["min_points"])
        self.objective = objective
        missing = (objective is None or root_offset is None or "feature_frame" not in (config or {})
                   or not set(_INIT_KEYS) <= set(init or {}))
        d = cascade_defaults() if missing else {}  # the one source: conf/model/cascade.yaml
        objective = d["objective"] if objective is None else objective
        ini = {**{k: d[f] for k, f in _INIT_KEYS.items() if f in d}, **(init or {})}
        if root_offset is None:
            root_offset = torch.tensor([0.0, d["init_height_offset"], d["init_depth_offset"]])
        config = {**({"feature_frame": d["feature_frame"]} if "feature_frame" in d else {}), **(config or {})}
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {list(OBJECTIVES)}, got {objective!r}")
        self.init_bandwidth = float(ini["bandwidth"])
        self.init_iters = int(ini["iters"])
        self.init_stride = int(ini["stride"])
        self.init_points = int(ini["n_points"])
        self.config_dict: Dict[str, Any] = dict(config)
        self.feature_frame = str(self.config_dict["feature_frame"])
        if self.feature_frame not in FEATURE_FRAMES:
            raise ValueError(f"feature_frame must be one of {list(FEATURE_FRAMES)}, got {self.feature_frame!r}")
        names = self.skeleton.joint_names
        self.j_lf, self.j_rf = names.index("lfemur"), names.index("rfemur")
        self.j_root, self.j_ub = names.index("root"), names.index("upperback")
        self.register_buffer("intrinsics", intr)
        b = self.skeleton.default_bones() if bones is None else torch.as_tensor(bones, dtype=torch.float32)
        self.register_buffer("default_bones", b.clone())
        # the initial pose's joint angles (root translation and rotation are ignored)
        ip = self.skeleton.a_pose() if init_q is None else torch.as_tensor(init_q, dtype=torch.float32)
        self.register_buffer("a_pose", ip.clone())
        off = torch.as_tensor(root_offset).float()
        self.register_buffer("root_offset", off.clone())
        self.register_buffer("default_root", torch.tensor(DEFAULT_ROOT))
        self.stages = nn.ModuleList()
        canonical_(self)

    # ------------------------------------------------------------ camera
    @torch.jit.export
    def set_camera(self, fx: float, fy: float, cx: float, cy: float, height: int, width: int,
                   near: float = 0.5, far: float = 4.5) -> None:
        """Run on frames of another camera (the features are metric: no re-training).

        The intrinsics are rounded to float32 as the constructor does, so setting the
        model's own camera changes no bit. A saved model keeps the camera set last.

        Args:
            fx, fy, cx, cy: intrinsics in pixels. height, width: image size in pixels.
            near, far: valid depth range in metres (`person`).

        Raises:
            ValueError: naming the bad value.
        """
        check_camera(fx, fy, cx, cy, height, width, near, far)
        self.intrinsics = torch.tensor([fx, fy, cx, cy], dtype=torch.float32)
        self.height, self.width = int(height), int(width)
        self.near, self.far = float(near), float(far)
        if not torch.jit.is_scripting():
            v: List[float] = self.intrinsics.tolist()
            self.camera_dict = {"fx": v[0], "fy": v[1], "cx": v[2], "cy": v[3], "width": self.width,
                                "height": self.height, "near": self.near, "far": self.far}

    @torch.jit.export
    def person(self, depth: Tensor) -> Tensor:
        """(B,) bool: whether each frame shows a person (`ops.foreground.person_found`);
        False for empty, all-background, NaN, inf, zero and wrong-unit frames."""
        if depth.dim() != 3 or depth.shape[1] != self.height or depth.shape[2] != self.width:
            raise ValueError(f"depth must have shape (B, {self.height}, {self.width}), got {depth.shape}")
        rays = grid_rays(self.intrinsics, self.height, self.width, self.init_stride)
        pts4, cnt = grid_foreground_points(depth.to(torch.float32).contiguous(), rays, self.init_stride,
                                           self.init_points)
        return person_found(pts4, cnt, self.person_min_points, self.near, self.far)

    # ------------------------------------------------------------ inference
    def initial(self, depth: Tensor) -> Tuple[Tensor, Tensor]:
        """q0 (B, 38) and valid (B,) of the mean-shift initialisation."""
        pts, cnt = foreground_points(depth, self.intrinsics, self.init_stride, self.init_points)
        mode = mean_shift(pts, self.init_bandwidth, self.init_iters)
        return pose_from_mode(mode, cnt, self.a_pose, self.root_offset, self.default_root)

    def _frames_from_joints(self, J: Tensor) -> Tuple[Tensor, Tensor]:
        R = root_frame_from_joints(J, self.j_lf, self.j_rf, self.j_root, self.j_ub)
        return R.unsqueeze(1).expand(-1, J.shape[1], -1, -1), J

    @torch.jit.export
    def forward_with_valid(self, depth: Tensor, bones: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Tensor]:
        """Like `forward`, plus valid (B,) bool: False where the frame had no foreground
        (those frames return the initial pose unchanged)."""
        check_inputs(depth, bones, None, int(self.default_bones.shape[0]), int(self.a_pose.shape[0]))
        if depth.dim() != 3 or depth.shape[1] != self.height or depth.shape[2] != self.width:
            raise ValueError(f"depth must have shape (B, {self.height}, {self.width}), got {depth.shape}")
        # row-major, so that a view of a batch predicts the same bits as its copy
        depth = depth.to(torch.float32).contiguous()
        b = self.default_bones if bones is None else bones.to(torch.float32).contiguous()
        q0, valid = self.initial(depth)
        B = depth.shape[0]
        if self.objective == "joint_position":
            J0 = self.skeleton.joints(q0, b)
            J = J0
            for stage in self.stages:
                R, p = self._frames_from_joints(J)
                step = stage(depth, R, p, self.intrinsics)
                J = J.reshape(B, -1).index_add(1, stage.dofs, step).reshape(J0.shape)
            J = torch.where(valid.view(B, 1, 1), J, J0)
            return q0, J, valid
        q = q0
        for stage in self.stages:
            R, p = self.skeleton.frames(q, b)
            if self.feature_frame == "root":
                R = root_feature_frames(R, self.j_root)
            q = q.index_add(1, stage.dofs, stage(depth, R, p, self.intrinsics))
        q = torch.where(valid.view(B, 1), q, q0)
        return q, self.skeleton.joints(q, b), valid

    def forward(self, depth: Tensor, bones: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        """Estimate the pose.

        Args:
            depth: (B, H, W) float32 metres, `BACKGROUND` where nothing.
            bones: (n_bones,) or (B, n_bones) body; `default_bones` if None.

        Returns:
            q: (B, 38) (for the joint_position objective: the initial pose, which that
            model does not refine); joints: (B, J, 3) metres, camera frame.
        """
        q, J, _ = self.forward_with_valid(depth, bones)
        return q, J

    # ------------------------------------------------------------- checkpoints
    @torch.jit.unused
    def header(self) -> Dict[str, Any]:
        stages = []
        for i, st in enumerate(self.stages):
            kind, meta, _ = _regressor_record(st.regressor)
            stages.append({"index": i, "group": st.group, "n_features": int(st.joint_a.shape[0]),
                           "n_outputs": int(st.dofs.shape[0]), "beta": float(st.beta),
                           "feature_mode": st.feature_mode_name(), "feature_clip": st.feature_clip,
                           "regressor": kind, "regressor_meta": meta})
        return {
            "format": FORMAT, "version": FORMAT_VERSION, "package_version": __version__,
            "objective": self.objective, "camera": self.camera_dict, "config": self.config_dict,
            "init": {"bandwidth": self.init_bandwidth, "iters": self.init_iters, "stride": self.init_stride,
                     "n_points": self.init_points},
            "skeleton": {"dof_names": list(self.skeleton.dof_names), "joint_names": list(self.skeleton.joint_names),
                         "bone_names": list(self.skeleton.bone_names)},
            "stages": stages,
        }

    @torch.jit.unused
    def tensors(self, copy: bool = True) -> Dict[str, Tensor]:
        """Every tensor of the model by name (what `save` writes and `from_parts` reads).

        Args:
            copy: return copies (a snapshot that later in-place changes, such as
                back-fitting's leaf values, leave alone); False returns the tensors
                themselves where they are contiguous (all are; see "Same config and seed,
                same bits"), for a caller that only reads them at once: saving a
                paper-size model then needs no second copy of its forests (about 2 GB).
        """
        out = {"intrinsics": self.intrinsics, "default_bones": self.default_bones, "root_offset": self.root_offset,
               "init_q": self.a_pose}
        for i, st in enumerate(self.stages):
            for k in ("dofs", "joint_a", "joint_b", "offset_a", "offset_b", "beta"):
                out[f"stages.{i}.{k}"] = getattr(st, k)
            _, _, reg = _regressor_record(st.regressor)
            for k, v in reg.items():
                out[f"stages.{i}.regressor.{k}"] = v
        if not copy:
            res: Dict[str, Tensor] = {}
            seen = set()
            for k, v in out.items():
                t = v.detach().contiguous()
                ptr = t.untyped_storage().data_ptr()
                # a tensor held twice (stages that share a regressor, as test models do) is
                # copied: safetensors refuses shared storage, and a reload must not share it
                res[k] = t.clone() if ptr and ptr in seen else t
                seen.add(ptr)
            return res
        return {k: v.detach().contiguous().clone() for k, v in out.items()}

    @torch.jit.unused
    def save(self, path: Union[str, os.PathLike]) -> None:
        """Write a safetensors checkpoint atomically (temporary file, then os.replace)."""
        from safetensors.torch import save_file

        from ..io.atomic import atomic_write

        tensors, header = self.tensors(copy=False), self.header()  # read once, right here
        # the checksum lives inside the one header entry (a second metadata key could be
        # serialised in any order, and the same model must give the same bytes)
        header[CHECKSUM_KEY] = tensors_sha256(tensors, _canonical_header(header))
        meta = {"cascade_torch": json.dumps(header)}
        atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=meta))

    @classmethod
    @torch.jit.unused
    def from_parts(cls, header: Dict[str, Any], tensors: Dict[str, Tensor],
                   skeleton: Optional[Skeleton] = None) -> "CascadedPoseRegressor":
        """Rebuild from `header()` and `tensors()` (checks the skeleton and shapes)."""
        from types import SimpleNamespace

        if header.get("format") != FORMAT or header.get("version") != FORMAT_VERSION:
            raise CheckpointError(f"not a {FORMAT} v{FORMAT_VERSION} checkpoint: format "
                                  f"{header.get('format')!r} version {header.get('version')!r}")
        header = migrate_header(header)
        skel = skeleton if skeleton is not None else Skeleton.default()
        want = {"dof_names": skel.dof_names, "joint_names": skel.joint_names, "bone_names": skel.bone_names}
        for k, v in want.items():
            got = header.get("skeleton", {}).get(k)
            if list(got or []) != list(v):
                raise CheckpointError(f"checkpoint was trained for another skeleton: its {k} are {got}, this "
                                      f"skeleton's are {list(v)}")
        try:
            model = cls(SimpleNamespace(**header["camera"]), header["objective"], skel,
                        bones=tensors["default_bones"], root_offset=tensors["root_offset"], init=header["init"],
                        config=header["config"], init_q=tensors.get("init_q"))
            for st in header["stages"]:
                i = st["index"]
                pre = f"stages.{i}."
                spec = FeatureSpec(tensors[pre + "joint_a"], tensors[pre + "joint_b"], tensors[pre + "offset_a"],
                                   tensors[pre + "offset_b"])
                regt = {k[len(pre) + len("regressor."):]: v for k, v in tensors.items()
                        if k.startswith(pre + "regressor.")}
                reg = _build_regressor(st["regressor"], st.get("regressor_meta", {}), regt)
                model.stages.append(Stage(st["group"], tensors[pre + "dofs"], spec, reg,
                                          float(tensors[pre + "beta"]), st["feature_mode"],
                                          float(st["feature_clip"])))
        except KeyError as e:
            raise CheckpointError(f"checkpoint is missing entry {e}") from None
        return model

    @classmethod
    @torch.jit.unused
    def load(cls, path: Union[str, os.PathLike], skeleton: Optional[Skeleton] = None) -> "CascadedPoseRegressor":
        """Read a checkpoint written by `save` (safetensors + JSON header; nothing is unpickled).

        Raises:
            FileNotFoundError: no file. CheckpointError: not a cascade checkpoint, or
            one trained for another skeleton (the message says which names differ).
        """
        from safetensors import safe_open

        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no checkpoint at {path}")
        _check_safetensors_frame(path)
        try:
            with safe_open(path, framework="pt") as f:
                meta = f.metadata() or {}
                tensors = {k: f.get_tensor(k) for k in f.keys()}
        except Exception as e:  # safetensors raises its own error types
            raise CheckpointError(f"{path} is not a safetensors cascade checkpoint (damaged?): {e}") from None
        if "cascade_torch" not in meta:
            raise CheckpointError(f"{path} has no cascade_torch header")
        try:
            header = json.loads(meta["cascade_torch"])
        except ValueError as e:
            raise CheckpointError(f"{path}: its cascade_torch header is not valid JSON (damaged file?): {e}") from None
        if not isinstance(header, dict):
            raise CheckpointError(f"{path}: its cascade_torch header is not a JSON object (damaged file?)")
        want = header.pop(CHECKSUM_KEY, None)
        if want is None:
            # files written before checksums existed: nothing to compare, they still load
            log.info("%s carries no content checksum (written by an older version); not verified", path)
        else:
            got = tensors_sha256(tensors, _canonical_header(header))
            if got != want:
                raise CheckpointError(f"{path} is damaged: content checksum mismatch (sha256 {got[:16]}... of its "
                                      f"tensors and header, expected {str(want)[:16]}... as written)")
        return cls.from_parts(header, tensors, skeleton)


# ----------------------------------------------------------------------- training
class FrameSet:
    """Frames to train or validate on.

    Args:
        depth: (N, H, W) float32 metres, or a `CompactDepth` of N frames.
        q_star: (N, 38) ground-truth poses.
        bones: (N, n_bones) or (n_bones,) bodies.
        camera: the `Camera` the frames were rendered with.
        joints: (N, J, 3) ground-truth joints; computed from q_star and bones if None.
    """

    def __init__(self, depth: DepthSource, q_star: Tensor, bones: Tensor, camera: Any,
                 joints: Optional[Tensor] = None) -> None:
        N = source_len(depth)
        if q_star.shape != (N, 38):
            raise ValueError(f"q_star must have shape ({N}, 38), got {tuple(q_star.shape)}")
        self.depth = depth
        self.q_star = q_star.float()
        self.bones = bones.float() if bones.dim() == 2 else bones.float().expand(N, -1).contiguous()
        if self.bones.shape[0] != N:
            raise ValueError(f"bones must have {N} rows, got {tuple(bones.shape)}")
        self.camera = camera
        self.joints = joints.float() if joints is not None else None

    def __len__(self) -> int:
        return source_len(self.depth)

    @classmethod
    def from_dataset(cls, ds: Any, max_frames: Optional[int] = None,
                     rows: Optional[Tensor] = None, depth_store: str = "memory",
                     spill_dir: Optional[str] = None) -> "FrameSet":
        """A `DepthDataset` split as compact crops.

        Args:
            ds: the split.
            max_frames: keep this many frames, evenly spaced over the split (so every
                clip contributes), when it holds more; None = all.
            rows: explicit positions in the split instead (overrides max_frames).
            depth_store: "memory" (a `CompactDepth`, about 45 KB a frame of memory) or
                "file" (a `SpilledDepth`: the same crops in a temporary file, read a chunk
                of frames at a time; the same features to the bit).
            spill_dir: folder of the temporary file of "file" (None: the system's).
        """
        if depth_store not in DEPTH_STORES:
            raise ValueError(f"depth_store must be one of {list(DEPTH_STORES)}, got {depth_store!r}")
        n = len(ds)
        if rows is None:
            if max_frames is not None and int(max_frames) < n:
                rows = torch.unique(torch.linspace(0, n - 1, int(max_frames)).round().long())
            else:
                rows = torch.arange(n)
        rows = torch.as_tensor(rows, dtype=torch.long)
        src: DepthSource = (SpilledDepth.from_dataset(ds, rows, directory=spill_dir) if depth_store == "file"
                            else CompactDepth.from_dataset(ds, rows))
        return cls(src, ds.q[rows], ds.bones[rows], ds.camera, ds.joints[rows])

    def subset(self, rows: Tensor) -> "FrameSet":
        j = None if self.joints is None else self.joints[rows]
        return FrameSet(source_select(self.depth, rows), self.q_star[rows], self.bones[rows], self.camera, j)


Frames = Union[FrameSet, DepthDataset]
"""What the fitter trains on: frames in memory, or a dataset split on disk."""


DEPTH_STORES = ("memory", "file")
"""Where the fitter keeps the depth crops of a dataset split (`FrameSet.from_dataset`)."""


def _as_frameset(x: Optional[Frames], depth_store: str = "memory", spill_dir: Optional[str] = None
                 ) -> Optional[FrameSet]:
    if x is None or isinstance(x, FrameSet):
        return x
    if hasattr(x, "indices") and hasattr(x, "foreground_crops"):
        return FrameSet.from_dataset(x, depth_store=depth_store, spill_dir=spill_dir)
    raise TypeError(f"expected a FrameSet or DepthDataset, got {type(x).__name__}")


class _Track:
    """State of one frame set during fitting."""

    def __init__(self, frames: FrameSet, objective: Objective, q0: Tensor, valid: Tensor) -> None:
        self.frames = frames
        self.valid = valid
        self.gt = frames.joints if frames.joints is not None else objective.skeleton.joints(frames.q_star,
                                                                                            frames.bones)
        self.star = objective.star_state(frames.q_star, frames.bones)
        self.state = objective.init_state(q0, frames.bones)
        # where the frames started, for back-fitting (recomputed from the frames on resume)
        self.state0 = self.state.clone()


class CascadeFitter:
    """Algorithm 1, one stage per `fit_stage()` call.

    Args:
        cfg: the `CascadeConfig`.
        learner: a `learners.protocol.Learner`: `fit(X (N, F), Y (N, D), seed=int) -> StageRegressor`
            (e.g. `learners.forest.ForestLearner`); `state_update="oob"` needs an `OOBLearner`
            (a `StageLearner` on an angle objective: a `StageOOBLearner`).
        train: `FrameSet` or `DepthDataset` (converted to compact crops).
        val: optional, likewise.
        skeleton: default `Skeleton.default()`.
        depth_store: where the crops of a `DepthDataset` split go (`FrameSet.from_dataset`):
            "memory" or "file". Not part of the config: the model is the same bits either way.
        spill_dir: folder of the temporary crop files of "file" (None: the system's).
    """

    def __init__(self, cfg: CascadeConfig, learner: Learner, train: Frames, val: Optional[Frames] = None,
                 skeleton: Optional[Skeleton] = None, depth_store: str = "memory",
                 spill_dir: Optional[str] = None) -> None:
        cfg.validate()
        self.cfg = cfg
        self.learner = learner
        self.skeleton = skeleton if skeleton is not None else Skeleton.default()
        self.objective = make_objective(cfg.objective, self.skeleton, cfg.precondition, cfg.target, cfg.gn_damping,
                                        cfg.gn_iters, cfg.gn_prior, cfg.feature_frame, cfg.group_joints)
        self.train = _as_frameset(train, depth_store, spill_dir)
        self.val = _as_frameset(val, depth_store, spill_dir)
        if self.train is None or len(self.train) == 0:
            raise ValueError("CascadeFitter needs a non-empty training set")
        self.camera = self.train.camera
        self.groups = cfg.stage_groups()
        t0 = time.perf_counter()
        kw = dict(bandwidth=cfg.init_bandwidth, iters=cfg.init_iters, stride=cfg.init_stride,
                  n_points=cfg.init_points)
        mode, cnt = root_mode(self.train.depth, self.camera, **kw)
        if cfg.learn_root_offset:
            offset = fit_root_offset(mode, cnt, self.train.q_star)
        else:
            offset = torch.tensor([0.0, cfg.init_height_offset, cfg.init_depth_offset])
        a_pose = self.skeleton.a_pose()
        if cfg.init_pose == "mean":
            # the training set's mean joint angles, upright and facing the camera
            a_pose[6:] = self.train.q_star[:, 6:].double().mean(0).float()
        self.model = CascadedPoseRegressor(self.camera, cfg.objective, self.skeleton, init_q=a_pose,
                                           bones=self.skeleton.default_bones(), root_offset=offset,
                                           init={"bandwidth": cfg.init_bandwidth, "iters": cfg.init_iters,
                                                 "stride": cfg.init_stride, "n_points": cfg.init_points},
                                           config=cfg.to_dict())
        droot = torch.tensor(DEFAULT_ROOT)
        q0, valid = pose_from_mode(mode, cnt, a_pose, offset, droot)
        if cfg.init_pose == "perturbed":
            q0, valid = self._perturbed(self.train.q_star, 0), torch.ones_like(valid)
        self._train = _Track(self.train, self.objective, q0, valid)
        self._val = None
        if self.val is not None and len(self.val):
            vm, vc = root_mode(self.val.depth, self.camera, **kw)
            vq0, vvalid = pose_from_mode(vm, vc, a_pose, offset, droot)
            if cfg.init_pose == "perturbed":
                vq0, vvalid = self._perturbed(self.val.q_star, 1), torch.ones_like(vvalid)
            self._val = _Track(self.val, self.objective, vq0, vvalid)
        self.init_seconds = time.perf_counter() - t0

    def _perturbed(self, q_star: Tensor, stream: int) -> Tensor:
        """q* plus seeded Gaussian noise of `init_noise` (root xyz, root rotation, joints)."""
        g = torch.Generator().manual_seed(int(self.cfg.seed) * 1000 + 17 + stream)
        sd = torch.full((q_star.shape[1],), float(self.cfg.init_noise[2]), dtype=torch.float64)
        sd[0:3], sd[3:6] = float(self.cfg.init_noise[0]), float(self.cfg.init_noise[1])
        noise = torch.randn(q_star.shape, generator=g, dtype=torch.float64) * sd
        return (q_star.double() + noise).float()

    # ------------------------------------------------------------------ status
    @property
    def n_stages(self) -> int:
        return len(self.groups)

    @property
    def stage_index(self) -> int:
        """Index of the next stage to fit (= stages fitted so far)."""
        return len(self.model.stages)

    @property
    def done(self) -> bool:
        return self.stage_index >= self.n_stages

    def joints(self, split: str = "train") -> Tensor:
        """Current joint estimates (N, J, 3) of the train or val frames."""
        tr = self._train if split == "train" else self._val
        if tr is None:
            raise ValueError(f"no {split} frames")
        return self.objective.joints(tr.state, tr.frames.bones)

    def _errors(self, tr: _Track) -> Dict[str, Any]:
        J = self.objective.joints(tr.state, tr.frames.bones)
        err = (J.double() - tr.gt.double()).norm(dim=-1)
        return {"mean_joint_error_cm": exact_mean(err) * 100.0,
                "group_error_cm": group_errors_cm(J, tr.gt, self.skeleton)}

    def _loss(self, tr: _Track) -> float:
        return exact_mean(self.objective.loss(tr.state, tr.gt, tr.frames.bones))

    def _target_weight(self, tr: _Track, dims: Tensor, n: int = 4096) -> Optional[Tensor]:
        """(D,) float32 column weights of `target_weight="joint_metric"`, or None."""
        if self.cfg.target_weight == "none" or not self.objective.state_is_q:
            return None
        N = tr.state.shape[0]
        rows = torch.unique(torch.linspace(0, N - 1, min(N, n)).round().long())
        scale = self.objective.jacobi_scale(tr.state[rows], tr.frames.bones[rows], dims)
        return scale.sqrt().clamp_min(1e-6).float()

    def _joint_space_leaves(self, reg: nn.Module, X: Tensor, tr: _Track, dims: Tensor, rows: Optional[Tensor],
                            inbag: Tensor) -> Optional[Tensor]:
        """leaf_fit="joint": refit `reg`'s leaves in joint space (`model.leaves`) in place.

        Returns:
            (N', D) out-of-bag predictions of the fitted rows (`rows`, or all) for
            state_update="oob", else None.
        """
        cfg, obj = self.cfg, self.objective
        Xf = X if rows is None else X[rows]
        with torch.no_grad():
            leaf = reg.leaf_ids(Xf).view(Xf.shape[0], -1)
        sel = slice(None) if rows is None else rows
        state, star = tr.state[sel], tr.star[sel]
        bones = tr.frames.bones if tr.frames.bones.dim() == 1 else tr.frames.bones[sel]
        gt = obj.stage_joints(state, star, bones, dims, tr.gt[sel])
        values = joint_space_leaves(obj, state, gt, bones, dims, leaf, inbag, reg.leaf_value, cfg.leaf_iters,
                                    cfg.gn_damping)
        reg.set_leaf_values_(values)
        if cfg.state_update != "oob":
            return None
        return partition_predictions(reg.leaf_value, leaf, inbag)
    def _stage_context(self, tr: _Track, dims: Tensor, rows: Optional[Tensor], weight: Optional[Tensor]
                       ) -> StageContext:
        """What a `StageLearner` fits against: the learner's rows (all, or the subsample `rows`)."""
        q, star, bones = tr.state, tr.star, tr.frames.bones
        gt = tr.gt
        if rows is not None:
            q, star, bones, gt = q[rows], star[rows], bones[rows], gt[rows]
        aim = self.objective.stage_joints(q, star, bones, dims, gt)
        scale = torch.ones(dims.numel()) if weight is None else 1.0 / weight
        return StageContext(q=q.contiguous(), dofs=dims, bones=bones.contiguous(), target_joints=aim.contiguous(),
                            output_scale=scale.float(), kinematics=self.skeleton)

    # -------------------------------------------------------------------- fit
    def fit_stage(self) -> Dict[str, Any]:
        """Fit the next stage and move the states; returns its logs.

        Returns:
            dict: `stage`, `group`, `beta`, `loss_before`, `loss_after` (mean Eq. 2
            loss per training frame, m^2), `train` / `val` errors (`mean_joint_error_cm`,
            `group_error_cm`), `line_search_evals`, `seconds` per phase.
        """
        if self.done:
            raise RuntimeError(f"all {self.n_stages} stages are fitted")
        cfg, obj, h = self.cfg, self.objective, self.stage_index
        group = self.groups[h]
        tr = self._train
        times: Dict[str, float] = {}
        t = time.perf_counter()
        dims = torch.tensor(obj.dims(group), dtype=torch.long)
        Y = obj.target(tr.state, tr.star, tr.frames.bones, dims, tr.gt).float()
        times["targets"] = time.perf_counter() - t
        t = time.perf_counter()
        gen = torch.Generator().manual_seed(derived_seed(cfg.seed, h, "features"))
        spec = sample_features(self.skeleton, group, cfg.n_features, cfg.stage_probe_radius(h), cfg.unary_fraction,
                               gen)
        X = stage_features(obj, spec, tr.state, tr.frames.bones, tr.frames.depth, self.camera,
                           mode=cfg.feature_mode, clip=cfg.feature_clip)
        times["features"] = time.perf_counter() - t
        t = time.perf_counter()
        N = X.shape[0]
        rows: Optional[Tensor] = None
        if cfg.max_train_samples is not None and cfg.max_train_samples < N:
            sg = torch.Generator().manual_seed(derived_seed(cfg.seed, h, "subsample"))
            rows = torch.randperm(N, generator=sg)[: cfg.max_train_samples].sort().values
        Xf, Yf = (X, Y) if rows is None else (X[rows], Y[rows])
        weight = self._target_weight(tr, dims)
        if weight is not None:
            Yf = Yf * weight
        seed = derived_seed(cfg.seed, h, "learner")
        oob: Optional[Tensor] = None
        inbag: Optional[Tensor] = None
        if cfg.leaf_fit == "joint":
            if not obj.state_is_q or not supports_partition(self.learner):
                raise ValueError(f"CascadeConfig.leaf_fit='joint' needs an angle objective and a forest learner "
                                 f"(fit_partition); got objective {obj.name!r} and {type(self.learner).__name__}: "
                                 f"set model.cascade.leaf_fit=target")
            reg, inbag = self.learner.fit_partition(Xf, Yf, seed=seed)
        elif cfg.state_update == "oob" and supports_stage_context(self.learner) and obj.state_is_q:
            if not supports_stage_oob(self.learner):
                raise ValueError(f"CascadeConfig.state_update='oob' with a stage-context learner needs fit_stage_oob; "
                                 f"{type(self.learner).__name__} has none: set state_update='in_sample' "
                                 f"(model.cascade.state_update=in_sample)")
            reg, oob = self.learner.fit_stage_oob(Xf, Yf, seed=seed,
                                                  context=self._stage_context(tr, dims, rows, weight))
        elif cfg.state_update == "oob":
            if not supports_oob(self.learner):
                raise ValueError(f"CascadeConfig.state_update='oob' needs a learner with fit_oob (a bootstrap "
                                 f"forest); {type(self.learner).__name__} has none: set state_update='in_sample' "
                                 f"(model.cascade.state_update=in_sample)")
            reg, oob = self.learner.fit_oob(Xf, Yf, seed=seed)
        elif supports_stage_context(self.learner) and obj.state_is_q:
            reg = self.learner.fit_stage(Xf, Yf, seed=seed, context=self._stage_context(tr, dims, rows, weight))
        else:
            reg = _fit_learner(self.learner, Xf, Yf, seed)
        del Xf, Yf
        if weight is not None:
            if not hasattr(reg, "scale_outputs_"):
                raise ValueError(f"CascadeConfig.target_weight='joint_metric' needs a regressor with "
                                 f"scale_outputs_; {type(reg).__name__} has none")
            reg.scale_outputs_(1.0 / weight)
            if oob is not None:
                oob = oob / weight
        if inbag is not None:
            oob = self._joint_space_leaves(reg, X, tr, dims, rows, inbag)
        reg = _as_restored(reg).eval()
        times["fit"] = time.perf_counter() - t
        t = time.perf_counter()
        if oob is not None and rows is None:
            G = oob
        else:
            with torch.no_grad():
                G = reg(X).float()
            if oob is not None:
                G[rows] = oob  # the other frames are unseen by every tree already
        del X
        times["predict"] = time.perf_counter() - t
        t = time.perf_counter()
        loss_before = self._loss(tr)
        ls_gt = tr.gt
        if cfg.line_search_loss == "stage" and obj.state_is_q:
            local = tr.state.clone()
            local[:, dims] = tr.star[:, dims]
            ls_gt = self.skeleton.joints(local, tr.frames.bones)
        f = step_loss(obj, tr.state, dims, G, ls_gt, tr.frames.bones)
        # start where the previous stage of the same group ended: usually a few
        # evaluations from the new optimum
        prev = [float(s.beta) for s in self.model.stages if s.group == group and float(s.beta) > 0]
        beta0 = prev[-1] if prev else cfg.line_search_beta0
        beta, total, n_eval = line_search(f, beta0=beta0, rel_tol=cfg.line_search_rel_tol)
        tr.state = obj.apply(tr.state, dims, beta * G)
        del G
        times["line_search"] = time.perf_counter() - t
        stage = Stage(group, dims, spec, reg, beta, cfg.feature_mode, cfg.feature_clip)
        self.model.stages.append(stage)
        logs: Dict[str, Any] = {"stage": h, "group": group, "beta": beta, "loss_before": loss_before,
                                "loss_after": self._loss(tr), "line_search_evals": n_eval,
                                "n_features": len(spec), "n_outputs": int(dims.numel()),
                                "train": self._errors(tr)}
        # a learner that reports on its own fit (soft trees: loss, hardening gap) adds scalars
        fit_report = getattr(self.learner, "last_fit", None) or {}
        for k, v in fit_report.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                logs[f"learner_{k}"] = float(v)
        if isinstance(fit_report.get("loss_curve_steps"), list) and isinstance(fit_report.get("loss_curve"), list):
            # the fit's own loss at its steps, for the trainer's per-step curve (`training.trainer`)
            logs["learner_curve"] = {"step": [int(i) for i in fit_report["loss_curve_steps"]],
                                     "loss": [float(v) for v in fit_report["loss_curve"]]}
        if self._val is not None:
            t = time.perf_counter()
            v = self._val
            Xv = stage_features(obj, spec, v.state, v.frames.bones, v.frames.depth, self.camera,
                                mode=cfg.feature_mode, clip=cfg.feature_clip)
            with torch.no_grad():
                Gv = reg(Xv).float()
            v.state = obj.apply(v.state, dims, beta * Gv)
            logs["val"] = self._errors(v)
            times["val"] = time.perf_counter() - t
        logs["seconds"] = times
        return logs

    # ---------------------------------------------------------------- back-fitting
    def backfit(self, cfg: "BackfitConfig", on_epoch: Optional[Any] = None) -> Dict[str, Any]:
        """Fine-tune every stage's leaf values on the final joint loss (`model.backfit`), in place.

        The training frames are routed through the stages from their initial poses; every
        epoch is judged by the validation frames run through the stages again (features
        recomputed), and the best epoch is kept (the fitted cascade included). The fitter's
        states stay those of the stage-wise fit.

        Args:
            cfg: a `model.backfit.BackfitConfig`.
            on_epoch: called with each epoch's logs (`model.backfit.backfit`).

        Returns:
            the summary of `model.backfit.backfit`, plus `routing_seconds`.

        Raises:
            RuntimeError: stages are left to fit. ValueError: a stage is no forest.
        """
        from .backfit import backfit, check_stages, replay, route

        if not self.done:
            raise RuntimeError(f"back-fitting needs the whole cascade: {self.stage_index} of {self.n_stages} "
                               f"stages are fitted")
        stages = list(self.model.stages)
        check_stages(stages)
        obj, tr, v = self.objective, self._train, self._val
        t = time.perf_counter()
        from ..learners.soft import single_thread

        with single_thread():  # the same features as at any thread count
            routing = route(obj, stages, tr.state0, tr.frames, self.camera, tr.gt)
            val = None if v is None else route(obj, stages, v.state0, v.frames, self.camera, v.gt)
        routing_seconds = time.perf_counter() - t
        validate = None
        if v is not None:
            def validate() -> float:
                with single_thread():
                    state, _ = replay(obj, stages, v.state0, v.frames, self.camera)
                J = obj.joints(state, v.frames.bones)
                return exact_mean((J.double() - v.gt.double()).norm(dim=-1)) * 100.0
        def reroute() -> Tuple[Any, Any]:
            with single_thread():
                return (route(obj, stages, tr.state0, tr.frames, self.camera, tr.gt),
                        None if v is None else route(obj, stages, v.state0, v.frames, self.camera, v.gt))

        seed = derived_seed(self.cfg.seed, self.n_stages, "backfit")
        out = backfit(obj, stages, routing, cfg, seed, validate=validate, val=val, reroute=reroute,
                      on_epoch=on_epoch)
        out["routing_seconds"] = routing_seconds
        return out

    # ------------------------------------------------------------------ resume
    def state_dict(self, copy: bool = True) -> Dict[str, Any]:
        """Everything needed to resume exactly: plain tensors, str, numbers (weights_only-safe).

        Args:
            copy: snapshot copies of the model's tensors (`CascadedPoseRegressor.tensors`);
                False: the tensors themselves, for a caller that writes the state at once
                and drops it (the trainer's checkpoints), so a paper-size cascade's forests
                are not held twice.
        """
        sd: Dict[str, Any] = {"format": FORMAT + ".fitter", "version": FORMAT_VERSION,
                              "config": self.cfg.to_dict(), "stage_index": self.stage_index,
                              "model_header": json.dumps(self.model.header()),
                              "model_tensors": self.model.tensors(copy=copy),
                              "train_state": self._train.state.clone()}
        if self._val is not None:
            sd["val_state"] = self._val.state.clone()
        return sd

    def load_state_dict(self, sd: Dict[str, Any]) -> None:
        """Restore stages and states saved by `state_dict` (same config and data)."""
        if sd.get("format") != FORMAT + ".fitter":
            raise CheckpointError(f"not a CascadeFitter state: format {sd.get('format')!r}")
        saved = migrate_objective(sd["config"])  # a state from before gauss_newton had its name
        if saved != self.cfg.to_dict():
            diff = sorted(k for k in self.cfg.to_dict() if saved.get(k) != getattr(self.cfg, k))
            raise CheckpointError(f"fitter state was made with another config; keys differ: {diff}")
        if sd["train_state"].shape != self._train.state.shape:
            raise CheckpointError(f"fitter state holds {tuple(sd['train_state'].shape)} train states, this "
                                  f"training set {tuple(self._train.state.shape)}")
        model = CascadedPoseRegressor.from_parts(json.loads(sd["model_header"]), sd["model_tensors"],
                                                 self.skeleton)
        if int(sd["stage_index"]) != len(model.stages):
            raise CheckpointError("fitter state is inconsistent: stage_index does not match its stages")
        self.model = model
        self._train.state = sd["train_state"].clone()
        if self._val is not None:
            if "val_state" not in sd:
                raise CheckpointError("fitter state has no validation state but this fitter has val frames")
            self._val.state = sd["val_state"].clone()


def fit_cascade(train: Any, val: Any, cfg: CascadeConfig, learner: Any, progress: bool = True,
                log: Optional[Any] = None) -> CascadedPoseRegressor:
    """Train every stage (Algorithm 1) with a progress bar; `log(logs)` is called per stage."""
    from tqdm.auto import tqdm

    fitter = CascadeFitter(cfg, learner, train, val)
    bar = tqdm(total=fitter.n_stages, desc="cascade", disable=not progress)
    while not fitter.done:
        logs = fitter.fit_stage()
        if log is not None:
            log(logs)
        post = {"group": logs["group"], "train_cm": f"{logs['train']['mean_joint_error_cm']:.2f}"}
        if "val" in logs:
            post["val_cm"] = f"{logs['val']['mean_joint_error_cm']:.2f}"
        bar.set_postfix(post)
        bar.update(1)
    bar.close()
    return fitter.model
