"""tools/eval_baselines.py: a person's summary, then the JSON line last; progress on stderr."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_prints_a_summary_then_the_json_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run([sys.executable, str(ROOT / "tools" / "eval_baselines.py"), "train_frames=20",
                        "test_frames=10", "tpose_train=4", "tpose_test=2", "offset_frames=10", "chunk=10",
                        "clf.n_trees=2", "threads=1"], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.strip().splitlines()
    r = json.loads(lines[-1])
    assert lines[0].startswith("Kinect-like baseline: mean joint error ")
    assert f"{r['mean_joint_error_cm']:.2f} cm" in lines[0] and f"{r['n_frames']} frames" in lines[0]
    assert lines[1].startswith("calibration: bone length error ")
    assert "baseline: test" in p.stderr and "calibrate" in p.stderr
