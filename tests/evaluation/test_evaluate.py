"""The evaluate entry point: finds the run's data, prints the DESIGN.md JSON line last, writes the table."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from cascade_torch.config.constraints import ConfigError

ROOT = Path(__file__).resolve().parents[2]
CONF = str(ROOT / "conf")
KEYS = {"mean_joint_error_cm", "per_joint_rmse_cm", "frac_under_4cm", "frac_under_6cm", "bone_length_error_cm",
        "n_frames"}


def _compose(name, root, out, *overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(name, overrides=[f"paths.root_dir={root}", f"paths.output_dir={out}", *overrides])


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One torch thread, as the train config does (OpenMP spin-waits on a busy machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A smoke run trained in-process (seconds)."""
    from cascade_torch.training.train import train

    root = tmp_path_factory.mktemp("work")
    out = root / "run"
    cfg = _compose("train", root, out, "+exp=smoke", "seed=2", "trainer.enable_progress_bar=false")
    result = train(cfg)
    assert result["status"] == "finished"
    return root, out, result


def test_evaluate_reproduces_the_runs_test_metrics_and_writes_the_table(run, tmp_path):
    from cascade_torch.evaluation.evaluate import evaluate

    root, out, result = run
    for ck in (out / "model.safetensors", out / "checkpoints" / "last.ckpt"):
        cfg = _compose("evaluate", root, tmp_path / ck.suffix[1:], f"checkpoint={ck}")
        r = evaluate(cfg)
        assert KEYS <= set(r)
        # the same bits: the run's own batches, threads and an order-free mean
        assert r["mean_joint_error_cm"] == result["test"]["mean_joint_error_cm"]
        assert r["per_joint_rmse_cm"] == result["test"]["per_joint_rmse_cm"]
        assert r["n_frames"] == result["test"]["n_frames"] and r["data_config"].endswith("run_config.yaml")
        assert (tmp_path / ck.suffix[1:] / "per_joint_rmse.txt").read_text().startswith(str(ck))
    cfg = _compose("evaluate", root, tmp_path / "val", f"checkpoint={out / 'model.safetensors'}", "split=val",
                   "save_images=true", "n_images=3")
    r = evaluate(cfg)
    assert r["mean_joint_error_cm"] == result["val"]["mean_joint_error_cm"]
    assert len(r["images"]) == 1 and Path(r["images"][0]).stat().st_size > 1000
    full = json.loads((tmp_path / "val" / "evaluation.json").read_text())
    assert len(full["accuracy_curve"]["fraction"]) == len(full["accuracy_curve"]["thresholds_cm"])


def test_evaluate_refuses_another_cameras_data(run, tmp_path):
    from cascade_torch.evaluation.evaluate import evaluate

    root, out, _ = run
    cfg = _compose("evaluate", root, tmp_path, f"checkpoint={out / 'model.safetensors'}", "camera=half_res")
    with pytest.raises(ConfigError, match="camera.width"):
        evaluate(cfg, overrides=["camera=half_res"])
    # A data.* override changes the run's data config (here: a folder that is not there).
    cfg = _compose("evaluate", root, tmp_path, f"checkpoint={out / 'model.safetensors'}",
                   f"data.path={tmp_path}/elsewhere")
    with pytest.raises(ConfigError, match="data.path"):
        evaluate(cfg, overrides=[f"data.path={tmp_path}/elsewhere"])


def test_cli_prints_the_json_line_last(run, tmp_path):
    root, out, result = run
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run([sys.executable, "-m", "cascade_torch.evaluate", f"checkpoint={out / 'model.safetensors'}",
                        f"hydra.run.dir={tmp_path / 'ev'}"], cwd=root, env=env, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    line = p.stdout.strip().splitlines()[-1]
    r = json.loads(line)
    assert KEYS <= set(r) and len(r["per_joint_rmse_cm"]) == 24
    assert r["mean_joint_error_cm"] == result["test"]["mean_joint_error_cm"]
    assert (tmp_path / "ev" / "per_joint_rmse.txt").is_file()
    # a person's summary comes before the JSON line
    assert f"mean joint error {r['mean_joint_error_cm']:.2f} cm" in p.stdout.splitlines()[-3]
    assert f"{r['n_frames']} frames" in p.stdout.splitlines()[-3]


def test_a_model_copied_out_of_its_run_folder_keeps_its_camera(run, tmp_path):
    """No run config beside it: the model's own camera renders the frames (the default
    Kinect v2 camera would not fit its 64 x 53 input)."""
    import shutil

    from cascade_torch.evaluation.evaluate import evaluate

    root, out, _ = run
    alone = tmp_path / "elsewhere" / "model.safetensors"
    alone.parent.mkdir()
    shutil.copy(out / "model.safetensors", alone)
    over = ["data.max_frames=20", "data.source.n_clips=2", "data.source.frames_per_clip=20", "split=all"]
    cfg = _compose("evaluate", root, tmp_path / "ev", f"checkpoint={alone}", *over)
    r = evaluate(cfg, overrides=over)
    assert r["data_config"] == "conf/evaluate.yaml" and r["n_frames"] > 0


def test_split_all_scores_every_frame(run, tmp_path):
    from cascade_torch.evaluation.evaluate import evaluate

    root, out, result = run
    cfg = _compose("evaluate", root, tmp_path, f"checkpoint={out / 'model.safetensors'}", "split=all")
    r = evaluate(cfg, overrides=["split=all"])
    frames = result["dataset"]["frames"]
    assert r["split"] == "all" and r["n_frames"] == sum(frames.values()) and r["n_frames"] > result["test"]["n_frames"]


def test_bones_are_calibrated_from_t_pose_frames_with_the_true_bones_figure_beside(run, tmp_path):
    from cascade_torch.evaluation.evaluate import evaluate

    root, out, result = run
    t = result["test"]
    assert t["bones"] == "calibrated" and result["bones"] == "calibrated"
    assert t["mean_joint_error_cm_true_bones"] == t["true_bones"]["mean_joint_error_cm"]
    assert t["mean_joint_error_cm"] != t["mean_joint_error_cm_true_bones"]
    assert 0.0 < t["calibration_bone_error_cm"] < 3.0
    cal = t["calibration"]
    assert cal["method"] == "height_scaled_default_body" and cal["bodies"] == t["n_frames"] and cal["train_bodies"] > 2
    # the model keeps the bones it is given exact (the angle objectives)
    assert t["bone_length_error_cm"] < 1e-4
    # what ../shared/checks/accuracy reads from metrics.json
    m = json.loads((out / "metrics.json").read_text())["test"]
    assert KEYS | {"mean_joint_error_cm_true_bones", "calibration_bone_error_cm", "bones"} <= set(m)
    # evaluate gives the run's figures to the bit, calibration included
    r = evaluate(_compose("evaluate", root, tmp_path / "ev", f"checkpoint={out / 'model.safetensors'}"))
    assert r["mean_joint_error_cm"] == t["mean_joint_error_cm"] and r["bones"] == "calibrated"
    assert r["calibration_bone_error_cm"] == t["calibration_bone_error_cm"]
    # a dataset without calibration frames (as built before them): the true bones, and it says so
    over = ["data.calibration=false"]
    r = evaluate(_compose("evaluate", root, tmp_path / "old", f"checkpoint={out / 'model.safetensors'}", *over),
                 overrides=over)
    assert r["bones"] == "true" and "no T-pose calibration frames" in r["calibration"]["reason"]
    assert r["mean_joint_error_cm"] == r["mean_joint_error_cm_true_bones"] == t["mean_joint_error_cm_true_bones"]
    assert "calibration_bone_error_cm" not in r


def test_calibrated_bones_do_not_depend_on_the_thread_count(run):
    from cascade_torch.data.dataset import DepthDataset
    from cascade_torch.evaluation.scoring import calibration_bones
    from cascade_torch.skeleton.definition import Skeleton

    _, _, result = run
    ds = DepthDataset(result["dataset"]["path"], split="test")
    outs = []
    for n in (1, 3):
        torch.set_num_threads(n)
        outs.append(calibration_bones(ds, Skeleton.default()))
    torch.set_num_threads(1)
    assert torch.equal(outs[0][0], outs[1][0])
    assert outs[0][1]["calibration_bone_error_cm"] == outs[1][1]["calibration_bone_error_cm"]
