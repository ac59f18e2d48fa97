"""The train CLI end to end on the seconds-long `smoke` experiment, in subprocesses.

- an uninterrupted run leaves the model, the checkpoint, TensorBoard events and metrics.json;
- SIGKILL right after the first checkpoint, then `resume=true` in the same run dir, ends with
  a model byte-identical to the uninterrupted run (same seed);
- resuming with a different setting is refused, naming the key;
- a bad value fails at start-up with exit code 2;
- a two-value multirun sweep gives two runs, and tools/plot_sweep.py draws them.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
       "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "1"}


def _cmd(*overrides: str, multirun: bool = False):
    return [sys.executable, "-m", "cascade_torch.train", *(["-m"] if multirun else []), "+exp=smoke", "seed=7",
            "trainer.enable_progress_bar=false", *overrides]


def _train(cache: Path, run: Path, *overrides: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(_cmd(f"paths.dataset_cache={cache}", f"hydra.run.dir={run}", *overrides),
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("datasets")


@pytest.fixture(scope="module")
def full_run(cache, tmp_path_factory):
    run = tmp_path_factory.mktemp("full") / "run"
    p = _train(cache, run)
    assert p.returncode == 0, p.stderr[-3000:]
    return run, p


def test_uninterrupted_run_leaves_everything_and_says_where(full_run):
    run, p = full_run
    assert (run / "model.safetensors").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    assert list((run / "tensorboard").glob("events.out.tfevents*"))
    m = json.loads((run / "metrics.json").read_text())
    for k in ("mean_joint_error_cm", "per_joint_rmse_cm", "frac_under_4cm", "frac_under_6cm",
              "bone_length_error_cm", "n_frames"):
        assert k in m and k in m["test"] and k in m["val"]
    assert m["status"] == "finished" and m["stages_done"] == 6 and len(m["history"]) == 6
    assert m["bone_length_error_cm"] < 1e-4 and m["protocol"] == "clip"
    assert m["accuracy_curve"]["thresholds_cm"][0] == 0.0 and m["train_time_s"] > 0
    assert (run / "per_joint_rmse.txt").read_text().count("\n") > 24
    assert (run / "run_config.yaml").is_file()
    assert str(run / "model.safetensors") in p.stdout and "tensorboard --logdir" in p.stdout
    # The checks pick the last such file (sorted): it must be the final model.
    files = sorted(str(f) for f in run.rglob("*") if f.suffix in (".pt", ".ckpt", ".safetensors", ".pth"))
    assert files[-1] == str(run / "model.safetensors")


def test_sigkill_after_first_checkpoint_then_resume_is_byte_identical(full_run, cache, tmp_path):
    run_a, _ = full_run
    run_b = tmp_path / "run"
    ckpt = run_b / "checkpoints" / "last.ckpt"
    proc = subprocess.Popen(_cmd(f"paths.dataset_cache={cache}", f"hydra.run.dir={run_b}"), cwd=ROOT, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ckpt.exists(), "no checkpoint appeared"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not (run_b / "model.safetensors").exists(), "the run finished before it was killed"

    # Resuming with another setting is refused before any work, naming the key (in-process: cheaper).
    from hydra import compose, initialize_config_dir

    from cascade_torch.config.constraints import ConfigError
    from cascade_torch.training.train import train

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=["+exp=smoke", "seed=7", f"paths.root_dir={ROOT}", f"paths.output_dir={run_b}",
                                          f"paths.dataset_cache={cache}", "resume=true", "model.cascade.n_features=25"])
    with pytest.raises(ConfigError, match="model.cascade.n_features"):
        train(cfg)

    p = _train(cache, run_b, "resume=true")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resumed from" in (run_b / "train.log").read_text()
    assert (run_b / "model.safetensors").read_bytes() == (run_a / "model.safetensors").read_bytes()
    ma, mb = (json.loads((r / "metrics.json").read_text()) for r in (run_a, run_b))
    assert ma["test"]["mean_joint_error_cm"] == mb["test"]["mean_joint_error_cm"]
    assert [h["loss_after"] for h in ma["history"]] == [h["loss_after"] for h in mb["history"]]


def test_bad_value_fails_at_startup_with_exit_code_2(cache, tmp_path):
    # One CLI failure (the key checks themselves are in test_config.py); it never gets to the data.
    p = _train(cache, tmp_path / "bad", "model.cascade.objective=quaternion", "data.max_frames=-1")
    assert p.returncode == 2 and "bad config value" in p.stderr
    assert not (tmp_path / "bad" / "checkpoints").exists()


def test_two_value_sweep_gives_two_runs_and_the_plot(cache, tmp_path):
    sweep = tmp_path / "sweep"
    # One root stage per run keeps it short; the whole pipeline still runs twice.
    p = subprocess.run(_cmd(f"paths.dataset_cache={cache}", f"hydra.sweep.dir={sweep}", "model.cascade.torso_stages=0",
                            "model.cascade.limb_stages=0", "model.cascade.n_features=16,24", multirun=True),
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    runs = sorted(m.parent.name for m in sweep.rglob("metrics.json"))
    assert runs == ["0", "1"]
    import importlib.util

    spec = importlib.util.spec_from_file_location("plot_sweep", ROOT / "tools" / "plot_sweep.py")
    plot_sweep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plot_sweep)
    assert plot_sweep.main([str(sweep)]) == 0
    assert (sweep / "accuracy.png").stat().st_size > 1000
    rows = (sweep / "sweep.csv").read_text().splitlines()
    assert rows[0].startswith("run,model.cascade.n_features,") and len(rows) == 3
