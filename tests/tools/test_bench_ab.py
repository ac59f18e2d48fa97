"""tools/bench_ab.py: two exported models timed in one process, ratio printed as JSON."""

import importlib.util
import json
from pathlib import Path

from cascade_torch.runtime.export import export
from cascade_torch.testing.synthetic import synthetic_model

_SPEC = importlib.util.spec_from_file_location(
    "bench_ab", Path(__file__).resolve().parents[2] / "tools" / "bench_ab.py")
bench_ab = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(bench_ab)


def test_times_both_models_and_prints_their_ratio_as_json(tmp_path, capsys):
    model = synthetic_model(1, 1, 1, n_trees=2, max_depth=4, n_features=16, n_samples=200, seed=3)
    model.save(tmp_path / "m.safetensors")
    ts = tmp_path / "m.ts"
    export(tmp_path / "m.safetensors", ts)
    assert bench_ab.main([str(ts), str(ts), "--blocks", "3", "--calls", "5"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["batch"] == 1 and r["a_ms"] > 0 and r["b_ms"] > 0
    assert abs(r["a_over_b"] - r["a_ms"] / r["b_ms"]) < 1e-9 and r["a_fps"] > 0
