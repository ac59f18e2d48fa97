"""Fuzz tests: every reader refuses damaged input with its typed error, nothing damaged is used.

The short run (always) covers every mutation of `cascade_torch.testing.fuzz` once per
seed file and a few property-based cases per reader; `pytest -m fuzz` runs many more
(`CASCADE_FUZZ_CASES` cases per mocap seed, default 200; the variable also gives
each property test that many fresh random examples). Seeds are small excerpts of
the real mocap in the shared data folder when present (skipping the real-data cases
with a reason otherwise) and small synthetic files always.
"""

from __future__ import annotations

import json
import os
import random
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cascade_torch import BACKGROUND, mocap
from cascade_torch.camera.depth_io import DepthFileError, read_depth
from cascade_torch.data.dataset import DatasetError, DatasetWriter, DepthDataset
from cascade_torch.io.atomic import clean_stale
from cascade_torch.io.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint, save_checkpoint
from cascade_torch.mocap.errors import MocapParseError
from cascade_torch.model.cascade import CascadedPoseRegressor
from cascade_torch.testing.fuzz import (MUTATIONS, SYNTH_AMC, SYNTH_ASF, SYNTH_BVH, finite_json, flip_bytes,
                                        mocap_seeds, mocap_verdict, mutate, zip_record_spans)

DATA = mocap.default_data_dir()
needs_data = pytest.mark.skipif(
    DATA is None, reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data")
# The normal run is deterministic (derandomize); CASCADE_FUZZ_CASES=N explores N fresh random cases per property.
_CASES = int(os.environ.get("CASCADE_FUZZ_CASES", "0"))
FUZZ_SETTINGS = settings(max_examples=_CASES or 25, derandomize=not _CASES, deadline=None, database=None,
                         suppress_health_check=[HealthCheck.function_scoped_fixture])


def _synthetic_seeds() -> list:
    return mocap_seeds(None)


# ----------------------------------------------------------------------------- mocap
def _check_corpus(seeds: list, folder: Path, reps: int, seed: int = 0) -> dict:
    rng = random.Random(seed)
    counts: dict = {}
    bad = []
    for s in seeds:
        for name in sorted(MUTATIONS):
            for r in range(reps):
                _, data = mutate(s["data"], rng, name)
                v, detail = mocap_verdict(s, data, folder, f"{Path(str(s['name'])).stem}_{name}_{r}",
                                          retarget=(r == 0 and name in ("huge", "crlf")))
                counts[v] = counts.get(v, 0) + 1
                if v not in ("typed", "parsed"):
                    bad.append((s["name"], name, v, detail))
    assert not bad, bad[:5]
    return counts


def test_synthetic_mocap_mutations(tmp_path: Path) -> None:
    counts = _check_corpus(_synthetic_seeds(), tmp_path, reps=2)
    assert counts.get("typed", 0) > 0 and counts.get("parsed", 0) > 0


@needs_data
def test_real_mocap_mutations(tmp_path: Path) -> None:
    seeds = [s for s in mocap_seeds(DATA) if str(s["name"]).startswith("real:")]
    assert {s["kind"] for s in seeds} == {"bvh", "asf", "amc"}
    counts = _check_corpus(seeds, tmp_path, reps=2, seed=1)
    assert sum(counts.values()) >= 100


@pytest.mark.fuzz
def test_long_mocap_fuzz(tmp_path: Path) -> None:
    # deselected by default (pyproject: -m "not fuzz"); `pytest -m fuzz` runs it
    n = int(os.environ.get("CASCADE_FUZZ_CASES", "200"))
    seeds = mocap_seeds(DATA) + (_synthetic_seeds() if DATA is not None else [])
    rng = random.Random(12345)
    for k in range(n * len(seeds)):
        s = seeds[k % len(seeds)]
        name, data = mutate(s["data"], rng)
        v, detail = mocap_verdict(s, data, tmp_path, f"c{k}", retarget=k % 7 == 0)
        assert v in ("typed", "parsed"), (s["name"], name, v, detail)


def test_crlf_parses_like_lf(tmp_path: Path) -> None:
    for s in _synthetic_seeds():
        assert mocap_verdict(s, MUTATIONS["crlf"](s["data"], random.Random(0)), tmp_path, f"crlf_{s['kind']}")[0] \
            == "parsed"


@pytest.mark.parametrize("value", ["1e300", "-1e300", "nan", "inf", "1e7"])
def test_absurd_bvh_value_names_file_and_line(tmp_path: Path, value: str) -> None:
    lines = SYNTH_BVH.decode().split("\n")
    i = next(k for k, line in enumerate(lines) if line.startswith("Frame Time")) + 2
    vals = lines[i].split()
    vals[4] = value
    lines[i] = " ".join(vals)
    p = tmp_path / "huge.bvh"
    p.write_text("\n".join(lines))
    with pytest.raises(MocapParseError) as e:
        mocap.load(p)
    assert e.value.line == i + 1 and "huge.bvh" in str(e.value)


def test_absurd_amc_value_names_file_and_line(tmp_path: Path) -> None:
    (tmp_path / "synth.asf").write_bytes(SYNTH_ASF)
    p = tmp_path / "synth_01.amc"
    p.write_bytes(SYNTH_AMC.replace(b"a 12 1 0", b"a 12 1e300 0"))
    with pytest.raises(MocapParseError) as e:
        mocap.load(p, tmp_path / "synth.asf")
    assert e.value.line is not None and "synth_01.amc" in str(e.value) and "1e+300" in str(e.value)


@FUZZ_SETTINGS
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                          st.integers(-10**9, 10**9)), min_size=15, max_size=15))
def test_bvh_frame_values_property(tmp_path_factory: pytest.TempPathFactory, values: list) -> None:
    """Any frame of numbers: a finite motion or MocapParseError, never NaN or another error."""
    lines = SYNTH_BVH.decode().split("\n")
    i = next(k for k, line in enumerate(lines) if line.startswith("Frame Time")) + 1
    lines[i] = " ".join(repr(float(v)) if isinstance(v, float) else str(v) for v in values)
    p = tmp_path_factory.mktemp("bvhprop") / "p.bvh"
    p.write_text("\n".join(lines))
    try:
        m = mocap.load(p, unit="cm")
    except MocapParseError as e:
        assert "p.bvh" in str(e)
        return
    assert np.isfinite(m.positions).all() and np.isfinite(m.rotations).all()


@FUZZ_SETTINGS
@given(st.binary(max_size=400))
def test_random_bytes_property(tmp_path_factory: pytest.TempPathFactory, blob: bytes) -> None:
    folder = tmp_path_factory.mktemp("blob")
    for s in _synthetic_seeds():
        assert mocap_verdict(s, blob, folder, "b")[0] in ("typed", "parsed")


@needs_data
def test_convert_stop_skip_and_strict_json(tmp_path: Path) -> None:
    seed = next(s for s in mocap_seeds(DATA) if s["kind"] == "bvh")["data"]  # a real clip that retargets
    lines = seed.split(b"\n")
    i = next(k for k, line in enumerate(lines) if line.startswith(b"Frame Time")) + 3
    vals = lines[i].split()
    vals[5] = b"1e300"
    src = tmp_path / "in"
    src.mkdir()
    (src / "good.bvh").write_bytes(seed)
    (src / "huge.bvh").write_bytes(b"\n".join(lines[:i] + [b" ".join(vals)] + lines[i + 1:]))
    out = tmp_path / "out"
    run = lambda *a: subprocess.run([sys.executable, "-m", "cascade_torch.mocap.convert", f"input={src}",  # noqa: E731
                                     f"output={out}", "jobs=1", *a], capture_output=True, text=True, timeout=300)
    r = run()  # default on_error=stop
    assert r.returncode == 2 and "huge.bvh" in r.stderr and "Traceback" not in r.stderr
    r = run("on_error=skip")
    assert r.returncode == 1 and "huge.bvh" in r.stderr
    last = r.stdout.strip().splitlines()[-1]
    assert finite_json(last) and json.loads(last)["failed"] == 1
    assert sorted(p.name for p in out.rglob("*.npz")) == ["good.npz"]
    assert np.isfinite(np.load(out / "good.npz")["q"]).all()


# ----------------------------------------------------------------------------- depth files
def _person_mm(h: int = 24, w: int = 32) -> np.ndarray:
    a = np.zeros((h, w), np.uint16)
    a[4:20, 10:20] = 2500
    return a


def _depth_files(folder: Path) -> dict:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / "d.png"), _person_mm())
    np.save(folder / "d.npy", _person_mm().astype(np.float32) / 1000)
    np.savez(folder / "d.npz", depth=_person_mm())
    return {p.suffix: p.read_bytes() for p in sorted(folder.iterdir())}


def _depth_ok_or_typed(path: Path) -> str:
    try:
        f = read_depth(path)
    except DepthFileError as e:
        assert path.name in str(e)
        return "typed"
    d = f.depth
    assert d.dtype == np.float32 and d.ndim == 3 and 0 not in d.shape
    assert np.isfinite(d).all() and ((d == BACKGROUND) | ((d > 0) & (d < 1000))).all()
    return "parsed"


def test_depth_file_mutations(tmp_path: Path, capfd: pytest.CaptureFixture) -> None:
    seeds = _depth_files(tmp_path / "seeds")
    rng = random.Random(3)
    for suffix, data in seeds.items():
        for name in ("truncate", "empty", "random_bytes", "flip", "non_utf8"):
            for r in range(3):
                _, bad = mutate(data, rng, name)
                p = tmp_path / f"{name}{r}{suffix}"
                p.write_bytes(bad)
                _depth_ok_or_typed(p)
    assert "libpng" not in capfd.readouterr().err  # decoder messages go into our errors, not the terminal


def test_depth_values_empty_nan_and_centimetres(tmp_path: Path) -> None:
    np.save(tmp_path / "empty.npy", np.zeros((0, 24, 32), np.float32))
    with pytest.raises(DepthFileError, match="no frames"):
        read_depth(tmp_path / "empty.npy")
    d = _person_mm().astype(np.float32) / 1000
    d[5, 12] = np.nan
    np.save(tmp_path / "nan.npy", d)
    f = read_depth(tmp_path / "nan.npy")
    assert np.isfinite(f.depth).all() and any("NaN" in n for n in f.notes)
    np.save(tmp_path / "cm.npy", _person_mm().astype(np.float32) / 10)  # 250 = centimetres
    with pytest.raises(DepthFileError, match="centimetres"):
        read_depth(tmp_path / "cm.npy")
    assert np.allclose(read_depth(tmp_path / "cm.npy", units="cm").depth[0, 5, 12], 2.5)


@FUZZ_SETTINGS
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=12, max_size=12))
def test_depth_array_values_property(tmp_path_factory: pytest.TempPathFactory, values: list) -> None:
    p = tmp_path_factory.mktemp("depth") / "v.npy"
    np.save(p, np.asarray(values, np.float32).reshape(3, 4))
    _depth_ok_or_typed(p)


# ----------------------------------------------------------------------------- model files
@pytest.fixture(scope="module")
def small_model(tmp_path_factory: pytest.TempPathFactory):
    from cascade_torch.testing.synthetic import synthetic_model

    m = synthetic_model(root_stages=1, torso_stages=1, limb_stages=1, n_trees=2, max_depth=4, n_features=16,
                        n_samples=200)
    path = tmp_path_factory.mktemp("model") / "model.safetensors"
    m.save(path)
    return m, path


def _data_start(b: bytes) -> int:
    return 8 + struct.unpack("<Q", b[:8])[0]


def test_model_file_damage_is_detected(small_model, tmp_path: Path) -> None:
    m, path = small_model
    good = path.read_bytes()
    start = _data_start(good)
    rng = random.Random(7)
    for k in range(20):
        p = tmp_path / f"flip{k}.safetensors"
        p.write_bytes(flip_bytes(good, rng, start=start, n=rng.choice([1, 8, 64])))
        with pytest.raises(CheckpointError, match="damaged"):
            CascadedPoseRegressor.load(p)
    for k in range(10):
        p = tmp_path / f"trunc{k}.safetensors"
        p.write_bytes(good[: rng.randrange(0, len(good))])
        with pytest.raises(CheckpointError):
            CascadedPoseRegressor.load(p)
    for k in range(10):  # anywhere, header included: refused, or content unchanged
        p = tmp_path / f"any{k}.safetensors"
        p.write_bytes(flip_bytes(good, rng, n=4))
        try:
            m2 = CascadedPoseRegressor.load(p)
        except CheckpointError:
            continue
        assert all(torch.equal(a, b) for a, b in zip(m.tensors().values(), m2.tensors().values()))


def test_model_file_without_checksum_still_loads_and_predicts(small_model, tmp_path: Path) -> None:
    from safetensors.torch import save_file

    m, _ = small_model
    old = tmp_path / "old.safetensors"
    save_file(m.tensors(), str(old), metadata={"cascade_torch": json.dumps(m.header())})  # a file of before
    m2 = CascadedPoseRegressor.load(old)
    depth = torch.full((1, m.height, m.width), BACKGROUND)
    depth[:, 150:300, 230:280] = 2.5
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(m(depth), m2(depth)))


def test_model_file_is_deterministic(small_model, tmp_path: Path) -> None:
    m, path = small_model
    m.save(tmp_path / "again.safetensors")
    assert (tmp_path / "again.safetensors").read_bytes() == path.read_bytes()


def test_eager_model_checks_bones(small_model) -> None:
    m, _ = small_model
    depth = torch.full((1, m.height, m.width), BACKGROUND)
    with pytest.raises(ValueError, match="bones must be finite"):
        m(depth, torch.full((24,), float("nan")))
    with pytest.raises(ValueError, match="bones must have shape"):
        m(depth, torch.ones(3))


# ----------------------------------------------------------------------------- checkpoints
def _ckpt(tmp_path: Path, model: CascadedPoseRegressor) -> Path:
    ckpt = {"format": CHECKPOINT_FORMAT, "stages_done": 1, "module": {"tensors": model.tensors(), "epoch": 3},
            "trainer": {"history": [{"loss": 0.5, "group": "root"}], "fit_time_s": 1.25}, "config": "seed: 1\n"}
    path = tmp_path / "last.ckpt"
    save_checkpoint(ckpt, path)
    return path


def test_checkpoint_damage_is_detected(small_model, tmp_path: Path) -> None:
    path = _ckpt(tmp_path, small_model[0])
    good = path.read_bytes()
    ref = load_checkpoint(path)
    data = [r for r in zip_record_spans(good) if "/data/" in r[0] and r[2] > r[1]]
    rng = random.Random(11)
    for k in range(20):
        _, start, end = rng.choice(data)  # inside the tensor bytes of a record
        p = tmp_path / f"flip{k}.ckpt"
        p.write_bytes(flip_bytes(good, rng, start=start, end=end, n=rng.choice([1, 64])))
        with pytest.raises(CheckpointError, match="damaged"):
            load_checkpoint(p)
    for k in range(10):
        p = tmp_path / f"trunc{k}.ckpt"
        p.write_bytes(good[: rng.randrange(0, len(good))])
        with pytest.raises(CheckpointError):
            load_checkpoint(p)
    for k in range(10):
        p = tmp_path / f"any{k}.ckpt"
        p.write_bytes(flip_bytes(good, rng, n=4))
        try:
            got = load_checkpoint(p)
        except CheckpointError:
            continue
        assert all(torch.equal(a, b) for a, b in zip(ref["module"]["tensors"].values(),
                                                      got["module"]["tensors"].values()))


def test_checkpoint_without_checksum_still_loads(small_model, tmp_path: Path) -> None:
    from cascade_torch.io.atomic import atomic_torch_save

    atomic_torch_save({"format": CHECKPOINT_FORMAT, "module": {"x": torch.ones(3)}}, tmp_path / "old.ckpt")
    assert torch.equal(load_checkpoint(tmp_path / "old.ckpt")["module"]["x"], torch.ones(3))


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04" + b"\0" * 100, b"not a checkpoint at all\n",
                                     b"\x08\x00\x00\x00\x00\x00\x00\x00{\"a\":1}xx"])
def test_export_cli_bad_checkpoints_one_line(tmp_path: Path, capsys: pytest.CaptureFixture, content: bytes) -> None:
    from cascade_torch.cli.export import main

    for name in ("last.ckpt", "model.safetensors"):
        p = tmp_path / name
        p.write_bytes(content)
        assert main([f"checkpoint={p}", f"out={tmp_path / 'o.ts'}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and "header too large" not in err[0]


def test_export_cli_truncated_trainer_checkpoint(small_model, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from cascade_torch.cli.export import main

    good = _ckpt(tmp_path, small_model[0]).read_bytes()
    p = tmp_path / "t.ckpt"
    p.write_bytes(good[:1000])
    assert main([f"checkpoint={p}", f"out={tmp_path / 'o.ts'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "truncated" in err[0]


# ----------------------------------------------------------------------------- exported files
@pytest.fixture(scope="module")
def exported(small_model, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cascade_torch.runtime.export import export

    out = tmp_path_factory.mktemp("ts") / "m.ts"
    export(small_model[1], out, check=False, log=lambda s: None)
    return out


def test_exported_file_damage_is_detected(exported: Path, tmp_path: Path) -> None:
    from cascade_torch.runtime.export import ExportError, verify_archive

    assert verify_archive(exported) is True
    good = exported.read_bytes()
    rng = random.Random(5)
    records = [r for r in zip_record_spans(good) if not r[0].endswith("integrity.json") and r[2] > r[1]]
    for k in range(20):
        _, start, end = rng.choice(records)
        p = tmp_path / f"flip{k}.ts"
        p.write_bytes(flip_bytes(good, rng, start=start, end=end, n=rng.choice([1, 64])))
        with pytest.raises(ExportError, match="damaged"):
            verify_archive(p)
    for k in range(5):
        p = tmp_path / f"trunc{k}.ts"
        p.write_bytes(good[: rng.randrange(1, len(good))])
        try:
            verify_archive(p)
        except ExportError:
            continue
        raise AssertionError("a truncated archive passed")


def test_exported_model_checks_its_inputs(exported: Path) -> None:
    m = torch.jit.load(str(exported))
    meta = json.loads(zipfile.ZipFile(exported).read(
        next(n for n in zipfile.ZipFile(exported).namelist() if n.endswith("extra/meta.json"))))
    h, w = meta["camera"]["height"], meta["camera"]["width"]
    d = torch.full((1, h, w), BACKGROUND)
    d[:, 150:300, 230:280] = 2.5
    m(d)
    cases = [((d, torch.full((24,), float("nan"))), "bones must be finite"),
             ((d, torch.ones(5)), "bones must have shape"),
             ((d, None, torch.full((1, 38), float("inf"))), "q_init must be finite"),
             ((d, None, torch.zeros(2, 38)), "q_init must have shape"),
             (((d * 1000).to(torch.int32),), "depth must be a floating-point")]
    for args, msg in cases:
        with pytest.raises(Exception, match=msg):
            m(*args)


def test_infer_and_bench_refuse_damaged_export(exported: Path, tmp_path: Path, capsys: pytest.CaptureFixture
                                               ) -> None:
    from cascade_torch.cli import bench, infer

    good = exported.read_bytes()
    _, start, end = max(zip_record_spans(good), key=lambda r: r[2] - r[1])
    bad = tmp_path / "bad.ts"
    bad.write_bytes(flip_bytes(good, random.Random(0), start=start, end=end))
    np.save(tmp_path / "f.npy", np.full((424, 512), 100.0, np.float32))
    assert infer.main([f"model={bad}", f"input={tmp_path / 'f.npy'}", f"out={tmp_path / 'o'}"]) == 2
    assert "damaged" in capsys.readouterr().err
    assert bench.main([f"model={bad}", "seconds=0.1"]) == 2
    assert "damaged" in capsys.readouterr().err
    empty = tmp_path / "empty.npy"
    np.save(empty, np.zeros((0, 424, 512), np.float32))
    assert infer.main([f"model={exported}", f"input={empty}", f"out={tmp_path / 'o2'}"]) == 2
    assert "no frames" in capsys.readouterr().err


# ----------------------------------------------------------------------------- datasets
H, W = 24, 32
CAM = {"width": W, "height": H, "fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "near": 0.5, "far": 4.5}


def _dataset(path: Path, B: int = 8) -> Path:
    g = torch.Generator().manual_seed(0)
    with DatasetWriter(path, CAM) as w:
        for i in range(2):
            d = torch.full((B, H, W), BACKGROUND)
            d[:, 5:15, 8:20] = 1.0 + 3.0 * torch.rand(B, 10, 12, generator=g)
            lab = (d < BACKGROUND).to(torch.uint8) * 3
            w.add(d, lab, torch.randn(B, 38, generator=g), torch.rand(B, 24, generator=g),
                  torch.randn(B, 24, 3, generator=g), torch.arange(B, dtype=torch.int32) % 3,
                  torch.arange(B, dtype=torch.int32) + i * B, torch.zeros(B, dtype=torch.int32))
        w.finish(["a", "b", "c"], (0.5, 0.25, 0.25), seed=1, manifest_extra={"created": "x"})
    return path


def test_dataset_damage_is_detected(tmp_path: Path) -> None:
    import shutil

    good = _dataset(tmp_path / "good")
    DepthDataset(good, "all", verify="full")
    rng = random.Random(2)
    names = ["depth.u16", "labels.u8", "mask.u8", "q.npy", "bbox.npy", "value_offsets.npy"]
    for k in range(18):
        ds = tmp_path / f"d{k}"
        shutil.copytree(good, ds)
        f = ds / names[k % len(names)]
        b = f.read_bytes()
        f.write_bytes(b[: rng.randrange(0, len(b))] if k % 3 == 2 else flip_bytes(b, rng, n=rng.choice([1, 64])))
        for level in ("quick", "full"):
            with pytest.raises(DatasetError, match="damaged|truncated|cannot be read"):
                DepthDataset(ds, "all", verify=level)


def test_old_dataset_without_checksums_opens(tmp_path: Path) -> None:
    ds = _dataset(tmp_path / "old")
    m = json.loads((ds / "manifest.json").read_text())
    del m["files"]
    (ds / "manifest.json").write_text(json.dumps(m))
    assert len(DepthDataset(ds, "all", verify="full")) == 16


def test_damaged_cache_is_rebuilt_and_damaged_data_path_refused(tmp_path: Path) -> None:
    from cascade_torch.training.datamodule import DepthDataModule

    dm = DepthDataModule({"name": "x"}, cache_dir=tmp_path / "cache")
    _dataset(dm.path)
    assert dm._verified()
    dm2 = DepthDataModule({"name": "x"}, cache_dir=tmp_path / "cache")
    f = dm2.path / "depth.u16"
    f.write_bytes(flip_bytes(f.read_bytes(), random.Random(0), n=64))
    assert not dm2._verified() and not dm2.path.exists() and dm2.rebuilt_damaged  # prepare_data builds it again
    given = _dataset(tmp_path / "mine")
    (given / "q.npy").write_bytes((given / "q.npy").read_bytes()[:-10])
    with pytest.raises(DatasetError, match="data.path"):
        DepthDataModule({"name": "x", "path": str(given)}).prepare_data()


# ----------------------------------------------------------------------------- leftovers
def test_stale_temporaries_of_dead_processes_are_cleaned(tmp_path: Path) -> None:
    from cascade_torch.io.atomic import atomic_write_bytes

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    dead, alive = p.pid, os.getpid()
    (tmp_path / f".last.ckpt.{dead}.tmp").write_bytes(b"x")
    (tmp_path / f".other.{dead}.tmp").write_bytes(b"x")
    (tmp_path / f".last.ckpt.{alive}.tmp.keep").write_bytes(b"x")
    (tmp_path / f"ds.partial-{dead}").mkdir()
    (tmp_path / f"ds.partial-{alive}").mkdir()
    atomic_write_bytes(tmp_path / "last.ckpt", b"new")  # the next writer of a file removes its dead leftovers
    assert not (tmp_path / f".last.ckpt.{dead}.tmp").exists() and (tmp_path / f".other.{dead}.tmp").exists()
    removed = {q.name for q in clean_stale(tmp_path)}
    assert removed == {f".other.{dead}.tmp", f"ds.partial-{dead}"}
    assert (tmp_path / f"ds.partial-{alive}").exists()


def test_resume_logs_each_stage_once(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    from cascade_torch.training.loggers import TensorBoardLogger

    first = TensorBoardLogger(tmp_path)
    for step in (1, 2, 3):  # stage 3 logged, then the process was killed before its checkpoint
        first.log_metrics({"train": {"loss": float(step)}}, step=step)
    first.finalize()
    resumed = TensorBoardLogger(tmp_path)
    resumed.set_purge_step(3)  # the checkpoint holds 2 stages
    resumed.log_metrics({"train": {"loss": 30.0}}, step=3)
    resumed.finalize()
    seen = []
    for f in sorted((tmp_path / "tensorboard").glob("events.out.tfevents.*")):
        for ev in EventFileLoader(str(f)).Load():
            seen += [(ev.step, v.tag) for v in ev.summary.value]
    assert sorted(seen) == [(1, "train/loss"), (2, "train/loss"), (3, "train/loss")]
