"""tools/reproduce.py: the plan of runs, argument checks, the report, and one tiny end-to-end run."""

import csv
import importlib.util
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

_TOOLS = Path(__file__).resolve().parents[2] / "tools"
sys.path.insert(0, str(_TOOLS))
_SPEC = importlib.util.spec_from_file_location("reproduce", _TOOLS / "reproduce.py")
reproduce = importlib.util.module_from_spec(_SPEC)
sys.modules["reproduce"] = reproduce  # dataclasses look their module up while the file runs
_SPEC.loader.exec_module(reproduce)

JOINTS = ["root", "head", "lhand", "rhand"]


def test_plan_has_every_panel_value_once_and_the_base_first() -> None:
    for scale in reproduce.SCALES.values():
        specs = reproduce.plan(scale)
        assert specs[0].name == "base" and "base" in specs[0].tags
        names = [s.name for s in specs]
        assert len(set(names)) == len(names)
        assert len({s.overrides for s in specs}) == len(specs)
        tags = {t for s in specs for t in s.tags}
        for panel, (values, basev) in scale.sweeps.items():
            assert basev in values, (scale.name, panel)
            assert {f"{panel}={v}" for v in values} <= tags
        assert {f"objective={n}" for n in reproduce.OBJECTIVES} <= tags
        assert "protocol=random_frame" in tags
        # the base value of every panel is the base run itself, not a copy of it
        base_tags = set(specs[0].tags)
        assert {f"{p}={v}" for p, (_, v) in scale.sweeps.items()} <= base_tags
        assert "objective=headline" in base_tags


@pytest.mark.parametrize("argv, message", [
    (["scale=huge"], "scale must be one of"),
    (["data=kinect"], "data must be"),
    (["jobs=0"], "jobs must be >= 1"),
    (["jobs=two"], "must be integers"),
    (["colour=red"], "unknown key"),
    (["smoke"], "key=value"),
])
def test_bad_arguments_are_named(argv, message) -> None:
    with pytest.raises(SystemExit, match=message):
        reproduce.parse(argv)


def test_a_folder_of_other_settings_is_refused(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "base"
    run.mkdir(parents=True)
    (run / "reproduce.json").write_text(json.dumps({"overrides": ["seed=1"]}))
    with pytest.raises(reproduce.ReproduceError, match="other settings"):
        reproduce._finished(run, ["seed=2"])
    assert reproduce._finished(run, ["seed=1"]) is None  # same settings, not finished yet


def _metrics(err_cm: float, n_stages: int = 4) -> dict:
    rng = np.random.default_rng(int(err_cm * 100))
    per_frame = np.abs(rng.normal(err_cm, 1.0, 200))
    th = np.arange(0.0, 15.01, 0.25)
    test = {"mean_joint_error_cm": float(per_frame.mean()), "mean_joint_error_cm_true_bones": err_cm - 0.1,
            "frac_under_4cm": float((per_frame < 4).mean()), "frac_under_6cm": float((per_frame < 6).mean()),
            "bone_length_error_cm": 1e-15, "n_frames": 200,
            "per_joint_rmse_cm": {j: err_cm * (1 + i / 4) for i, j in enumerate(JOINTS)},
            "accuracy_curve": {"thresholds_cm": th.tolist(), "fraction": [float((per_frame < t).mean()) for t in th]}}
    hist = [{"stage": i, "val_error_cm": err_cm + 5.0 / (i + 1)} for i in range(n_stages)]
    return {"status": "finished", "test": test, "history": hist, "train_time_s": 12.0, "n_stages": n_stages,
            "dataset": {"hash": "abc", "path": "/nowhere", "frames": {"train": 800, "val": 100, "test": 100}}}


def test_report_has_every_section_picture_and_table(tmp_path: Path) -> None:
    scale = reproduce.SCALES["smoke"]
    specs = reproduce.plan(scale)
    runs = {s.name: _metrics(5.0 + 0.1 * i) for i, s in enumerate(specs)}
    baseline = {"mean_joint_error_cm": 9.0, "per_joint_rmse_cm": {j: 9.0 for j in JOINTS}, "n_frames": 50,
                "timings": {"ms_per_frame": 20.0}}
    fps = {"kinematic": {"fps_single_frame_1thread": 900.0, "fps_batched": 5000.0, "ms_per_frame_p50": 1.1},
           "joint_position": {"fps_single_frame_1thread": 1000.0, "fps_batched": 6000.0, "ms_per_frame_p50": 1.0}}
    doc = reproduce.write_report(scale, "test data", "python tools/reproduce.py scale=smoke", runs, baseline, fps,
                                 tmp_path / "reproduction.md", 1, specs)
    text = doc.read_text()
    for key in ("Fig. 5", "Fig. 8", "5.2", "Table 1", "random", "Where the paper's claims hold here"):
        assert key in text, key
    pictures = re.findall(r"\]\(([^)]+\.png)\)", text)
    assert len(pictures) >= 6
    for p in pictures:
        assert (tmp_path / p).is_file(), p
    figs = tmp_path / "reproduction"
    assert {"fig5.csv", "fig5_curves.csv", "fig8.csv", "objectives.csv", "table1_fps.csv",
            "protocols.csv"} <= {p.name for p in figs.glob("*.csv")}
    with open(figs / "fig8.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0][0] == "joint" and [r[0] for r in rows[1:len(JOINTS) + 1]] == JOINTS
    # the paper's Fig. 5 points appear beside ours
    with open(figs / "fig5.csv") as f:
        rows = {(r["panel"], r["value"]): r for r in csv.DictReader(f)}
    assert rows[("depth", "15")]["paper_frac_under_4cm"] == "60 %"
    assert "1000" in text and "100 (one CPU thread)" in text
    assert not list(tmp_path.rglob("*.tmp*"))


def test_end_to_end_on_tiny_procedural_runs(tmp_path: Path, monkeypatch) -> None:
    """Every command the reproduction calls really runs (training, baseline, export, bench)."""
    tiny = reproduce.Scale(
        "tiny", mocap_data=(),
        procedural_data=("+exp=smoke", "learner=forest_small", "data.max_frames=120"),
        fixed=("model.cascade.n_features=24",),
        sweeps={"depth": (("3", "4"), "3"), "trees": (("2",), "2"), "stages": (("s1_1_1",), "s1_1_1"),
                "probe": (("0.1", "0.2"), "0.1")},
        baseline=("train_frames=16", "test_frames=8", "offset_frames=8", "chunk=8", "tpose_train=4", "tpose_test=2",
                  "clf.n_trees=2"),
        bench_seconds=0.2, about="a test")
    monkeypatch.setitem(reproduce.SCALES, "tiny", tiny)
    monkeypatch.setattr(reproduce, "HEADLINE", ("model.cascade.objective=euler",))
    # objectives with the ridge-free small forests: joint_position needs no extra settings
    doc = reproduce.main(["scale=tiny", "data=procedural", f"out={tmp_path / 'out'}", "jobs=2"])
    text = doc.read_text()
    assert "embedded procedural motion" in text and "Fig. 8" in text
    assert len(list((doc.parent / "reproduction").glob("*.png"))) >= 6
    bench = json.loads((tmp_path / "out" / "runs" / "base" / "bench.json").read_text())
    assert bench["fps_single_frame_1thread"] > 0
    # a second call reuses every finished run and rewrites the same report
    mtime = (tmp_path / "out" / "runs" / "base" / "metrics.json").stat().st_mtime
    reproduce.main(["scale=tiny", "data=procedural", f"out={tmp_path / 'out'}", "jobs=2"])
    assert (tmp_path / "out" / "runs" / "base" / "metrics.json").stat().st_mtime == mtime
