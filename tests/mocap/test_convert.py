"""Tests of the mocap convert CLI: outputs, JSON summary, bad files reported and skipped."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cascade_torch import mocap

DATA = mocap.default_data_dir()
needs_data = pytest.mark.skipif(
    DATA is None, reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data"
)


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cascade_torch.mocap.convert", *args],
                          capture_output=True, text=True, timeout=300)


@needs_data
def test_convert_folder_with_a_bad_clip(tmp_path: Path) -> None:
    src = tmp_path / "in"
    (src / "cmu").mkdir(parents=True)
    shutil.copy(DATA / "cmu_bvh" / "131_02.bvh", src / "good.bvh")
    shutil.copy(DATA / "cmu" / "01" / "01.asf", src / "cmu" / "01.asf")
    shutil.copy(DATA / "cmu" / "01" / "01_09.amc", src / "cmu" / "01_09.amc")
    text = (DATA / "cmu_bvh" / "131_01.bvh").read_text()
    (src / "bad.bvh").write_text(text[: len(text) // 2])  # truncated
    out = tmp_path / "out"
    r = _run(f"input={src}", f"output={out}", "jobs=1", "on_error=skip")
    assert r.returncode == 1, r.stderr
    assert "bad.bvh" in r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["clips"] == 2 and summary["failed"] == 1
    assert summary["direction_error_deg_median"] <= 3 and summary["direction_error_deg_p95"] <= 10
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert files == ["cmu/01_09.npz", "good.npz"]  # nothing partial, nothing for the bad clip
    z = np.load(out / "good.npz")
    assert z["q"].shape[1] == 38 and float(z["fps"]) == 30.0 and z["bones"].shape == (24,)
    assert str(z["source"]).endswith("good.bvh") and "Hips" in list(z["joint_names"])


def test_missing_input_and_usage(tmp_path: Path) -> None:
    r = _run(f"input={tmp_path / 'nope'}", f"output={tmp_path / 'o'}")
    assert r.returncode == 2 and "no such motion file or folder" in r.stderr
    r = _run("output=x")
    assert r.returncode == 2 and "usage" in r.stderr


@needs_data
def test_list_input(tmp_path: Path) -> None:
    a, b = DATA / "cmu_bvh" / "131_01.bvh", DATA / "cmu_bvh" / "131_03.bvh"
    r = _run(f"input=[{a},{b}]", f"output={tmp_path}", "jobs=2")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["clips"] == 2
