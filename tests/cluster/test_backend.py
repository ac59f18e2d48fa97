"""The Dask backend: a LocalCluster of 2 worker processes fits forests, renders a dataset and trains
a model with the same bytes as this process does.

- `compute_backend("dask")` sends a forest's tree fits to the workers (seen in the task stream)
  and the fitted forest and its out-of-bag predictions equal the local fit's, bit for bit;
- a dataset rendered by the workers has the same data files as one rendered here;
- `python -m cascade_torch.train ... trainer.backend=dask` writes the same `model.safetensors`
  as the local run;
- without dask, or with an unknown backend, the run fails at start-up naming the key.
"""

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from cascade_torch.cluster import backend as CB
from cascade_torch.config.constraints import ConfigError
from cascade_torch.config.validate import validate_train_config
from cascade_torch.data import build as B
from cascade_torch.learners.forest import fit_forest

ROOT = Path(__file__).resolve().parents[2]
CONF = str(ROOT / "conf")
needs_dask = pytest.mark.skipif(not CB.dask_available(), reason="dask[distributed] is not installed "
                                f"({CB.INSTALL_HINT}; the test extra includes it)")
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
       "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "1"}


@pytest.fixture(scope="module")
def cluster():
    with CB.compute_backend("dask", None, 2) as backend:
        yield backend


def _data_digest(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(path.rglob("*")):
        # manifest.json and config.yaml hold paths and times, the data files nothing else
        if f.is_file() and f.suffix not in (".yaml", ".log", ".json"):
            h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()


@needs_dask
def test_forest_fitted_on_the_cluster_is_the_local_forest(cluster):
    from distributed import get_task_stream

    g = np.random.default_rng(0)
    X = g.normal(size=(600, 12)).astype(np.float32)
    Y = np.stack([X[:, 0] * X[:, 1], np.sin(X[:, 2]) + X[:, 3]], 1).astype(np.float32)
    kw = dict(n_trees=6, max_depth=6, max_features=0.5, min_samples_leaf=2, n_jobs=-1, seed=11, return_oob=True)
    with CB.compute_backend("local"):
        local, local_oob = fit_forest(X, Y, **kw)
    assert cluster.kind == "dask" and cluster.n_workers == 2
    with get_task_stream(cluster.client) as ts:
        remote, remote_oob = fit_forest(X, Y, **kw)
    assert any("build_trees" in str(t.get("key")) or "Batch" in str(t.get("key")) for t in ts.data), \
        "no tree was fitted on the cluster"
    a, b = local.state_dict(), remote.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.equal(local_oob, remote_oob)


@needs_dask
def test_dataset_rendered_by_the_workers_has_the_same_bytes(cluster, tmp_path):
    over = ["+data=procedural", "data.source.n_clips=3", "data.source.frames_per_clip=40", "camera=half_res",
            "data.max_frames=40", "data.batch_size=8", "data.workers=0"]
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        here = compose("build", overrides=over + [f"data.output={tmp_path / 'here'}"])
        there = compose("build", overrides=over + [f"data.output={tmp_path / 'there'}"])
    a = B.build(here)
    b = B.build(there, client=cluster.client)
    assert a["frames"] == b["frames"] == 40
    assert _data_digest(tmp_path / "here") == _data_digest(tmp_path / "there")


def _train(run: Path, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "cascade_torch.train", "+exp=smoke", "seed=2", "learner=forest_small",
           "learner.n_trees=4", "learner.max_depth=4", "trainer.enable_progress_bar=false",
           f"paths.dataset_cache={run.parent / 'datasets'}", f"hydra.run.dir={run}", *overrides]
    return subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)


@needs_dask
def test_train_on_a_local_cluster_writes_the_same_model_bytes(tmp_path):
    local = _train(tmp_path / "local")
    assert local.returncode == 0, local.stderr[-3000:]
    dask = _train(tmp_path / "dask", "trainer.backend=dask", "trainer.n_workers=2")
    assert dask.returncode == 0, dask.stderr[-3000:]
    assert "local Dask cluster of 2 worker processes" in (tmp_path / "dask" / "train.log").read_text()
    assert (tmp_path / "local" / "model.safetensors").read_bytes() == \
        (tmp_path / "dask" / "model.safetensors").read_bytes()


def _cfg(*overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("train", overrides=["+exp=smoke", f"paths.root_dir={ROOT}", "paths.output_dir=/tmp/x",
                                           *overrides])


def test_backend_without_dask_or_unknown_fails_at_startup(monkeypatch):
    with pytest.raises(ConfigError, match="trainer.backend"):
        validate_train_config(_cfg("trainer.backend=spark"))
    with pytest.raises(ConfigError, match="trainer.n_workers"):
        validate_train_config(_cfg("trainer.backend=dask", "trainer.n_workers=0"))
    monkeypatch.setattr(CB, "dask_available", lambda: False)
    with pytest.raises(ConfigError, match=r"trainer.backend: dask needs .*pip install -e '\.\[cluster\]'"):
        validate_train_config(_cfg("trainer.backend=dask"))
    with pytest.raises(CB.ClusterError, match="trainer.backend"):
        with CB.compute_backend("spark"):
            pass
