"""Tests of the stage-wise Trainer and its callbacks, on a tiny fake boosting module.

The fake module does real (tiny) work: every stage fits a gradient step on
random features drawn from a generator seeded by (seed, stage), like the cascade
does, so resuming from a checkpoint must reproduce the uninterrupted run's bytes.
"""

import json
from pathlib import Path
from typing import Any, Dict, List

import pytest
import torch

from cascade_torch.io.atomic import atomic_write_bytes
from cascade_torch.io.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint
from cascade_torch.training.callbacks import Backfit, Callback, EarlyStopping, ModelCheckpoint, ProgressBar
from cascade_torch.training.loggers import LEARNER_CURVE_TAG, TensorBoardLogger, flatten_logs, learner_curve_points
from cascade_torch.training.trainer import Trainer


class FakeData:
    def __init__(self, n: int = 64) -> None:
        g = torch.Generator().manual_seed(123)
        self.x = torch.randn(n, 5, generator=g)
        self.y = torch.randn(n, 3, generator=g)
        self.prepared = 0

    def prepare_data(self) -> None:
        self.prepared += 1

    def setup(self, stage: str) -> None:
        pass

    def dataset(self, split: str):
        return (self.x, self.y)


class FakeModule:
    """Boosting of a linear map, one stage per (group, index), groups "a" then "b"."""

    def __init__(self, plan: List[str], seed: int = 0, plateau_after: int = 10**9) -> None:
        self.plan = list(plan)
        self.seed = seed
        self.plateau_after = plateau_after
        self.steps: List[torch.Tensor] = []
        self.skipped: List[int] = []
        self.pred = None
        self.x = self.y = None

    def setup(self, datamodule, stage: str) -> None:
        self.x, self.y = datamodule.dataset("train")
        self.pred = torch.zeros_like(self.y)

    @property
    def n_stages(self) -> int:
        return len(self.plan)

    @property
    def stages_done(self) -> int:
        return len(self.steps) + len(self.skipped)

    @property
    def done(self) -> bool:
        return self.stages_done >= self.n_stages

    def next_stage_info(self) -> Dict[str, Any]:
        return {"stage": self.stages_done, "group": self.plan[self.stages_done]}

    def training_stage(self) -> Dict[str, Any]:
        i = self.stages_done
        g = torch.Generator().manual_seed(self.seed * 1000 + i)
        feats = torch.tanh(self.x @ torch.randn(5, 4, generator=g))
        resid = self.y - self.pred
        # A gradient step, not lstsq: MKL's float32 least squares depends on memory alignment.
        w = feats.T @ resid / len(feats)
        before = resid.pow(2).mean().item()
        step = feats @ w
        if i >= self.plateau_after:
            step = step * 0.0
        self.pred = self.pred + step
        self.steps.append(w)
        after = (self.y - self.pred).pow(2).mean().item()
        return {"stage": i, "group": self.plan[i], "beta": 1.0, "loss_before": before, "loss_after": after,
                "train_error_cm": after * 100, "val_error_cm": after * 100, "val_group_error_cm": after * 100,
                "train_error_cm_by_group": {"a": after, "b": after * 2}}

    def skip_group(self, group: str) -> int:
        n = 0
        while not self.done and self.plan[self.stages_done] == group:
            self.skipped.append(self.stages_done)
            n += 1
        return n

    def evaluate(self, dataset) -> Dict[str, Any]:
        return {"mean_joint_error_cm": float((self.y - self.pred).abs().mean()) * 100, "n_frames": len(self.y)}

    def state_dict(self) -> Dict[str, Any]:
        return {"steps": list(self.steps), "pred": self.pred.clone(), "skipped": list(self.skipped)}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.steps = [t.clone() for t in state["steps"]]
        self.pred = state["pred"].clone()
        self.skipped = list(state["skipped"])

    def save_model(self, path) -> None:
        buf = b"".join(t.numpy().tobytes() for t in self.steps)
        atomic_write_bytes(path, buf)

    def skeleton_signature(self) -> Dict[str, Any]:
        return {"dof": 38}

    def hparams(self) -> Dict[str, Any]:
        return {"seed": self.seed}

    def overlay_images(self, dataset, n: int):
        return None


class Recorder(Callback):
    def __init__(self) -> None:
        self.calls: List[str] = []
        self.count = 0

    def on_fit_start(self, trainer, module):
        self.calls.append("fit_start")

    def on_stage_start(self, trainer, module, info):
        self.calls.append(f"start{info['stage']}")

    def on_stage_end(self, trainer, module, logs):
        self.calls.append(f"end{logs['stage']}")
        self.count += 1

    def on_validation_end(self, trainer, module, metrics):
        self.calls.append("val")

    def on_fit_end(self, trainer, module):
        self.calls.append("fit_end")

    def on_exception(self, trainer, module, exception):
        self.calls.append(f"exc:{type(exception).__name__}")

    def state_dict(self):
        return {"count": self.count}

    def load_state_dict(self, state):
        self.count = state["count"]


PLAN = ["a", "a", "a", "b", "b"]


def _fit(root: Path, max_stages=None, ckpt_path=None, module=None, callbacks=None, logger=None) -> Trainer:
    module = module or FakeModule(PLAN)
    tr = Trainer(callbacks=callbacks or [], logger=logger, default_root_dir=root, max_stages=max_stages,
                 enable_progress_bar=False)
    tr.fit(module, FakeData(), ckpt_path=ckpt_path)
    return tr


def test_fit_runs_all_stages_in_order_and_writes_checkpoint_and_model(tmp_path):
    rec = Recorder()
    tr = _fit(tmp_path, callbacks=[rec])
    assert rec.calls[0] == "fit_start" and rec.calls[-1] == "fit_end"
    assert [c for c in rec.calls if c.startswith("end")] == [f"end{i}" for i in range(5)]
    assert rec.calls.count("val") == 5
    assert tr.state == "finished" and tr.global_step == 5
    ck = load_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    assert ck["format"] == CHECKPOINT_FORMAT and ck["stages_done"] == 5
    assert ck["callbacks"]["Recorder"] == {"count": 5}
    assert len(ck["trainer"]["history"]) == 5
    assert (tmp_path / "model.safetensors").stat().st_size == 5 * 4 * 3 * 4
    # Nothing but the checkpoint and the model: no temporary files left behind.
    names = sorted(p.name for p in tmp_path.rglob("*") if p.is_file())
    assert names == ["last.ckpt", "model.safetensors"]


def test_resume_from_checkpoint_gives_identical_model_and_restores_callbacks(tmp_path):
    _fit(tmp_path / "full")
    full = (tmp_path / "full" / "model.safetensors").read_bytes()

    rec = Recorder()
    tr = _fit(tmp_path / "part", max_stages=2, callbacks=[rec])
    assert tr.state == "stopped" and not (tmp_path / "part" / "model.safetensors").exists()
    rec2 = Recorder()
    tr2 = _fit(tmp_path / "part", ckpt_path=tmp_path / "part" / "checkpoints" / "last.ckpt", callbacks=[rec2])
    assert rec2.count == 5  # 2 restored + 3 new
    assert [c for c in rec2.calls if c.startswith("start")] == ["start2", "start3", "start4"]
    assert len(tr2.history) == 5
    assert (tmp_path / "part" / "model.safetensors").read_bytes() == full


def test_resume_of_a_finished_run_only_writes_the_final_model(tmp_path):
    _fit(tmp_path)
    (tmp_path / "model.safetensors").unlink()
    rec = Recorder()
    _fit(tmp_path, ckpt_path=tmp_path / "checkpoints" / "last.ckpt", callbacks=[rec])
    assert rec.calls == ["fit_start", "fit_end"]
    assert (tmp_path / "model.safetensors").exists()


def test_checkpoint_of_another_skeleton_is_refused(tmp_path):
    _fit(tmp_path, max_stages=1)

    class Other(FakeModule):
        def skeleton_signature(self):
            return {"dof": 37}

    with pytest.raises(CheckpointError, match="another skeleton"):
        _fit(tmp_path, ckpt_path=tmp_path / "checkpoints" / "last.ckpt", module=Other(PLAN))


def test_load_checkpoint_rejects_missing_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.ckpt")
    torch.save({"hello": 1}, tmp_path / "x.ckpt")
    with pytest.raises(CheckpointError, match="not a trainer checkpoint"):
        load_checkpoint(tmp_path / "x.ckpt")
    (tmp_path / "y.ckpt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(tmp_path / "y.ckpt")


def test_exception_reaches_callbacks_and_propagates(tmp_path):
    class Boom(FakeModule):
        def training_stage(self):
            if self.stages_done == 1:
                raise RuntimeError("boom")
            return super().training_stage()

    rec = Recorder()
    with pytest.raises(RuntimeError, match="boom"):
        _fit(tmp_path, module=Boom(PLAN), callbacks=[rec])
    assert rec.calls[-1] == "exc:RuntimeError"
    # The first stage's checkpoint survives the failure.
    assert load_checkpoint(tmp_path / "checkpoints" / "last.ckpt")["stages_done"] == 1


def test_early_stopping_skips_rest_of_group_and_resumes_its_counters(tmp_path):
    es = EarlyStopping(patience=1)
    module = FakeModule(PLAN, plateau_after=1)  # stage 1 of group "a" no longer improves
    tr = _fit(tmp_path, module=module, callbacks=[es])
    assert module.skipped == [2]
    assert es.stopped == ["a"] and tr.state == "finished"
    ck = load_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    es2 = EarlyStopping(patience=1)
    es2.load_state_dict(ck["callbacks"]["EarlyStopping"])
    assert es2.stopped == ["a"] and es2.best.keys() == es.best.keys()


def test_early_stopping_decision_is_in_the_checkpoint_so_resume_matches(tmp_path):
    # Checkpoint listed first: the trainer still runs it after early stopping.
    _fit(tmp_path / "full", module=FakeModule(PLAN, plateau_after=1),
         callbacks=[ModelCheckpoint(), EarlyStopping(patience=1)])
    tr = _fit(tmp_path / "part", max_stages=2, module=FakeModule(PLAN, plateau_after=1),
              callbacks=[ModelCheckpoint(), EarlyStopping(patience=1)])
    assert isinstance(tr.callbacks[-1], ModelCheckpoint)
    ck = load_checkpoint(tmp_path / "part" / "checkpoints" / "last.ckpt")
    assert ck["callbacks"]["EarlyStopping"]["stopped"] == ["a"] and ck["module"]["skipped"] == [2]
    resumed = FakeModule(PLAN, plateau_after=1)
    _fit(tmp_path / "part", ckpt_path=tmp_path / "part" / "checkpoints" / "last.ckpt", module=resumed,
         callbacks=[ModelCheckpoint(), EarlyStopping(patience=1)])
    assert resumed.skipped == [2]
    assert (tmp_path / "part" / "model.safetensors").read_bytes() == (tmp_path / "full" / "model.safetensors").read_bytes()


def test_early_stopping_rejects_bad_arguments():
    with pytest.raises(ValueError, match="patience"):
        EarlyStopping(patience=0)
    with pytest.raises(ValueError, match="min_delta"):
        EarlyStopping(min_delta=-1.0)
    with pytest.raises(ValueError, match="every_n_stages"):
        ModelCheckpoint(every_n_stages=0)
    with pytest.raises(ValueError, match="max_stages"):
        Trainer(max_stages=-1)


def test_tensorboard_logger_writes_scalars_text_images_and_hparams(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logger = TensorBoardLogger(tmp_path)
    tr = Trainer(logger=logger, default_root_dir=tmp_path, enable_progress_bar=False)
    tr.config_text = "seed: 0\nmodel:\n  depth: 3"
    module = FakeModule(PLAN)
    tr.fit(module, FakeData())
    logger.log_image("val/poses", torch.zeros(8, 8, 3, dtype=torch.uint8).numpy(), step=5)
    logger.log_hyperparams({"seed": 0, "depth": None, "stages": [1, 2]}, {"test_error_cm": 1.5})
    logger.finalize()
    acc = EventAccumulator(str(tmp_path / "tensorboard"), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    tags = acc.Tags()
    assert {"train/error_cm", "val/error_cm", "stage/beta", "stage/loss_after",
            "train/error_cm_by_group/b"} <= set(tags["scalars"])
    steps = [e.step for e in acc.Scalars("train/error_cm")]
    assert steps == [1, 2, 3, 4, 5]
    assert "val/poses" in tags["images"]
    assert any(t.startswith("config") for t in tags["tensors"])
    assert "hparams/test_error_cm" in tags["scalars"]
    plugins = acc.PluginTagToContent("hparams")
    assert "_hparams_/experiment" in plugins and "_hparams_/session_start_info" in plugins


class CurveModule(FakeModule):
    """A fake module whose learner reports its fit's loss at steps 0, 4 and 8 (like the soft trees)."""

    def training_stage(self) -> Dict[str, Any]:
        logs = super().training_stage()
        i = logs["stage"]
        logs["learner_curve"] = {"step": [0, 4, 8], "loss": [1.0 / (i + 1), 0.5 / (i + 1), 0.25 / (i + 1)]}
        return logs


def _curve(root: Path) -> List[Any]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(root / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    return [(e.step, round(e.value, 6)) for e in acc.Scalars(LEARNER_CURVE_TAG)]


def test_learner_curves_go_to_tensorboard_once_through_a_resume(tmp_path):
    # stage s's fit step j at s * 10 + j: the x axis reads stage then step
    logger = TensorBoardLogger(tmp_path / "full")
    _fit(tmp_path / "full", module=CurveModule(PLAN), logger=logger)
    logger.finalize()
    full = _curve(tmp_path / "full")
    assert [st for st, _ in full] == [10 * s + j for s in range(1, 6) for j in (0, 4, 8)]
    assert full[:3] == [(10, 1.0), (14, 0.5), (18, 0.25)]
    assert learner_curve_points({"step": [0, 25, 80], "loss": [3, 2, 1]}, 7) == [(700, 3.0), (725, 2.0), (780, 1.0)]

    # a process checkpoints 2 stages, logs its third stage's curve and dies; the resumed run
    # neither keeps that stage's points twice nor loses the restored stages' purged points
    logger = TensorBoardLogger(tmp_path / "part")
    _fit(tmp_path / "part", max_stages=2, module=CurveModule(PLAN), logger=logger)
    for st, v in [(30, 9.0), (34, 9.0), (38, 9.0)]:
        logger.log_metrics({LEARNER_CURVE_TAG: v}, step=st)
    logger.finalize()
    logger = TensorBoardLogger(tmp_path / "part")
    _fit(tmp_path / "part", ckpt_path=tmp_path / "part" / "checkpoints" / "last.ckpt", module=CurveModule(PLAN),
         logger=logger)
    logger.finalize()
    assert _curve(tmp_path / "part") == full
    # the curve stays in the checkpointed history, out of the stage scalars
    ck = load_checkpoint(tmp_path / "part" / "checkpoints" / "last.ckpt")
    assert ck["trainer"]["history"][0]["learner_curve"]["step"] == [0, 4, 8]
    assert not any(k.startswith("stage/learner_curve") for k in Trainer._scalars(ck["trainer"]["history"][0]))


def test_validate_and_test_report_metrics_to_callbacks(tmp_path):
    seen = {}

    class Catch(Callback):
        def on_validation_end(self, trainer, module, metrics):
            seen["val"] = metrics

        def on_test_end(self, trainer, module, metrics):
            seen["test"] = metrics

    module = FakeModule(PLAN)
    data = FakeData()
    tr = Trainer(callbacks=[Catch()], default_root_dir=tmp_path, enable_progress_bar=False)
    tr.fit(module, data)
    m = tr.test(module, data)
    v = tr.validate(module, data)
    assert seen["test"] is m and seen["val"] is v and m["n_frames"] == 64


def test_progress_bar_runs_and_reports_inner_steps(tmp_path, capsys):
    class Stepping(FakeModule):
        def set_progress_hook(self, hook):
            self.hook = hook

        def training_stage(self):
            for k in range(3):
                self.hook("trees", k + 1, 3)
            return super().training_stage()

    bar = ProgressBar(disable=False, mininterval=0.0)
    tr = Trainer(callbacks=[bar], default_root_dir=tmp_path)
    tr.fit(Stepping(PLAN), FakeData())
    err = capsys.readouterr().err
    assert "stage 5/5 b" in err and "trees" in err


def test_flatten_logs_nests_and_drops_strings():
    out = flatten_logs({"a": 1, "b": {"c": torch.tensor(2.0), "d": "x"}, "e": True, "f": [1, 2]})
    assert out == {"a": 1.0, "b/c": 2.0, "e": 1.0}
    assert json.dumps(out)


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "f.bin"
    atomic_write_bytes(p, b"old")
    atomic_write_bytes(p, b"new-content")
    assert p.read_bytes() == b"new-content"
    assert [q.name for q in tmp_path.iterdir()] == ["f.bin"]


# ------------------------------------------------------------------------ back-fitting
class Backfitting(FakeModule):
    """A fake module with `backfit`: every epoch scales all its steps down a little."""

    def __init__(self, plan: List[str], fail: bool = False) -> None:
        super().__init__(plan)
        self.backfits = 0
        self.fail = fail

    def backfit(self, cfg, on_epoch=None):
        self.backfits += 1
        curve = []
        for epoch in range(cfg.epochs + 1):
            if epoch:
                self.steps = [w * 0.9 for w in self.steps]
            if self.fail and epoch == 1:
                raise KeyboardInterrupt  # killed in the middle of the back-fit
            logs = {"epoch": epoch, "train_loss": float(sum(w.abs().sum() for w in self.steps)), "seconds": 0.0}
            curve.append(logs)
            if on_epoch is not None:
                on_epoch(dict(logs))
        return {"epochs_run": cfg.epochs, "best_epoch": cfg.epochs, "curve": curve,
                "train_loss_before": curve[0]["train_loss"], "train_loss_after": curve[-1]["train_loss"],
                "train_error_cm_before": 1.0, "train_error_cm_after": 0.5, "seconds": 0.0}


def _backfit_fit(root: Path, module: FakeModule, ckpt_path=None, logger=None) -> Trainer:
    tr = Trainer(callbacks=[Backfit(epochs=2, disable=True)], logger=logger, default_root_dir=root,
                 enable_progress_bar=False)
    tr.fit(module, FakeData(), ckpt_path=ckpt_path)
    return tr


def test_backfit_runs_once_after_the_last_stage_and_its_checkpoint_says_so(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    plain = tmp_path / "plain"
    _fit(plain)
    module = Backfitting(PLAN)
    logger = TensorBoardLogger(tmp_path / "bf")
    _backfit_fit(tmp_path / "bf", module, logger=logger)
    logger.finalize()
    assert module.backfits == 1
    # the final model is the back-fitted one, and so is the checkpoint's module state
    assert (tmp_path / "bf" / "model.safetensors").read_bytes() != (plain / "model.safetensors").read_bytes()
    ck = load_checkpoint(tmp_path / "bf" / "checkpoints" / "last.ckpt")
    assert ck["callbacks"]["Backfit"]["done"] is True
    assert all(torch.equal(a, b) for a, b in zip(ck["module"]["steps"], module.steps))
    acc = EventAccumulator(str(tmp_path / "bf" / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    # epochs 0..2 after the 5 stages' steps 1..5
    assert [e.step for e in acc.Scalars("backfit/train_loss")] == [6, 7, 8]

    # a resumed finished run does not back-fit again and writes the same model
    (tmp_path / "bf" / "model.safetensors").rename(tmp_path / "first.safetensors")
    again = Backfitting(PLAN)
    logger = TensorBoardLogger(tmp_path / "bf")
    _backfit_fit(tmp_path / "bf", again, ckpt_path=tmp_path / "bf" / "checkpoints" / "last.ckpt", logger=logger)
    logger.finalize()
    assert again.backfits == 0
    assert (tmp_path / "bf" / "model.safetensors").read_bytes() == (tmp_path / "first.safetensors").read_bytes()
    # the resume purged the steps after its checkpoint; the stored curve is logged again, once
    acc = EventAccumulator(str(tmp_path / "bf" / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    assert [e.step for e in acc.Scalars("backfit/train_loss")] == [6, 7, 8]


def test_a_run_killed_while_backfitting_resumes_to_the_same_bytes(tmp_path):
    _backfit_fit(tmp_path / "full", Backfitting(PLAN))
    with pytest.raises(KeyboardInterrupt):
        _backfit_fit(tmp_path / "part", Backfitting(PLAN, fail=True))
    ck = load_checkpoint(tmp_path / "part" / "checkpoints" / "last.ckpt")
    assert ck["stages_done"] == 5 and ck["callbacks"]["Backfit"]["done"] is False
    assert not (tmp_path / "part" / "model.safetensors").exists()
    module = Backfitting(PLAN)
    _backfit_fit(tmp_path / "part", module, ckpt_path=tmp_path / "part" / "checkpoints" / "last.ckpt")
    assert module.backfits == 1
    assert ((tmp_path / "part" / "model.safetensors").read_bytes()
            == (tmp_path / "full" / "model.safetensors").read_bytes())


def test_backfit_is_off_in_the_default_config():
    from omegaconf import OmegaConf

    from cascade_torch.config.defaults import composed_defaults
    from cascade_torch.training.train import build_callbacks

    cfg = composed_defaults("train")
    cfg.paths.output_dir = "/tmp/unused"
    OmegaConf.resolve(cfg.trainer.callbacks)
    assert cfg.trainer.callbacks.backfit.enabled is False
    assert not any(isinstance(c, Backfit) for c in build_callbacks(cfg))
    cfg.trainer.callbacks.backfit.enabled = True
    assert sum(isinstance(c, Backfit) for c in build_callbacks(cfg)) == 1


def test_checkpoints_take_the_module_state_without_copies_where_offered():
    from cascade_torch.training.trainer import _module_state

    class Plain:
        def state_dict(self):
            return {"copied": True}

    class Offers:
        def state_dict(self, copy: bool = True):
            return {"copied": copy}

    assert _module_state(Plain()) == {"copied": True}
    assert _module_state(Offers()) == {"copied": False}
