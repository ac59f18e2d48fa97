"""Tests of cascade_torch.mocap.bvh: conventions on hand-built files, real clips, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cascade_torch import mocap
from cascade_torch.mocap import MocapParseError, load_bvh

DATA = mocap.default_data_dir()
needs_data = pytest.mark.skipif(
    DATA is None, reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data"
)


def _bvh(tmp_path: Path, text: str, name: str = "clip.bvh") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# A two-link chain: root with 6 channels, a joint rotated Z-X-Y, an End Site.
CHAIN = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 10 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 100 0 0 0 0 0 0 0
0 100 0 0 0 0 90 90 0
"""


def test_rotation_channels_compose_in_listed_order(tmp_path: Path) -> None:
    m = load_bvh(_bvh(tmp_path, CHAIN), unit="cm")
    assert m.joint_names == ["Hips", "Spine", "Spine_end"]
    assert m.parents == [-1, 0, 1]
    assert m.end_sites == [2]
    assert m.fps == 30.0 and m.unit_scale == 0.01
    # frame 1: Spine 'Z X Y' = (90, 90, 0): Rz(90) @ Rx(90) @ (0, 10, 0) = Rz(90) @ (0, 0, 10) = (0, 0, 10) in the source.
    # Reversed order (Rx @ Rz) would give (-10, 0, 0).
    tip_src = np.array([0.0, 1.1, 0.1])  # metres, Y-up: spine start at 1.1 m, tip 0.1 m forward (+z)
    np.testing.assert_allclose(m.positions[1, 2], tip_src * [1, -1, -1], atol=1e-12)
    # frame 0: straight up, head towards -y in the camera frame
    np.testing.assert_allclose(m.positions[0, 2], [0.0, -1.2, 0.0], atol=1e-12)
    # rotations: Spine's global rotation maps its rest offset onto the bone
    bone = m.positions[1, 2] - m.positions[1, 1]
    np.testing.assert_allclose(m.rotations[1, 1] @ m.offsets[2], bone, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m.rotations), 1.0, atol=1e-12)


def test_position_channels_replace_offset_on_any_joint(tmp_path: Path) -> None:
    text = CHAIN.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
    text = text.replace("0 100 0 0 0 0 0 0 0\n", "0 100 0 0 0 0 0 20 0 0 0 0\n").replace(
        "0 100 0 0 0 0 90 90 0\n", "0 100 0 0 0 0 0 10 0 0 0 0\n"
    )
    m = load_bvh(_bvh(tmp_path, text), unit="cm")
    # Spine's local translation is the channel value (20 then 10), not OFFSET + channel
    np.testing.assert_allclose(-m.positions[:, 1, 1], [1.2, 1.1], atol=1e-12)


def test_unit_inference_and_override(tmp_path: Path) -> None:
    # 160 units tall: centimetres
    text = CHAIN.replace("OFFSET 0 10 0\n    CHANNELS", "OFFSET 0 60 0\n    CHANNELS").replace("0 100 0", "0 0 0")
    text = text.replace("OFFSET 0 10 0\n    }", "OFFSET 0 100 0\n    }")
    m = load_bvh(_bvh(tmp_path, text))
    assert m.unit_scale == 0.01
    height = m.positions[0, :, 1].max() - m.positions[0, :, 1].min()
    assert height == pytest.approx(1.6)
    assert load_bvh(tmp_path / "clip.bvh", unit=0.001).unit_scale == 0.001
    with pytest.raises(ValueError, match="unknown length unit"):
        load_bvh(tmp_path / "clip.bvh", unit="furlong")


def test_crlf_line_endings(tmp_path: Path) -> None:
    a = load_bvh(_bvh(tmp_path, CHAIN, "lf.bvh"), unit="cm")
    p = tmp_path / "crlf.bvh"
    p.write_bytes(CHAIN.replace("\n", "\r\n").encode())
    np.testing.assert_array_equal(load_bvh(p, unit="cm").positions, a.positions)


def test_frame_time_rounded_to_integer_rate(tmp_path: Path) -> None:
    m = load_bvh(_bvh(tmp_path, CHAIN.replace("0.0333333", ".0083333")), unit="cm")
    assert m.fps == 120.0
    m = load_bvh(_bvh(tmp_path, CHAIN.replace("0.0333333", "0.04")), unit="cm")
    assert m.fps == 25.0


def _chirality(m, left: str, right: str, head: str, pelvis: str, ankle: str, toe: str) -> tuple[float, float]:
    """Median cosines of (toe direction, walking direction) with forward = left x up.

    A mirrored (left-handed) conversion or a swapped left/right would make them negative.
    """
    P, J = m.positions, m.joint_index
    fwd = np.cross(P[:, J(left)] - P[:, J(right)], P[:, J(head)] - P[:, J(pelvis)])
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    toe_dir = P[:, J(toe)] - P[:, J(ankle)]
    toe_dir /= np.linalg.norm(toe_dir, axis=1, keepdims=True)
    vel = np.gradient(P[:, J(pelvis)], axis=0) * m.fps
    vel[:, 1] = 0.0
    speed = np.linalg.norm(vel, axis=1)
    moving = speed > 0.5
    walk = (vel[moving] / speed[moving, None] * fwd[moving]).sum(1)
    return float(np.median((toe_dir * fwd).sum(1))), float(np.median(walk))


# ----------------------------------------------------------------------------- real data


@needs_data
def test_cmu_bvh_units_upright_rigid_feet() -> None:
    m = load_bvh(DATA / "cmu_bvh" / "131_02.bvh")
    assert m.fps == 120.0
    assert m.unit_scale == pytest.approx(0.0254 / 0.45)  # inferred: the 1/0.45-inch CMU unit
    assert m.num_frames == 1247
    # rigid: every parent-child distance constant over frames, and the chain relation holds exactly
    assert m.bone_lengths().std(axis=0).max() < 1e-9
    par = [max(p, 0) for p in m.parents]
    pred = m.positions[:, par] + np.einsum("tkij,kj->tki", m.rotations[:, par], m.offsets)
    np.testing.assert_allclose(pred[:, 1:], m.positions[:, 1:], atol=1e-9)
    y = m.positions[..., 1]
    head, hips = m.joint_index("Head"), m.joint_index("Hips")
    assert np.all(y[:, head] < y[:, hips] - 0.2)  # upright: head above hips means smaller y
    femur = np.linalg.norm(m.positions[0, m.joint_index("LeftKnee")] - m.positions[0, m.joint_index("LeftHip")])
    assert 0.35 < femur < 0.5
    # walking: the lowest foot point returns to the same floor level throughout the clip
    feet = [i for i, n in enumerate(m.joint_names) if any(s in n for s in ("Toe", "Ankle"))]
    lowest = (-y[:, feet]).min(axis=1)  # metres above y = 0
    p5, p95 = np.percentile(lowest, [5, 95])
    assert p95 - p5 < 0.06
    # facing: the walk goes towards the camera (-z), the body's left (+x) is LeftHip
    assert m.positions[0, m.joint_index("LeftHip"), 0] > m.positions[0, m.joint_index("RightHip"), 0]
    toe, walk = _chirality(m, "LeftHip", "RightHip", "Head", "Hips", "LeftAnkle", "LeftToe")
    assert toe > 0.8 and walk > 0.8


@needs_data
def test_bandai_units_floor_and_head_height() -> None:
    m = load_bvh(DATA / "bandai1" / "dataset-1_walk_normal_001.bvh")
    assert m.fps == 30.0 and m.unit_scale == 0.01
    assert m.joint_names[:2] == ["joint_Root", "Hips"]
    bl = m.bone_lengths()
    bl[:, m.joint_index("Hips")] = 0.0  # root -> Hips is the body's translation, not a bone
    assert bl.std(axis=0).max() < 1e-9
    y = -m.positions[..., 1]  # height above the floor (joint_Root sits on it)
    toes = [m.joint_index("Toes_L"), m.joint_index("Toes_R")]
    lowest = y[:, toes].min(axis=1)
    assert lowest.std() < 0.01 and 0.0 < lowest.min() < 0.08  # the stance toe rests at one height
    assert 1.3 < np.median(y[:, m.joint_index("Head")]) < 1.5  # README: head joint about 1.42 m
    toe, walk = _chirality(m, "UpperLeg_L", "UpperLeg_R", "Head", "Hips", "Foot_L", "Toes_L")
    assert toe > 0.5 and walk > 0.9


# ----------------------------------------------------------------------------- bad input


def _raises(path: Path, line: int | None, fragment: str) -> MocapParseError:
    with pytest.raises(MocapParseError) as info:
        load_bvh(path, unit="cm")
    err = info.value
    assert isinstance(err, ValueError)
    assert err.path == str(path) and err.line == line, (err.line, str(err))
    assert str(path) in str(err) and (line is None or f":{line}:" in str(err))
    assert fragment in str(err), str(err)
    return err


def test_empty_file(tmp_path: Path) -> None:
    _raises(_bvh(tmp_path, ""), 1, "empty")
    _raises(_bvh(tmp_path, "  \n\n"), 1, "empty")


def test_binary_file(tmp_path: Path) -> None:
    p = tmp_path / "clip.bvh"
    p.write_bytes(CHAIN.encode()[:40] + bytes(range(256)))
    _raises(p, 5, "binary")


def test_truncated_in_hierarchy(tmp_path: Path) -> None:
    cut = "\n".join(CHAIN.splitlines()[:9]) + "\n"
    _raises(_bvh(tmp_path, cut), 9, "truncated")


def test_truncated_in_frames(tmp_path: Path) -> None:
    text = CHAIN.rsplit("\n", 2)[0] + "\n"  # last frame line gone
    _raises(_bvh(tmp_path, text), 20, "file ends after 1 frames")
    text = CHAIN[: CHAIN.rindex(" 90 90 0")] + "\n"  # last line cut mid-way
    _raises(_bvh(tmp_path, text), 20, "expected 9")


def test_wrong_channel_count(tmp_path: Path) -> None:
    text = CHAIN.replace("0 100 0 0 0 0 0 0 0\n", "0 100 0 0 0 0 0 0 0 5\n")
    err = _raises(_bvh(tmp_path, text), 19, "has 10 values, expected 9")
    assert "expected" in err.reason


def test_extra_frames(tmp_path: Path) -> None:
    _raises(_bvh(tmp_path, CHAIN + "0 0 0 0 0 0 0 0 0\n"), 21, "beyond 'Frames: 2'")


def test_nan_value(tmp_path: Path) -> None:
    _raises(_bvh(tmp_path, CHAIN.replace("90 90 0\n", "90 nan 0\n")), 20, "expected finite")


def test_non_numeric_value(tmp_path: Path) -> None:
    _raises(_bvh(tmp_path, CHAIN.replace("90 90 0\n", "90 9O 0\n")), 20, "'9O', expected a number")


def test_bad_hierarchy_tokens(tmp_path: Path) -> None:
    _raises(_bvh(tmp_path, CHAIN.replace("3 Zrotation Xrotation Yrotation", "3 Zrotation Xrotation Wrotation")), 9, "unknown channel")
    _raises(_bvh(tmp_path, CHAIN.replace("OFFSET 0 10 0\n    CHANNELS", "OFFSET 0 ten 0\n    CHANNELS")), 8, "expected OFFSET y")
    _raises(_bvh(tmp_path, CHAIN.replace("Frames: 2", "Frames: two")), 17, "expected a positive integer")
    _raises(_bvh(tmp_path, CHAIN.replace("HIERARCHY", "HIERARCHIE")), 1, "expected 'HIERARCHY'")
