"""tools/plot_sweep.py: collects runs of a sweep folder, draws the accuracy curves, writes the table."""

import csv
import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

_SPEC = importlib.util.spec_from_file_location(
    "plot_sweep", Path(__file__).resolve().parents[2] / "tools" / "plot_sweep.py")
plot_sweep = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(plot_sweep)


def _run(root: Path, num: int, depth: int, errors_cm, extra_override: str = "seed=1") -> Path:
    d = root / str(num)
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(
        f"- +exp=quick\n- learner.max_depth={depth}\n- {extra_override}\n")
    err = np.asarray(errors_cm, float)
    th = np.arange(0, 15.01, 0.5)
    test = {"mean_joint_error_cm": float(err.mean()), "frac_under_4cm": float((err < 4).mean()),
            "frac_under_6cm": float((err < 6).mean()), "bone_length_error_cm": 0.0, "n_frames": len(err),
            "per_joint_rmse_cm": {"root": 1.0},
            "accuracy_curve": {"thresholds_cm": th.tolist(), "fraction": [float((err < t).mean()) for t in th]}}
    hist = [{"stage": i, "val_error_cm": 20.0 - i * depth / 5} for i in range(4)]
    (d / "metrics.json").write_text(json.dumps({**test, "test": test, "history": hist, "train_time_s": 3.0,
                                                "protocol": "clip"}))
    return d


def test_plot_sweep_draws_one_curve_per_setting_and_writes_the_table(tmp_path):
    _run(tmp_path, 0, 5, [3, 5, 7, 9])
    _run(tmp_path, 1, 15, [1, 2, 3, 8])
    out = plot_sweep.plot_sweep(tmp_path)
    assert set(out) == {"accuracy", "stages", "csv"}
    img = cv2.imread(str(out["accuracy"]))
    assert img is not None and img.shape == (600, 960, 3)
    # Both palette colours (one per run) appear: two curves.
    for bgr in plot_sweep._PALETTE[:2]:
        assert (np.abs(img.astype(int) - np.array(bgr)).sum(-1) < 30).sum() > 100
    assert (np.abs(img.astype(int) - np.array(plot_sweep._PALETTE[2])).sum(-1) < 30).sum() == 0
    rows = list(csv.DictReader(open(out["csv"])))
    # Only the override that varies labels the runs; sorted numerically.
    assert [r["learner.max_depth"] for r in rows] == ["5", "15"]
    assert "seed" not in rows[0] and "+exp" not in rows[0]
    assert float(rows[1]["mean_joint_error_cm"]) == pytest.approx(3.5)
    assert float(rows[0]["frac_under_6cm"]) == pytest.approx(0.5)
    assert cv2.imread(str(out["stages"])) is not None


def test_plot_sweep_cli_and_empty_folder(tmp_path, capsys):
    assert plot_sweep.main([str(tmp_path)]) == 1
    assert "no metrics.json" in capsys.readouterr().err
    _run(tmp_path, 0, 5, [3, 5])
    assert plot_sweep.main([str(tmp_path), "--out", str(tmp_path / "plots")]) == 0
    assert (tmp_path / "plots" / "accuracy.png").is_file() and (tmp_path / "plots" / "sweep.csv").is_file()


def test_varying_keys_and_labels():
    runs = [{"overrides": {"a": "1", "b": "x"}, "dir": Path("0")}, {"overrides": {"a": "2", "b": "x"}, "dir": Path("1")}]
    assert plot_sweep.varying_keys(runs) == ["a"]
    assert plot_sweep.label_of(runs[1], ["a"]) == "a=2"


def test_draw_curves_handles_flat_and_nan_data():
    img = plot_sweep.draw_curves([("flat", [0, 1, 2], [1.0, 1.0, float("nan")])], "t", "x", "y")
    assert img.dtype == np.uint8 and img.shape == (600, 960, 3)


def test_scalars_picture_from_event_files(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(str(tmp_path / "tensorboard"))
    for step in range(1, 5):
        w.add_scalar("train/error_cm", 10.0 / step, step)
        w.add_scalar("val/error_cm_by_group/root", 5.0 / step, step)
        w.add_scalar("val/error_cm_by_group/torso", 6.0 / step, step)
    w.close()
    assert set(plot_sweep.read_scalars(tmp_path)) == {"train/error_cm", "val/error_cm_by_group/root",
                                                      "val/error_cm_by_group/torso"}
    out = plot_sweep.plot_scalars(tmp_path)
    img = cv2.imread(str(out))
    # Two panels (train/error_cm, val/error_cm_by_group) in a row of three tiles of 640 x 400.
    assert img.shape == (400, 1920, 3)
