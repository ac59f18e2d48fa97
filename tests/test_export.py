"""export: one TorchScript file that runs with torch alone and equals the eager model."""

import json
import subprocess
import sys
import zipfile

import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.testing.synthetic import synthetic_model
from cascade_torch.cli.export import main
from cascade_torch.runtime.export import CONFIG_FILE, read_metadata, sample_frames

TOL = 1e-5

CHILD = r"""
import json, sys, torch
extra = {"meta.json": "", "config.json": ""}
m = torch.jit.load(sys.argv[1], _extra_files=extra)
assert "cascade_torch" not in sys.modules, "the exported file imported cascade_torch"
d = torch.load(sys.argv[2])
with torch.no_grad():
    q, j = m(d)
    q1, j1 = m(d[:1])
    q2, j2 = m(d[:2], None, q[:2])
torch.save({"q": q, "j": j, "q1": q1, "j1": j1, "q2": q2}, sys.argv[3])
meta = json.loads(extra["meta.json"])
print(json.dumps({"keys": sorted(meta), "config": bool(extra["config.json"]),
                  "modules": sorted(k for k in sys.modules if k.startswith("cascade"))}))
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    model = synthetic_model(1, 2, 1, n_trees=3, max_depth=6, n_features=32, n_samples=400, seed=5, step_scale=0.3)
    ck = tmp / "model.safetensors"
    model.save(ck)
    out = tmp / "model.ts"
    assert main([f"checkpoint={ck}", f"out={out}"]) == 0
    return model, ck, out


def test_file_loads_with_torch_only_and_matches_eager(exported, tmp_path):
    model, _, out = exported
    d = sample_frames(model.camera_dict, 4, seed=2)
    d[2] = BACKGROUND
    torch.save(d, tmp_path / "in.pt")
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    # -S -E would also drop site-packages; a clean environment and cwd keep cascade_torch out of reach
    r = subprocess.run([sys.executable, str(script), str(out), str(tmp_path / "in.pt"), str(tmp_path / "out.pt")],
                       capture_output=True, text=True, cwd=tmp_path, env={"PATH": "/usr/bin:/bin"}, timeout=120)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["modules"] == [] and info["config"]
    for k in ("camera", "joint_names", "dof_names", "package_version", "objective", "parity"):
        assert k in info["keys"]
    res = torch.load(tmp_path / "out.pt")
    with torch.no_grad():
        q0, j0 = model(d)
    assert res["q"].shape == (4, 38) and res["j"].shape == (4, 24, 3)
    assert (res["j"] - j0).abs().max() < TOL and (res["q"] - q0).abs().max() < TOL
    assert (res["j1"] - j0[:1]).abs().max() < TOL
    assert torch.isfinite(res["q2"]).all()


def test_metadata_and_atomic_write(exported):
    model, ck, out = exported
    meta = read_metadata(out)
    assert meta["camera"]["width"] == 512 and meta["joint_names"] == model.skeleton.joint_names
    assert meta["parity"]["max_abs_joints_m"] < TOL
    assert meta["parity"]["large_batch"] > 8  # the level walk and per-limb feature passes were checked too
    assert meta["checkpoint"]["name"] == ck.name and len(meta["checkpoint"]["sha256"]) == 64
    with zipfile.ZipFile(out) as z:
        assert any(n.endswith("extra/" + CONFIG_FILE) for n in z.namelist())
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_cli_errors(tmp_path, capsys):
    assert main(["out=x.ts"]) == 2
    assert "missing required argument checkpoint" in capsys.readouterr().err
    assert main(["checkpoint=a", "out=b", "colour=red"]) == 2
    assert "unknown key 'colour'" in capsys.readouterr().err
    assert main([f"checkpoint={tmp_path / 'nope.safetensors'}", f"out={tmp_path / 'o.ts'}"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "o.ts").exists()
