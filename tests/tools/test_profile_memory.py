"""tools/profile_memory.py: resident memory per phase and the bytes a fit keeps, on a tiny dataset."""

import importlib.util
import json
from pathlib import Path

import torch

from cascade_torch.camera.pinhole import Camera
from cascade_torch.data.dataset import DatasetWriter
from cascade_torch.render.raster import render
from cascade_torch.skeleton.definition import Skeleton

_SPEC = importlib.util.spec_from_file_location(
    "profile_memory", Path(__file__).resolve().parents[2] / "tools" / "profile_memory.py")
profile_memory = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(profile_memory)


def _dataset(path: Path, n: int = 48) -> None:
    sk = Skeleton.default()
    cam = Camera(width=128, height=106, fx=91.375, fy=91.375, cx=63.5, cy=52.5)
    g = torch.Generator().manual_seed(0)
    q = sk.a_pose().expand(n, -1).clone()
    q[:, 6:] += 0.2 * torch.randn(n, 32, generator=g)
    q[:, 2] = 2.0 + torch.rand(n, generator=g)
    bones = sk.default_bones().expand(n, -1).contiguous()
    depth, labels = render(q, bones, cam)
    with DatasetWriter(path, cam.to_dict(), n_dof=38, n_joints=len(sk.joint_names), n_bones=bones.shape[1]) as w:
        w.add(depth, labels.to(torch.uint8), q, bones, sk.joints(q, bones), torch.arange(n) % 4, torch.arange(n),
              torch.zeros(n, dtype=torch.long))
        w.finish(["c0", "c1", "c2", "c3"], (0.75, 0.25, 0.0), 0)


def test_reports_phases_and_kept_bytes_for_both_depth_stores(tmp_path, capsys):
    _dataset(tmp_path / "ds")
    small = ["model/stages=s1_1_1", "learner.n_trees=2", "learner.max_depth=4", "model.cascade.n_features=16",
             "model.cascade.init_points=64", "learner.kind=extra", "learner.bootstrap=true"]
    out = {}
    for store in ("memory", "file"):
        js = tmp_path / f"{store}.json"
        assert profile_memory.main([str(tmp_path / "ds"), *small, f"model.depth_store={store}", "--stages", "2",
                                    "--json", str(js)]) == 0
        out[store] = json.loads(js.read_text())
    assert "depth_train" in capsys.readouterr().out
    mem, spilled = out["memory"], out["file"]
    assert mem["kept_mb"]["depth_train"] > 0 and spilled["kept_mb"]["depth_train"] == 0
    assert len(mem["per_stage"]) == 2 and all(s["forest_mb"] > 0 for s in mem["per_stage"])
    for phase in ("fitter_init", "features", "tree_fit", "stage"):
        assert mem["peak_mb"][phase] > 0
