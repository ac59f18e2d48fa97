"""The same bits from a model in memory, from its checkpoint, from its file and after a resume.

For every learner kind and objective: a cascade trained by the `Trainer` predicts
bit for bit the same poses and metrics as the model rebuilt from
`checkpoints/last.ckpt`, from `model.safetensors`, and as a run stopped after one
stage and resumed. Regressors handed over with non-contiguous tensors on purpose
(the column-major weight `torch.linalg.solve` returns is the case met in practice),
non-contiguous input frames and another thread count change nothing either.
"""

from typing import Dict

import pytest
import torch
from torch import Tensor, nn

from cascade_torch.evaluation.scoring import evaluate_model
from cascade_torch.learners.forest import ForestLearner
from cascade_torch.model.cascade import CascadeConfig
from cascade_torch.learners.linear import LinearLearner
from cascade_torch.learners.soft import SoftTreeLearner
from cascade_torch.training.datamodule import DepthDataModule
from cascade_torch.training.loading import load_model
from cascade_torch.training.module import CascadeModule
from cascade_torch.training.trainer import Trainer

CAMERA = {"_target_": "cascade_torch.camera.pinhole.Camera", "width": 64, "height": 53, "fx": 45.6875, "fy": 45.6875,
          "cx": 31.5, "cy": 26.0, "near": 0.5, "far": 4.5}
BODY = {"_target_": "cascade_torch.skeleton.body.BodySampler", "seed": 0}
DATA = {"name": "procedural", "source": {"kind": "procedural", "n_clips": 6, "frames_per_clip": 40, "seed": None},
        "max_frames": 90, "min_joint_motion": 0.02, "views_per_pose": 1, "batch_size": 64,
        "split": {"train": 0.6, "val": 0.2, "test": 0.2}, "path": None, "protocol": "random_frame"}

LEARNERS = ("linear", "random_forest", "extra_trees_oob", "soft_trees")
OBJECTIVES = ("gauss_newton", "pose_gradient", "euler", "joint_position")


def _non_contiguous(t: Tensor) -> Tensor:
    """The same values in a layout no checkpoint writes: transposed strides, or every other element."""
    if t.dim() >= 2:
        return t.transpose(0, 1).contiguous().transpose(0, 1)
    if t.dim() == 1 and t.numel() > 1:
        out = torch.empty(2 * t.numel(), dtype=t.dtype)[::2]
        out.copy_(t)
        return out
    return t


class _ScrambledLayout:
    """Wraps a learner so that every regressor it returns holds non-contiguous buffers."""

    def __init__(self, learner) -> None:
        self.learner = learner
        if hasattr(learner, "fit_oob"):
            self.fit_oob = self._fit_oob
        if hasattr(learner, "fit_stage"):
            self.fit_stage = self._fit_stage

    @staticmethod
    def _scramble(reg: nn.Module) -> nn.Module:
        for name, t in list(reg._buffers.items()):
            reg._buffers[name] = _non_contiguous(t)
        return reg

    def fit(self, X: Tensor, Y: Tensor, seed: int = 0) -> nn.Module:
        return self._scramble(self.learner.fit(X, Y, seed=seed))

    def _fit_stage(self, X: Tensor, Y: Tensor, seed: int, context) -> nn.Module:
        return self._scramble(self.learner.fit_stage(X, Y, seed=seed, context=context))

    def _fit_oob(self, X: Tensor, Y: Tensor, seed: int = 0):
        reg, oob = self.learner.fit_oob(X, Y, seed=seed)
        return self._scramble(reg), oob


def _learner(kind: str):
    if kind == "linear":
        return LinearLearner(), "in_sample"
    if kind == "random_forest":
        return ForestLearner(kind="random", n_trees=4, max_depth=6, n_jobs=1), "in_sample"
    if kind == "soft_trees":
        return SoftTreeLearner(n_trees=3, depth=4, steps=12, hard_steps=4, relinearize_every=6, batch_size=32,
                               n_jobs=1), "in_sample"
    return ForestLearner(kind="extra", n_trees=4, max_depth=6, bootstrap=True, n_jobs=1), "oob"


def _module(kind: str, objective: str) -> CascadeModule:
    learner, update = _learner(kind)
    cfg = CascadeConfig(root_stages=1, torso_stages=1, limb_stages=1, n_features=24, seed=1, init_points=256,
                        objective=objective, state_update=update)
    return CascadeModule(cfg, _ScrambledLayout(learner), eval_batch_size=16)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def dm(tmp_path_factory):
    d = DepthDataModule(DATA, CAMERA, BODY, seed=3, cache_dir=tmp_path_factory.mktemp("datasets"))
    d.prepare_data()
    d.setup("fit")
    d.setup("test")
    return d


def _predict(model: nn.Module, depth: Tensor) -> Dict[str, Tensor]:
    with torch.no_grad():
        q, J = model(depth)
    return {"q": q, "joints": J}


def _figures(metrics: Dict) -> Dict:
    """The metrics without the timings."""
    return {k: v for k, v in metrics.items() if k not in ("ms_per_frame", "seconds")}


def _assert_same_bits(a: Dict[str, Tensor], b: Dict[str, Tensor], what: str) -> None:
    for k in a:
        assert torch.equal(a[k], b[k]), f"{what}: {k} differs by up to {(a[k] - b[k]).abs().max().item():.3g}"


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.parametrize("kind", LEARNERS)
def test_memory_checkpoint_file_and_resume_predict_the_same_bits(dm, tmp_path, kind, objective):
    m = _module(kind, objective)
    Trainer(default_root_dir=tmp_path / "a", enable_progress_bar=False).fit(m, dm)
    # the fitted model holds only row-major tensors, whatever layout the learner handed over
    bad = [n for n, t in m.model.named_buffers() if not t.is_contiguous()]
    assert not bad, f"non-contiguous model tensors: {bad}"

    r = _module(kind, objective)
    Trainer(default_root_dir=tmp_path / "b", max_stages=1, enable_progress_bar=False).fit(r, dm)
    assert not r.done
    r = _module(kind, objective)
    Trainer(default_root_dir=tmp_path / "b", enable_progress_bar=False).fit(
        r, dm, ckpt_path=tmp_path / "b" / "checkpoints" / "last.ckpt")
    assert r.done

    models = {"memory": m.model, "checkpoint": load_model(tmp_path / "a" / "checkpoints" / "last.ckpt"),
              "file": load_model(tmp_path / "a" / "model.safetensors"), "resumed": r.model,
              "resumed file": load_model(tmp_path / "b" / "model.safetensors")}
    test = dm.dataset("test")
    depth = test.batch(list(range(len(test))))["depth"]
    ref = _predict(m.model, depth)
    ref_metrics = _figures(evaluate_model(m.model, test, batch_size=16))
    for name, model in models.items():
        _assert_same_bits(ref, _predict(model, depth), name)
        assert _figures(evaluate_model(model, test, batch_size=16)) == ref_metrics, name
    # a view of the frames (non-contiguous) predicts what their copy does
    view = depth.transpose(1, 2).contiguous().transpose(1, 2)
    assert not view.is_contiguous()
    _assert_same_bits(ref, _predict(models["file"], view), "non-contiguous input")


def test_the_thread_count_does_not_change_predictions_or_metrics(dm, tmp_path):
    """A batch large enough for torch's parallel kernels (over 32 K elements per op)."""
    m = _module("random_forest", "gauss_newton")
    Trainer(default_root_dir=tmp_path, enable_progress_bar=False).fit(m, dm)
    test = dm.dataset("test")
    depth = test.batch(list(range(len(test))))["depth"].repeat(40, 1, 1)
    one = _predict(m.model, depth)
    metrics_one = evaluate_model(m.model, test, batch_size=16)
    torch.set_num_threads(2)
    try:
        two = _predict(m.model, depth)
        metrics_two = evaluate_model(m.model, test, batch_size=16)
    finally:
        torch.set_num_threads(1)
    _assert_same_bits(one, two, "two threads")
    for k in ("mean_joint_error_cm", "per_joint_rmse_cm", "frac_under_4cm", "bone_length_error_cm"):
        assert metrics_one[k] == metrics_two[k], k


def test_exact_mean_is_independent_of_order_and_threads():
    from cascade_torch.evaluation.metrics import exact_mean

    x = torch.randn(300_000, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 1e3
    perm = torch.randperm(x.numel(), generator=torch.Generator().manual_seed(1))
    assert exact_mean(x) == exact_mean(x[perm]) == exact_mean(x.view(600, 500).t())
    assert exact_mean(torch.zeros(0)) != exact_mean(torch.zeros(0))  # NaN for nothing


def test_train_gives_the_caller_its_thread_count_back(tmp_path):
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from cascade_torch.training.train import train

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("train", overrides=[f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}/run",
                                          "+exp=smoke", "trainer.enable_progress_bar=false", "threads=1",
                                          "model.cascade.torso_stages=0", "model.cascade.limb_stages=0"])
    torch.set_num_threads(2)
    try:
        assert train(cfg)["status"] == "finished"
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)
