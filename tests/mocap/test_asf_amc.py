"""Tests of cascade_torch.mocap.asf_amc: Acclaim FK on a hand-built skeleton, CMU clips, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cascade_torch import mocap
from cascade_torch.mocap import MocapParseError, load_asf_amc, parse_amc, parse_asf
from cascade_torch.mocap import asf_amc as asf_amc_module
from cascade_torch.mocap.motion import line_token_counts, read_checked

DATA = mocap.default_data_dir()
needs_data = pytest.mark.skipif(
    DATA is None, reason="shared mocap data not found: set CASCADE_MOCAP_DIR or provide <repo>/../shared/data"
)
INCH = 0.0254

ASF = """# two bones: 'a' with three dofs, 'b' with a local axis turned 90 deg about z
:version 1.10
:name test
:units
  mass 1.0
  length 1.0
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name a
     direction 1 0 0
     length 10
     axis 0 0 0 XYZ
    dof rx ry rz
    limits (-180.0 180.0)
           (-90.0 90.0)
           (-45.0 45.0)
  end
  begin
     id 2
     name b
     direction 1 0 0
     length 10
     axis 0 0 90 XYZ
    dof rx
    limits (-10.0 170.0)
  end
:hierarchy
  begin
    root a
    a b
  end
"""

AMC = """#!OML:ASF test.asf
:FULLY-SPECIFIED
:DEGREES
1
root 0 0 0 0 0 0
a 0 0 0
b 0
2
root 0 0 0 0 0 0
a 0 90 90
b 0
3
root 0 0 0 0 0 0
a 0 0 0
b 90
4
root 1 2 3 0 0 90
a 0 0 0
b 0
"""


def _write(tmp_path: Path, name: str, text: str | bytes) -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


@pytest.fixture
def toy(tmp_path: Path) -> tuple[Path, Path]:
    return _write(tmp_path, "test.asf", ASF), _write(tmp_path, "test_01.amc", AMC)


def _cam(v_inches: list[float]) -> np.ndarray:
    return np.array(v_inches) * INCH * np.array([1.0, -1.0, -1.0])


def test_asf_fields(toy: tuple[Path, Path]) -> None:
    skel = parse_asf(toy[0])
    assert skel.unit_scale == pytest.approx(INCH)
    assert list(skel.bones) == ["a", "b"] and skel.order() == ["a", "b"]
    assert skel.bones["a"].dofs == ["rx", "ry", "rz"]
    np.testing.assert_allclose(skel.bones["a"].limits, np.radians([[-180, 180], [-90, 90], [-45, 45]]))
    np.testing.assert_allclose(skel.bones["b"].axis, np.radians([0, 0, 90]))
    amc = parse_amc(toy[1], skel)
    np.testing.assert_array_equal(amc.frame_numbers, [1, 2, 3, 4])
    assert amc.angle_in_degrees and set(amc.values) == {"root", "a", "b"}
    np.testing.assert_array_equal(amc.values["a"][1], [0, 90, 90])


def test_acclaim_forward_kinematics(toy: tuple[Path, Path]) -> None:
    m = load_asf_amc(toy[1], toy[0])
    assert m.joint_names == ["root", "a", "b", "b_end"] and m.parents == [-1, 0, 1, 2] and m.end_sites == [3]
    assert m.fps == 120.0 and m.num_frames == 4
    # frame 1, rest: a along +x from the root, b after it
    np.testing.assert_allclose(m.positions[0], [_cam(v) for v in ([0, 0, 0], [0, 0, 0], [10, 0, 0], [20, 0, 0])], atol=1e-12)
    # frame 2, a: 'rx ry rz' = (0, 90, 90) applied x first: Rz(90) @ Ry(90) @ x = -z (the reversed product would give +y)
    np.testing.assert_allclose(m.positions[1, 2], _cam([0, 0, -10]), atol=1e-12)
    np.testing.assert_allclose(m.positions[1, 3], _cam([0, 0, -20]), atol=1e-12)
    # frame 3, b: rx = 90 about b's local x axis, which the ASF axis turns onto world +y: x -> -z
    np.testing.assert_allclose(m.positions[2, 3], _cam([10, 0, -10]), atol=1e-12)
    # frame 4: root translated to (1, 2, 3) and turned 90 deg about z: the chain points along +y
    np.testing.assert_allclose(m.positions[3, 3], _cam([1, 22, 3]), atol=1e-12)
    # rotations carry rest offsets onto bones
    for t in range(4):
        np.testing.assert_allclose(m.rotations[t, 2] @ m.offsets[3], m.positions[t, 3] - m.positions[t, 2], atol=1e-12)


def test_unit_override_and_fps(toy: tuple[Path, Path]) -> None:
    m = load_asf_amc(toy[1], toy[0], unit="cm", fps=60.0)
    assert m.unit_scale == 0.01 and m.fps == 60.0
    np.testing.assert_allclose(m.positions[0, 3], [0.2, 0, 0], atol=1e-12)


def test_load_finds_asf_beside_amc(tmp_path: Path, toy: tuple[Path, Path]) -> None:
    m = mocap.load(toy[1])  # test_01.amc -> test.asf by subject name
    assert m.num_frames == 4 and m.source_format == "asf/amc"
    other = tmp_path / "sub"
    other.mkdir()
    amc = _write(other, "77_01.amc", AMC)
    _write(other, "skeleton.asf", ASF)  # the only ASF there
    assert mocap.load(amc).num_frames == 4
    _write(other, "another.asf", ASF)
    with pytest.raises(MocapParseError, match="no ASF skeleton for this AMC"):
        mocap.load(amc)
    alone = tmp_path / "alone"
    alone.mkdir()
    with pytest.raises(MocapParseError, match="expected 12.asf or a single .asf") as info:
        mocap.load(_write(alone, "12_03.amc", AMC))
    assert info.value.path.endswith("12_03.amc")


def test_exact_parser_handles_reordered_bones(toy: tuple[Path, Path], tmp_path: Path) -> None:
    reordered = AMC.replace("a 0 0 0\nb 90\n", "b 90\na 0 0 0\n")
    m0 = load_asf_amc(toy[1], toy[0])
    m1 = load_asf_amc(_write(tmp_path, "re_01.amc", reordered), toy[0])
    np.testing.assert_array_equal(m0.positions, m1.positions)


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
def test_cmu_skeleton_units() -> None:
    skel = parse_asf(DATA / "cmu" / "01" / "01.asf")
    assert skel.length_unit == 0.45 and skel.unit_scale == pytest.approx(0.0254 / 0.45)
    assert len(skel.bones) == 30
    assert skel.root_order == ["tx", "ty", "tz", "rx", "ry", "rz"]
    femur = skel.bones["lfemur"]
    assert femur.length * skel.unit_scale == pytest.approx(7.1578 / 0.45 * 0.0254)
    np.testing.assert_allclose(femur.limits[0], np.radians([-160, 20]))


@needs_data
def test_cmu_clip_rigid_upright_feet_on_floor() -> None:
    m = mocap.load(DATA / "cmu" / "01" / "01_01.amc")  # forward jumps, starting and ending on the ground
    assert m.num_frames == 2751 and m.fps == 120.0
    assert m.bone_lengths().std(axis=0).max() < 1e-9
    par = [max(p, 0) for p in m.parents]
    pred = m.positions[:, par] + np.einsum("tkij,kj->tki", m.rotations[:, par], m.offsets)
    np.testing.assert_allclose(pred[:, 1:], m.positions[:, 1:], atol=1e-9)
    y = m.positions[..., 1]
    assert np.mean(y[:, m.joint_index("head_end")] < y[:, 0] - 0.3) > 0.99  # head above the pelvis
    extent = np.percentile(y.max(axis=1) - y.min(axis=1), 90)
    assert 1.5 < extent < 1.9  # a standing adult in metres
    feet = [m.joint_index(n) for n in ("lfoot", "ltoes", "ltoes_end", "rfoot", "rtoes", "rtoes_end")]
    lowest = (-y[:, feet]).min(axis=1)  # metres above y = 0
    start, end = lowest[:120].min(), lowest[-120:].min()
    assert 0.0 < start < 0.1 and 0.0 < end < 0.1 and abs(start - end) < 0.04
    assert np.percentile(lowest, 10) - np.percentile(lowest, 2) < 0.03  # one floor level for all landings
    # left side at +x when facing the camera at the start (the subject faces +z in the source)
    assert m.positions[0, m.joint_index("lfemur"), 0] > m.positions[0, m.joint_index("rfemur"), 0]
    toe, jump = _chirality(m, "lfemur", "rfemur", "head", "root", "lfoot", "ltoes")
    assert toe > 0.8 and jump > 0.8  # toes and the forward jumps point where the body faces


@needs_data
def test_fast_and_exact_amc_paths_agree() -> None:
    skel = parse_asf(DATA / "cmu" / "01" / "01.asf")
    path = str(DATA / "cmu" / "01" / "01_08.amc")
    data = read_checked(path)
    start, first_line, _ = asf_amc_module._amc_header(path, data)
    body = data[start:]
    fast = asf_amc_module._parse_amc_fast(body, line_token_counts(body), skel)
    assert fast is not None
    exact = asf_amc_module._parse_amc_exact(path, body, first_line, skel)
    np.testing.assert_array_equal(fast[0], exact[0])
    assert set(fast[1]) == set(exact[1])
    for k in exact[1]:
        np.testing.assert_array_equal(fast[1][k], exact[1][k])


# ----------------------------------------------------------------------------- bad input


def _raises(amc: Path, asf: Path, line: int | None, fragment: str) -> MocapParseError:
    with pytest.raises(MocapParseError) as info:
        load_asf_amc(amc, asf)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.line == line, (err.line, str(err))
    assert err.path in str(err) and (line is None or f":{line}:" in str(err))
    assert fragment in str(err), str(err)
    return err


def test_amc_bone_not_in_asf(toy: tuple[Path, Path], tmp_path: Path) -> None:
    bad = _write(tmp_path, "bad_01.amc", AMC.replace("a 0 90 90", "c 0 90 90"))
    err = _raises(bad, toy[0], 10, "bone 'c' is not in the skeleton")
    assert err.path == str(bad)


def test_amc_frame_missing_bones(toy: tuple[Path, Path], tmp_path: Path) -> None:
    _raises(_write(tmp_path, "bad_01.amc", AMC.replace("a 0 90 90\n", "")), toy[0], 8, "frame 2 lacks bones ['a']")


def test_amc_non_monotonic_frames(toy: tuple[Path, Path], tmp_path: Path) -> None:
    _raises(_write(tmp_path, "bad_01.amc", AMC.replace("\n3\n", "\n2\n")), toy[0], 12, "frame number 2 after 2 (non-monotonic)")
    _raises(_write(tmp_path, "bad_01.amc", AMC.replace("\n3\n", "\n5\n")), toy[0], 12, "skipped")


def test_amc_nan_value(toy: tuple[Path, Path], tmp_path: Path) -> None:
    _raises(_write(tmp_path, "bad_01.amc", AMC.replace("b 90", "b nan")), toy[0], 15, "non-finite")


def test_amc_wrong_value_count(toy: tuple[Path, Path], tmp_path: Path) -> None:
    _raises(_write(tmp_path, "bad_01.amc", AMC.replace("a 0 90 90", "a 0 90")), toy[0], 10, "has 2 values, expected 3")


def test_amc_truncated(toy: tuple[Path, Path], tmp_path: Path) -> None:
    _raises(_write(tmp_path, "bad_01.amc", AMC[: AMC.rindex("b 0")]), toy[0], 16, "lacks bones ['b'] (truncated file?)")
    _raises(_write(tmp_path, "bad_01.amc", AMC[: AMC.rindex("0 0 0\nb 0")]), toy[0], 18, "has 0 values, expected 3")


def test_amc_empty_and_binary(toy: tuple[Path, Path], tmp_path: Path) -> None:
    _raises(_write(tmp_path, "bad_01.amc", ""), toy[0], 1, "empty")
    _raises(_write(tmp_path, "bad_01.amc", AMC.encode()[:60] + b"\x00\x01\xff" * 20), toy[0], 5, "binary")


def test_amc_non_numeric(toy: tuple[Path, Path], tmp_path: Path) -> None:
    _raises(_write(tmp_path, "bad_01.amc", AMC.replace("a 0 90 90", "a 0 9O 90")), toy[0], 10, "'9O' for bone 'a', expected a number")


def test_asf_truncated_and_broken(toy: tuple[Path, Path], tmp_path: Path) -> None:
    cut = _write(tmp_path, "cut.asf", ASF[: ASF.index(":hierarchy")])
    with pytest.raises(MocapParseError, match=r"cut.asf:\d+: no ':hierarchy' section \(truncated"):
        load_asf_amc(toy[1], cut)
    unclosed = _write(tmp_path, "open.asf", ASF[: ASF.index("    limits (-10.0 170.0)")])
    with pytest.raises(MocapParseError, match="bone block not closed"):
        parse_asf(unclosed)
    with pytest.raises(MocapParseError, match="hierarchy names child 'c'"):
        parse_asf(_write(tmp_path, "c.asf", ASF.replace("    a b\n", "    a b c\n")))
    with pytest.raises(MocapParseError) as info:
        parse_asf(_write(tmp_path, "d.asf", ASF.replace("direction 1 0 0\n     length 10\n     axis 0 0 90", "direction 1 x 0\n     length 10\n     axis 0 0 90")))
    assert info.value.line == 28 and "expected direction" in str(info.value)


@needs_data
def test_real_amc_edits(tmp_path: Path) -> None:
    """The bad-input cases on a prefix of a real CMU clip (5 frames of 30 lines after a 3-line header)."""
    asf = DATA / "cmu" / "01" / "01.asf"
    lines = (DATA / "cmu" / "01" / "01_01.amc").read_text().splitlines(keepends=True)[: 3 + 30 * 5]
    good = _write(tmp_path, "01_01.amc", "".join(lines))
    assert load_asf_amc(good, asf).num_frames == 5
    edit = list(lines)
    edit[3 + 30 + 5] = edit[3 + 30 + 5].replace("lowerneck", "lowernek")  # frame 2's lowerneck line
    _raises(_write(tmp_path, "e1_01.amc", "".join(edit)), asf, 3 + 30 + 6, "'lowernek' is not in the skeleton")
    edit = lines[: 3 + 30 + 8] + lines[3 + 30 + 9 :]  # drop one bone line of frame 2
    _raises(_write(tmp_path, "e2_01.amc", "".join(edit)), asf, 3 + 30 + 1, "frame 2 lacks bones")
    edit = list(lines)
    edit[3 + 60] = "2\n"  # frame 3 numbered 2
    _raises(_write(tmp_path, "e3_01.amc", "".join(edit)), asf, 3 + 61, "non-monotonic")
    edit = list(lines)
    edit[4] = edit[4].rsplit(" ", 1)[0] + " NaN\n"  # root of frame 1
    _raises(_write(tmp_path, "e4_01.amc", "".join(edit)), asf, 5, "non-finite")
