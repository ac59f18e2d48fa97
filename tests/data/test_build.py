"""Tests of the dataset builder: frame selection, placement, mocap sources, the CLI end to end."""

import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from cascade_torch.skeleton.body import BodyModel, BodySampler
from cascade_torch.camera.pinhole import Camera
from cascade_torch.data import DatasetWriter, DepthDataset, MocapFolderSource, ProceduralSource, make_source
from cascade_torch.data import build as B
from cascade_torch.data.procedural import body_bounds
from cascade_torch.data.sources import shared_data_dir
from cascade_torch.skeleton.definition import Skeleton, mirror_pose

REPO = Path(__file__).resolve().parents[2]
CONF = str(REPO / "conf")
SHARED = shared_data_dir()
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason=f"shared mocap folder {SHARED} is absent "
                                  f"(set CASCADE_MOCAP_DIR or provide <repo>/../shared/data)")

COMMON = ["camera=half_res", "data.max_frames=20", "data.batch_size=8", "data.workers=0"]
TINY = ["+data=procedural", "data.source.n_clips=3", "data.source.frames_per_clip=40"] + COMMON


def _cfg(overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("build", overrides=overrides)


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(path.rglob("*")):
        if f.is_file() and f.suffix not in (".yaml", ".log", ".json"):
            h.update(f.read_bytes())
    return h.hexdigest()


def test_select_frames_greedy():
    x = torch.tensor([0.0, 0.01, 0.02, 0.06, 0.07, 0.2, 0.2, 0.26])
    P = torch.zeros(8, 3, 3)
    P[:, 1, 0] = x  # one joint moves along x
    assert B.select_frames(P, 0.05).tolist() == [0, 3, 5, 7]
    assert B.select_frames(P, 0.0).tolist() == list(range(8))
    assert B.select_frames(P[:0], 0.05).tolist() == []


def test_place_whole_body_in_view_feet_on_floor():
    sk = Skeleton.default()
    body = BodyModel(sk)
    cam = Camera.kinect_v2()
    g = torch.Generator().manual_seed(0)
    src = ProceduralSource(2, 60, seed=2)
    q = torch.cat([src.load(k).q for k in range(2)])
    bones = BodySampler().sample(q.shape[0], generator=g)
    h = torch.zeros(q.shape[0], dtype=torch.float64)
    h[::7] = 0.2
    out = B.place(q, h, bones, body, cam, g, distance=(1.5, 4.0), yaw_deg=(-45, 45), camera_height=(0.8, 1.1))
    assert torch.allclose(out[:, 6:], q[:, 6:].double()) and torch.allclose(out[:, [3, 5]], q[:, [3, 5]].double())
    assert (out[:, 4].abs() <= math.radians(45) + 1e-9).all()
    lo, hi, foot = body_bounds(body, out, bones.double())
    cam_h = foot + h  # the floor is the plane y = camera height
    assert ((cam_h > 0.8 - 1e-9) & (cam_h < 1.1 + 1e-9)).all()
    assert (out[:, 2] >= 1.5).all() and (out[:, 2] <= 4.45).all()
    # Every corner of the surface's bounding box projects inside the image (with the margin).
    corners = torch.stack([torch.stack([lo[:, 0] if i & 1 else hi[:, 0], lo[:, 1] if i & 2 else hi[:, 1],
                                        lo[:, 2] if i & 4 else hi[:, 2]], -1) for i in range(8)], 1)
    uv, z = cam.project(corners.float())
    assert (z > cam.near).all()
    assert (uv[..., 0] >= 1.9).all() and (uv[..., 0] <= cam.width - 1 - 1.9).all()
    assert (uv[..., 1] >= 1.9).all() and (uv[..., 1] <= cam.height - 1 - 1.9).all()
    # Lateral offsets and distances actually vary.
    assert out[:, 0].std() > 0.1 and out[:, 2].std() > 0.2


def test_heights_above_floor_keeps_jumps():
    sk = Skeleton.default()
    body = BodyModel(sk)
    clip = ProceduralSource(1, 30, seed=0).load(0)
    clip.q[10:15, 1] -= 0.3  # lift the root: the body jumps
    h = B.heights_above_floor(clip, body)
    assert torch.allclose(h[10:15], torch.full((5,), 0.3, dtype=torch.float64) + h[[9]], atol=0.05)
    clip.floor_y = None  # estimated from the feet instead
    h2 = B.heights_above_floor(clip, body)
    assert (h2 >= 0).all() and (h2[10:15] > 0.2).all()


def test_mocap_source_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "missing")):
        MocapFolderSource([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no motion clips"):
        MocapFolderSource(["empty"], root=tmp_path)
    with pytest.raises(ValueError, match="kind"):
        make_source({"kind": "video"})
    cfg = _cfg(COMMON + ["+data=cmu", f"data.source.root={tmp_path}", "data.source.paths=[empty]",
                           f"data.output={tmp_path / 'out'}"])
    with pytest.raises(ValueError, match="empty"):
        B.build(cfg)
    assert not (tmp_path / "out").exists()


def test_converted_npz_clips(tmp_path):
    sk = Skeleton.default()
    q = ProceduralSource(1, 20, seed=0).load(0).q.numpy()
    (tmp_path / "sub").mkdir()
    np.savez(tmp_path / "sub" / "a.npz", q=q, fps=np.float32(30), bones=sk.default_bones().numpy())
    np.savez(tmp_path / "b.npz", q=q, fps=np.float32(120), bones=sk.default_bones().numpy())
    src = MocapFolderSource(["."], root=tmp_path)
    assert src.ids == ["b.npz", "sub/a.npz"]
    clip = src.load(1)
    assert torch.equal(clip.q, torch.as_tensor(q)) and clip.bones.shape == (24,) and clip.floor_y is None
    with pytest.raises(ValueError, match="120"):
        src.load(0)


def test_missing_data_group_is_a_clear_error(tmp_path):
    with pytest.raises(B.BuildConfigError, match=r"\+data=NAME"):
        B.build(_cfg([]))
    with pytest.raises(B.BuildConfigError, match="data.views_per_pose"):
        B.build(_cfg(TINY + ["data.views_per_pose=0", f"data.output={tmp_path / 'o'}"]))


def test_build_deterministic_and_readable(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    ra = B.build(_cfg(TINY + [f"data.output={a}", "seed=3", "data.views_per_pose=2"]))
    rb = B.build(_cfg(TINY + [f"data.output={b}", "seed=3", "data.views_per_pose=2"]))
    rc = B.build(_cfg(TINY + [f"data.output={c}", "seed=4", "data.views_per_pose=2"]))
    assert ra["frames"] == rb["frames"] == 20 and ra["bytes_per_frame"] <= 65536
    assert _digest(a) == _digest(b) and _digest(a) != _digest(c)
    ds = DepthDataset(a, split="all")
    assert len(ds) == 20 and tuple(ds[0]["depth"].shape) == (212, 256)
    # Two views of each pose: same joint angles, different placement and body.
    assert torch.equal(ds.q[0, 6:], ds.q[1, 6:]) and not torch.equal(ds.bones[0], ds.bones[1])
    # Stored joints are the kinematics of the stored q and bones.
    sk = Skeleton.default()
    J = sk.joints(ds.q.double(), ds.bones.double())
    assert (J - ds.joints.double()).abs().max() < 1e-5
    assert ra["frames_touching_border"] == 0


def test_interrupted_build_leaves_nothing(tmp_path, monkeypatch):
    out = tmp_path / "ds"
    calls = {"n": 0}
    original = DatasetWriter.add_encoded

    def failing(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("simulated Ctrl-C half way")
        return original(self, *a, **k)

    monkeypatch.setattr(DatasetWriter, "add_encoded", failing)
    with pytest.raises(KeyboardInterrupt):
        B.build(_cfg(TINY + [f"data.output={out}"]))
    assert calls["n"] == 2
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError):
        DepthDataset(out)


def test_cli_end_to_end(tmp_path):
    out = tmp_path / "ds"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "cascade_torch.data.build", *TINY, "data.max_frames=12",
                        f"data.output={out}", f"hydra.run.dir={tmp_path / 'run'}", "seed=1"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(summary) >= {"frames", "clips", "bytes_per_frame", "frames_per_second", "path"}
    assert summary["frames"] == 12 and Path(summary["path"]) == out.resolve()
    ds = DepthDataset(out, split="all")
    assert len(ds) == 12
    assert "build" in r.stderr  # the progress bar is on stderr


@needs_shared
def test_shared_mocap_build(tmp_path):
    src = MocapFolderSource(["cmu_bvh"])
    assert len(src) == 3 and all(i.startswith("cmu_bvh/") for i in src.ids)
    r = B.build(_cfg(COMMON + ["+data=shared_mocap", "data.max_frames=16", f"data.output={tmp_path / 'm'}"]))
    assert r["frames"] == 16
    ds = DepthDataset(tmp_path / "m", split="all")
    assert all(c.split("/")[0] in ("cmu", "cmu_bvh", "bandai1") for c in ds.clip_ids)
    assert (ds.batch(np.arange(16))["labels"] > 0).any((1, 2)).all()


def test_bad_clip_stops_or_is_skipped(tmp_path):
    """data.on_error: stop (default) names the clip; skip leaves it out; never a NaN pose."""
    from cascade_torch.testing.fuzz import SYNTH_BVH

    (tmp_path / "clips").mkdir()
    (tmp_path / "clips" / "huge.bvh").write_bytes(SYNTH_BVH.replace(b"2 100 0 10", b"2 1e300 0 10"))
    base = COMMON + ["+data=cmu", f"data.source.root={tmp_path}", "data.source.paths=[clips]",
                     f"data.output={tmp_path / 'out'}"]
    with pytest.raises(B.BuildClipError, match="huge.bvh"):
        B.build(_cfg(base))
    with pytest.raises(ValueError, match="no frames"):  # the only clip was skipped
        B.build(_cfg(base + ["data.on_error=skip"]))
    with pytest.raises(B.BuildConfigError, match="on_error"):
        B.build(_cfg(base + ["data.on_error=maybe"]))
    assert not (tmp_path / "out").exists()


def test_room_scene_surrounds_the_person_and_keeps_labels(tmp_path):
    a, b = tmp_path / "plain", tmp_path / "room"
    B.build(_cfg(TINY + [f"data.output={a}", "seed=3"]))
    B.build(_cfg(TINY + [f"data.output={b}", "seed=3", "data.scene=room"]))
    pa, pb = DepthDataset(a, split="all"), DepthDataset(b, split="all")
    assert len(pa) == len(pb) == 20 and torch.equal(pa.q, pb.q) and torch.equal(pa.bones, pb.bones)
    xa, xb = pa.batch(np.arange(20)), pb.batch(np.arange(20))
    person = xb["labels"] > 0
    # the room fills most of the image, the person's labelled pixels read the person's depth
    assert float((xb["depth"] < 50).float().mean()) > 0.5 and float((xa["depth"] < 50).float().mean()) < 0.2
    assert torch.equal(xb["depth"][person], xa["depth"][person])
    # labels are the person's, except where the room is nearer (a sole below the floor)
    assert int((xa["labels"] > 0).sum() - person.sum()) <= 0.01 * int((xa["labels"] > 0).sum())
    with pytest.raises(B.BuildConfigError, match="scene"):
        B.build(_cfg(TINY + [f"data.output={tmp_path / 'x'}", "data.scene=garden"]))


def test_calibration_frames_keep_the_frames_bytes_and_show_each_body_in_a_t_pose(tmp_path):
    on, off = tmp_path / "on", tmp_path / "off"
    B.build(_cfg(TINY + [f"data.output={on}", "seed=3"]))
    B.build(_cfg(TINY + [f"data.output={off}", "seed=3", "data.calibration=false"]))
    frames = sorted(f.name for f in off.iterdir() if f.suffix not in (".yaml", ".json"))
    for name in frames:  # the frames' files are the same bytes with or without calibration
        assert (on / name).read_bytes() == (off / name).read_bytes(), name
    assert not DepthDataset(off, split="all").has_calibration
    ds = DepthDataset(on, split="all", verify="full")
    assert ds.has_calibration and torch.equal(ds.bodies, torch.arange(len(ds)))
    cal = ds.calibration_batch(ds.bodies)
    q, tq = ds.q.double(), cal["q"].double()
    sk = Skeleton.default()
    body = BodyModel(sk)
    # the arms are sideways (T-pose within the jitter), the heading faces the camera within 15 deg
    t = sk.t_pose().double()
    assert (tq[:, 6:] - t[6:]).abs().max() <= math.radians(3.0) + 1e-6
    assert tq[:, 4].abs().max() <= math.radians(15.0) + 1e-6
    # the same floor (camera height) and at least the frame's depth
    foot_frame = body_bounds(body, q, ds.bones.double())[2]
    foot_t = body_bounds(body, tq, ds.bones.double())[2]
    assert (tq[:, 2] >= q[:, 2] - 1e-5).all()
    # the T-pose's soles stand on the floor; the frame's lowest point is on or above it
    assert (foot_frame <= foot_t + 1e-4).all()
    # the whole T-pose is in view, and it is the frame's body that was rendered
    d = cal["depth"] < 100
    assert d.flatten(1).any(1).all()
    assert not (d[:, 0].any() or d[:, -1].any() or d[:, :, 0].any() or d[:, :, -1].any())
    from cascade_torch.render.raster import render

    again = render(cal["q"][:2], ds.bones[:2], ds.camera)[0]
    assert torch.allclose(torch.where(again < 65.5, torch.round(again * 1000) / 1000, again), cal["depth"][:2],
                          atol=1e-5)


def test_truncated_views_cut_some_frames_and_keep_the_rest(tmp_path):
    a, b = tmp_path / "plain", tmp_path / "cut"
    B.build(_cfg(TINY + [f"data.output={a}", "seed=3"]))
    B.build(_cfg(TINY + [f"data.output={b}", "seed=3", "data.truncate=0.5"]))
    pa, pb = DepthDataset(a, split="all"), DepthDataset(b, split="all")
    assert torch.equal(pa.q, pb.q) and torch.equal(pa.bones, pb.bones) and torch.equal(pa.joints, pb.joints)
    xa, xb = pa.batch(np.arange(20)), pb.batch(np.arange(20))
    kept = xb["depth"] < 50
    # a truncated frame only loses pixels; the pixels it keeps are the whole view's
    assert torch.equal(xb["depth"][kept], xa["depth"][kept])
    assert torch.equal((xb["labels"] > 0), kept & (xa["labels"] > 0))
    lost = ((xa["depth"] < 50) & ~kept).flatten(1).any(1)
    assert 3 <= int(lost.sum()) <= 17
    with pytest.raises(B.BuildConfigError, match="truncate"):
        B.build(_cfg(TINY + [f"data.output={tmp_path / 'x'}", "data.truncate=1.5"]))


def test_mirrored_frames_show_the_pose_reflected_and_spread_evenly(tmp_path):
    assert B.mirrored_frames(6, 0.5).tolist() == [False, True] * 3
    assert not B.mirrored_frames(5, None).any() and B.mirrored_frames(5, 1.0).all()
    a, b = tmp_path / "plain", tmp_path / "mirrored"
    B.build(_cfg(TINY + [f"data.output={a}", "seed=3", "data.views_per_pose=2"]))
    B.build(_cfg(TINY + [f"data.output={b}", "seed=3", "data.views_per_pose=2", "data.mirror=0.5"]))
    pa, pb = DepthDataset(a, split="all"), DepthDataset(b, split="all")
    # every pose's second view is its mirror image; the first views are the same frames
    assert torch.equal(pa.q[0::2], pb.q[0::2]) and torch.equal(pa.bones, pb.bones)
    assert torch.equal(pb.q[1::2, 6:], mirror_pose(pa.q[1::2])[:, 6:])
    sk = Skeleton.default()
    assert (sk.joints(pb.q.double(), pb.bones.double()) - pb.joints.double()).abs().max() < 1e-5
    with pytest.raises(B.BuildConfigError, match="mirror"):
        B.build(_cfg(TINY + [f"data.output={tmp_path / 'x'}", "data.mirror=2"]))
