"""bench: timed runs of an exported file and of a checkpoint end in one JSON line."""

import json

import pytest

from cascade_torch.cli.bench import main
from cascade_torch.runtime.bench import profile_stages, profile_table
from cascade_torch.testing.synthetic import synthetic_model
from cascade_torch.runtime.export import build_module, export, sample_frames

KEYS = ("fps_single_frame_1thread", "fps_batched", "batch_size", "ms_per_frame_p50", "ms_per_frame_p99", "threads")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench")
    model = synthetic_model(1, 1, 1, n_trees=2, max_depth=5, n_features=16, n_samples=200, seed=7)
    ck = tmp / "m.safetensors"
    model.save(ck)
    ts = tmp / "m.ts"
    export(ck, ts, log=lambda s: None)
    return model, ck, ts


def last_json(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def test_bench_model_file(files, capsys):
    _, _, ts = files
    assert main([f"model={ts}", "seconds=0.2", "batch_size=4", "frames=2", "threads=1"]) == 0
    r = last_json(capsys)
    for k in KEYS:
        assert k in r
    assert r["fps_single_frame_1thread"] > 0 and r["fps_batched"] > 0 and r["batch_size"] == 4
    assert r["ms_per_frame_p99"] >= r["ms_per_frame_p50"] > 0
    assert r["main"] == "torchscript"


def test_bench_checkpoint_compares_variants(files, capsys):
    _, ck, _ = files
    assert main([f"checkpoint={ck}", "seconds=0.2", "batch_size=2", "frames=2"]) == 0
    r = last_json(capsys)
    assert set(r["variants"]) == {"eager", "torchscript"}
    assert all(r["variants"][v]["fps_single_frame_1thread"] > 0 for v in r["variants"])


def test_profile_table(files):
    model, _, _ = files
    rows = profile_stages(build_module(model), sample_frames(model.camera_dict, 1), repeats=2)
    parts = {r["part"] for r in rows}
    assert {"init (mean shift)", "FK", "features", "forest", "update", "final FK"} <= parts
    assert "| forest |" in profile_table(rows)
    rows = profile_stages(build_module(model), sample_frames(model.camera_dict, 2), repeats=1, batch=3)
    assert "pad image" not in {r["part"] for r in rows} and all(r["ms"] > 0 for r in rows)


def test_bench_argument_errors(capsys):
    assert main(["seconds=1"]) == 2
    assert "exactly one of" in capsys.readouterr().err
