"""Tests of cascade_torch.mocap.motion (rotations, Motion, resampling) and of mocap.load over all shared clips."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from cascade_torch import mocap
from cascade_torch.mocap import MocapParseError, Motion
from cascade_torch.mocap.motion import (
    SOURCE_TO_CAMERA,
    axis_rotation,
    euler_matrix,
    matrix_to_quaternion,
    quaternion_to_matrix,
    slerp,
    to_camera,
)

DATA = mocap.default_data_dir()
needs_data = pytest.mark.skipif(
    DATA is None, reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data"
)


def _random_rotations(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return quaternion_to_matrix(q)


# ----------------------------------------------------------------------------- rotations


def test_axis_rotation_right_handed() -> None:
    np.testing.assert_allclose(axis_rotation("z", np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(axis_rotation("x", np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(axis_rotation("Y", np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    with pytest.raises(ValueError, match="'x', 'y' or 'z'"):
        axis_rotation("w", 0.0)


def test_euler_matrix_is_listed_product() -> None:
    a = np.random.default_rng(1).uniform(-3, 3, size=(5, 3))
    R = euler_matrix(a, "ZXY")
    ref = np.stack([axis_rotation("z", t[0]) @ axis_rotation("x", t[1]) @ axis_rotation("y", t[2]) for t in a])
    np.testing.assert_allclose(R, ref, atol=1e-14)
    np.testing.assert_allclose(euler_matrix(np.zeros((2, 0)), ""), np.broadcast_to(np.eye(3), (2, 3, 3)))


def test_quaternion_round_trip_including_half_turns() -> None:
    R = np.concatenate([_random_rotations(500), np.stack([axis_rotation(a, np.pi) for a in "xyz"])])
    q = matrix_to_quaternion(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)


def test_slerp_constant_axis() -> None:
    q0 = matrix_to_quaternion(np.eye(3))
    q1 = matrix_to_quaternion(axis_rotation("z", 2.0))
    for w in (0.0, 0.25, 0.5, 1.0):
        np.testing.assert_allclose(quaternion_to_matrix(slerp(q0, q1, w)), axis_rotation("z", 2.0 * w), atol=1e-12)
    # shorter arc: -q1 is the same rotation
    np.testing.assert_allclose(quaternion_to_matrix(slerp(q0, -q1, 0.5)), axis_rotation("z", 1.0), atol=1e-12)


def test_camera_conversion_is_a_rotation_keeping_the_chain() -> None:
    assert np.linalg.det(SOURCE_TO_CAMERA) == pytest.approx(1.0)
    R = _random_rotations(4, seed=2)[None]  # (1, 4, 3, 3)
    off = np.random.default_rng(3).normal(size=(4, 3))
    pos = np.zeros((1, 4, 3))
    for k in range(1, 4):
        pos[0, k] = pos[0, k - 1] + R[0, k - 1] @ off[k]
    p, r, o = to_camera(pos, R, off)
    for k in range(1, 4):
        np.testing.assert_allclose(p[0, k], p[0, k - 1] + r[0, k - 1] @ o[k], atol=1e-12)
    np.testing.assert_allclose(p[0, :, 1], -pos[0, :, 1])  # Y-up becomes y-down


# ----------------------------------------------------------------------------- Motion


def _spinning_chain(T: int = 121, fps: float = 120.0, omega: float = 3.0) -> Motion:
    """Root fixed, one bone of 0.5 m along x spinning about y at omega rad/s, plus its tip."""
    t = np.arange(T) / fps
    R = axis_rotation("y", omega * t)  # (T, 3, 3)
    rot = np.stack([np.broadcast_to(np.eye(3), (T, 3, 3)), R, R], axis=1)
    off = np.array([[0, 0, 0], [0, 0, 0], [0.5, 0, 0]], dtype=float)
    pos = np.zeros((T, 3, 3))
    pos[:, 0] = t[:, None] * [0.1, 0, 0]  # root drifting along x
    pos[:, 1] = pos[:, 0]
    pos[:, 2] = pos[:, 1] + R @ off[2]
    return Motion(fps, ["root", "bone", "bone_end"], [-1, 0, 1], pos, rot, off, end_sites=[2], source="synthetic")


def test_motion_validation() -> None:
    m = _spinning_chain()
    with pytest.raises(ValueError, match="parents"):
        Motion(30.0, ["a", "b"], [-1, 1], m.positions[:, :2], m.rotations[:, :2], m.offsets[:2])
    with pytest.raises(ValueError, match="rotations has shape"):
        Motion(30.0, m.joint_names, m.parents, m.positions, m.rotations[:-1], m.offsets)
    with pytest.raises(ValueError, match="fps"):
        Motion(0.0, m.joint_names, m.parents, m.positions, m.rotations, m.offsets)


def test_slicing_and_counts() -> None:
    m = _spinning_chain()
    assert m.num_frames == len(m) == 121 and m.num_joints == 3
    assert m.duration == pytest.approx(1.0)
    part = m[10:20]
    assert part.num_frames == 10 and part.fps == m.fps
    np.testing.assert_array_equal(part.positions, m.positions[10:20])
    assert m[-1].num_frames == 1
    np.testing.assert_array_equal(m[-1].rotations[0], m.rotations[-1])
    with pytest.raises(IndexError):
        m[121]
    assert m.joint_index("bone_end") == 2
    with pytest.raises(KeyError, match="no joint"):
        m.joint_index("nope")


def test_resample_integer_ratio_picks_frames() -> None:
    m = _spinning_chain(T=121)
    r = m.resample(30.0)
    assert r.fps == 30.0 and r.num_frames == 31  # floor(120 / 4) + 1
    np.testing.assert_array_equal(r.positions, m.positions[::4])
    np.testing.assert_array_equal(r.rotations, m.rotations[::4])
    assert m.resample(120.0).num_frames == 121


def test_resample_non_integer_ratio_interpolates_rigidly() -> None:
    m = _spinning_chain(T=121, omega=3.0)
    r = m.resample(50.0)  # 2.4 source frames per output frame
    assert r.fps == 50.0 and r.num_frames == 51
    t = np.arange(51) / 50.0
    np.testing.assert_allclose(r.rotations[:, 1], axis_rotation("y", 3.0 * t), atol=1e-12)  # slerp is exact here
    np.testing.assert_allclose(r.positions[:, 0, 0], 0.1 * t, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(r.positions[:, 2] - r.positions[:, 1], axis=-1), 0.5, atol=1e-12)
    up = m.resample(200.0)
    assert up.num_frames == 201
    with pytest.raises(ValueError, match="target fps"):
        m.resample(-1.0)


# ----------------------------------------------------------------------------- load / find


def test_load_rejects_unknown_suffix_and_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "clip.c3d"
    p.write_bytes(b"x")
    with pytest.raises(MocapParseError, match="unknown motion file type '.c3d'"):
        mocap.load(p)
    with pytest.raises(MocapParseError, match="cannot read file"):
        mocap.load(tmp_path / "gone.bvh")


def test_parse_error_fields_survive_pickling() -> None:
    err = MocapParseError("clip.bvh", 12, "found 3 values, expected 6")
    assert isinstance(err, ValueError) and str(err) == "clip.bvh:12: found 3 values, expected 6"
    back = pickle.loads(pickle.dumps(err))
    assert (back.path, back.line, back.reason, str(back)) == (err.path, err.line, err.reason, str(err))


def test_find_clips(tmp_path: Path) -> None:
    (tmp_path / "a" / "b").mkdir(parents=True)
    for name in ("a/x.bvh", "a/b/y.AMC", "a/b/y.asf", "a/readme.txt"):
        (tmp_path / name).write_text("")
    assert [p.name for p in mocap.find_clips(tmp_path)] == ["y.AMC", "x.bvh"]
    assert mocap.find_clips([tmp_path / "a" / "x.bvh", tmp_path / "a"]) == mocap.find_clips(tmp_path)
    with pytest.raises(FileNotFoundError):
        mocap.find_clips(tmp_path / "none")


def test_default_data_dir_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CASCADE_MOCAP_DIR", str(tmp_path))
    assert mocap.default_data_dir() == tmp_path
    monkeypatch.setenv("CASCADE_MOCAP_DIR", str(tmp_path / "missing"))
    assert mocap.default_data_dir() is None


@needs_data
def test_every_shared_clip_loads() -> None:
    clips = mocap.find_clips(DATA)
    assert len(clips) == 186
    frames = 0
    for clip in clips:
        m = mocap.load(clip)
        frames += m.num_frames
        assert m.num_frames > 0 and np.isfinite(m.positions).all() and np.isfinite(m.rotations).all()
        assert m.fps == (30.0 if "bandai" in str(clip) else 120.0)
        bl = m.bone_lengths()
        if "Hips" in m.joint_names and m.parents[m.joint_index("Hips")] >= 0:
            bl[:, m.joint_index("Hips")] = 0.0  # Bandai: joint_Root -> Hips is the body's translation
        assert bl.std(axis=0).max() < 1e-6, clip
        y = m.positions[..., 1]
        # upright: in most frames the top of the body is well above (smaller y than) the root's children
        top = y.min(axis=1)
        assert np.median(y[:, m.parents.index(0)] - top) > 0.2, clip
        extent = np.percentile(y.max(axis=1) - y.min(axis=1), 90)
        assert 1.2 < extent < 2.0, (clip, extent)
    assert frames > 70_000


@needs_data
def test_resample_real_clips() -> None:
    cmu = mocap.load(DATA / "cmu" / "01" / "01_09.amc")
    r = cmu.resample(30.0)
    assert r.fps == 30.0 and r.num_frames == (cmu.num_frames - 1) // 4 + 1
    np.testing.assert_array_equal(r.positions, cmu.positions[::4])
    bandai = mocap.load(DATA / "bandai1" / "dataset-1_run_normal_001.bvh")
    same = bandai.resample(30.0)
    np.testing.assert_array_equal(same.positions, bandai.positions)
    odd = cmu[:600].resample(25.0)  # 4.8 source frames per output frame
    assert odd.num_frames == int(599 / 4.8) + 1
    np.testing.assert_allclose(odd.bone_lengths().std(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(odd.positions[5], cmu.positions[24], atol=1e-12)  # t = 0.2 s is source frame 24
