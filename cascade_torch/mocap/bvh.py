"""Biovision BVH reader: hierarchy, any channel layout, End Sites, vectorised frames.

Reads HIERARCHY (ROOT / JOINT / End Site, OFFSET, CHANNELS with 0-6 channels in
any order, position channels on any joint) and MOTION (Frames, Frame Time, one
line of numbers per frame), runs forward kinematics over all frames at once
(a loop over joints only) and returns a `Motion` in metres and in the camera
frame. Conventions:

- Rotation channels compose in the order listed, as intrinsic rotations:
  `Zrotation Xrotation Yrotation` gives R_local = Rz @ Rx @ Ry. Angles in degrees.
- A joint's local translation is its OFFSET, except on axes that have a
  position channel, where the channel value replaces the offset (Blender's and
  MotionBuilder's reading; the Bandai files repeat the offsets in their
  position channels, so adding would double every bone).
- Global: R_k = R_parent @ R_local, p_k = p_parent + R_parent @ t_local.
- Units: `unit='auto'` picks among `LENGTH_UNITS` the one that makes the
  performer's standing height (90th percentile over frames of the vertical
  extent of all joints) closest to 1.6 m; CMU's BVH conversion comes out as
  'cmu' (1/0.45 inch), the Bandai set as 'cm'. Pass `unit=` to override.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from .errors import MAX_ABS_VALUE, MocapParseError, check_value
from .motion import LENGTH_UNITS, Motion, euler_matrix, line_token_counts, read_checked, to_camera, unit_scale_of

__all__ = ["load_bvh", "BvhJoint", "infer_unit", "REFERENCE_HEIGHT_M"]

REFERENCE_HEIGHT_M: float = 1.6
"""Standing joint extent (metres) that unit inference aims for."""

_CHANNELS = {f"{a}{kind}": (kind, a) for a in "xyz" for kind in ("position", "rotation")}
_TOKEN = re.compile(rb"[{}]|[^\s{}]+")


@dataclass
class BvhJoint:
    """One node of a BVH hierarchy (an End Site has no channels and no children)."""

    name: str
    parent: int
    offset: np.ndarray  # (3,) source units
    channels: list[str] = field(default_factory=list)  # e.g. ['xposition', 'zrotation', ...]
    first_channel: int = 0  # column of the first channel in a frame line
    end_site: bool = False
    line: int = 0


class _Header:
    """Token stream over the hierarchy part, with line numbers for errors."""

    def __init__(self, path: str, tokens: list[tuple[str, int]], last_line: int) -> None:
        self.path, self.tokens, self.pos, self.last_line = path, tokens, 0, last_line

    def peek(self) -> str | None:
        return self.tokens[self.pos][0] if self.pos < len(self.tokens) else None

    def line(self) -> int:
        return self.tokens[self.pos][1] if self.pos < len(self.tokens) else self.last_line

    def fail(self, reason: str) -> MocapParseError:
        return MocapParseError(self.path, self.line(), reason)

    def take(self, what: str) -> str:
        if self.pos >= len(self.tokens):
            raise MocapParseError(self.path, self.last_line, f"hierarchy ends early (truncated file?); expected {what}")
        tok = self.tokens[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, keyword: str) -> None:
        line = self.line()
        tok = self.take(repr(keyword))
        if tok.upper() != keyword.upper():
            raise MocapParseError(self.path, line, f"found {tok!r}, expected {keyword!r}")

    def number(self, what: str) -> float:
        line = self.line()
        tok = self.take(what)
        try:
            val = float(tok)
        except ValueError:
            raise MocapParseError(self.path, line, f"found {tok!r}, expected {what} (a number)") from None
        return check_value(self.path, line, val, what)


def _parse_hierarchy(h: _Header) -> list[BvhJoint]:
    joints: list[BvhJoint] = []
    n_channels = 0

    def offset(owner: str) -> np.ndarray:
        h.expect("OFFSET")
        return np.array([h.number(f"OFFSET {a} of {owner}") for a in "xyz"])

    def joint(parent: int) -> None:
        nonlocal n_channels
        line = h.line()
        names = []
        while h.peek() not in (None, "{"):
            names.append(h.take("joint name"))
        if not names:
            raise h.fail("expected a joint name")
        h.expect("{")
        j = BvhJoint(" ".join(names), parent, np.zeros(3), line=line)
        idx = len(joints)
        joints.append(j)
        have_offset = False
        while True:
            kw = (h.peek() or "").upper()
            if kw == "OFFSET":
                j.offset, have_offset = offset(j.name), True
            elif kw == "CHANNELS":
                h.take("CHANNELS")
                cline = h.line()
                n = h.number(f"channel count of {j.name}")
                if n != int(n) or not 0 <= n <= 6:
                    raise MocapParseError(h.path, cline, f"channel count {n:g} of {j.name}; expected 0..6")
                for _ in range(int(n)):
                    tline = h.line()
                    c = h.take(f"a channel name of {j.name}")
                    if c.lower() not in _CHANNELS:
                        raise MocapParseError(h.path, tline, f"unknown channel {c!r} of {j.name}; expected X/Y/Z position/rotation")
                    j.channels.append(c.lower())
                if len(set(j.channels)) != len(j.channels):
                    raise MocapParseError(h.path, cline, f"repeated channel in {j.channels} of {j.name}")
                j.first_channel = n_channels
                n_channels += len(j.channels)
            elif kw == "JOINT":
                h.take("JOINT")
                joint(idx)
            elif kw == "END":
                h.take("End")
                sline = h.line()
                h.expect("Site")
                h.expect("{")
                off = offset(f"End Site of {j.name}")
                h.expect("}")
                joints.append(BvhJoint(j.name, idx, off, end_site=True, line=sline))
            elif kw == "}":
                h.take("}")
                break
            else:
                if h.peek() is None:
                    h.take(f"'}}' closing joint {j.name}")
                raise h.fail(f"found {h.peek()!r} in joint {j.name}; expected OFFSET, CHANNELS, JOINT, End Site or '}}'")
        if not have_offset:
            raise MocapParseError(h.path, line, f"joint {j.name} has no OFFSET")

    h.expect("HIERARCHY")
    while (h.peek() or "").upper() == "ROOT":
        h.take("ROOT")
        joint(-1)
    if not joints:
        raise h.fail("expected ROOT")
    if h.peek() is not None:
        raise h.fail(f"found {h.peek()!r} after the hierarchy; expected ROOT or MOTION")
    # End Sites are named after their joint; keep every name unique
    seen: set[str] = set()
    for j in joints:
        base = f"{j.name}_end" if j.end_site else j.name
        name, n = base, 1
        while name in seen:
            n += 1
            name = f"{base}{n}"
        j.name = name
        seen.add(name)
    return joints


def infer_unit(path: str, heights: np.ndarray) -> tuple[str, float]:
    """Pick the length unit from the performer's vertical joint extent per frame.

    Args:
        path: the file (for the error message).
        heights: (T,) vertical extent of all joints per frame, source units.

    Returns:
        (unit name, metres per unit).

    Raises:
        MocapParseError: no unit gives a human-sized performer (0.5-2.6 m).
    """
    h = float(np.percentile(heights, 90))
    if not h > 0:
        raise MocapParseError(path, None, "cannot infer the length unit: the skeleton has no vertical extent; pass unit=")
    name = min(LENGTH_UNITS, key=lambda u: abs(math.log(h * LENGTH_UNITS[u] / REFERENCE_HEIGHT_M)))
    metres = h * LENGTH_UNITS[name]
    if not 0.5 <= metres <= 2.6:
        raise MocapParseError(
            path, None, f"cannot infer the length unit: standing extent {h:g} units is no human height in any of {sorted(LENGTH_UNITS)}; pass unit="
        )
    return name, LENGTH_UNITS[name]


def load_bvh(path: str | os.PathLike[str], unit: str | float | None = "auto") -> Motion:
    """Read a BVH file into a `Motion` (metres, camera frame).

    Args:
        path: the .bvh file.
        unit: 'auto' (or None) to infer from the performer's height, a name of
            `LENGTH_UNITS` ('cm', 'cmu', ...), or metres per file unit.

    Returns:
        Motion with joints in file order (End Sites as `<joint>_end`), native fps.

    Raises:
        MocapParseError: malformed, truncated, empty or binary file; a frame
            line with the wrong number of values; a non-numeric or non-finite
            value; a frame count different from 'Frames:'.
    """
    path = os.fspath(path)
    data = read_checked(path)

    # ---- header: tokens up to the MOTION line (small; a Python loop is fine)
    tokens: list[tuple[str, int]] = []
    pos, line_no, motion_at = 0, 0, None
    while pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        line_no += 1
        toks = _TOKEN.findall(data[pos:end])
        pos = end + 1
        if toks and toks[0].upper() == b"MOTION":
            motion_at = line_no
            break
        tokens.extend((t.decode("latin-1"), line_no) for t in toks)
    header = _Header(path, tokens, line_no)
    joints = _parse_hierarchy(header)
    if motion_at is None:
        raise MocapParseError(path, line_no, "no MOTION section (truncated file?); expected 'MOTION' after the hierarchy")
    n_channels = sum(len(j.channels) for j in joints)
    if n_channels == 0:
        raise MocapParseError(path, motion_at, "the hierarchy declares no channels; expected at least one")

    # ---- 'Frames:' and 'Frame Time:' lines
    def header_line(pattern: str, what: str) -> tuple[str, int]:
        nonlocal pos, line_no
        while pos < len(data):
            end = data.find(b"\n", pos)
            end = len(data) if end < 0 else end
            text = data[pos:end].decode("latin-1").strip()
            pos = end + 1
            line_no += 1
            if text:
                m = re.fullmatch(pattern, text, flags=re.IGNORECASE)
                if not m:
                    raise MocapParseError(path, line_no, f"found {text[:60]!r}, expected {what}")
                return m.group(1), line_no
        raise MocapParseError(path, line_no + 1, f"file ends early (truncated?); expected {what}")

    frames_tok, frames_line = header_line(r"frames\s*:\s*(\S+)", "'Frames: <count>'")
    if not re.fullmatch(r"\d+", frames_tok) or int(frames_tok) == 0:
        raise MocapParseError(path, frames_line, f"frame count {frames_tok!r}; expected a positive integer")
    n_frames = int(frames_tok)
    dt_tok, dt_line = header_line(r"frame\s+time\s*:\s*(\S+)", "'Frame Time: <seconds>'")
    try:
        dt = float(dt_tok)
    except ValueError:
        dt = float("nan")
    if not (math.isfinite(dt) and dt > 0):
        raise MocapParseError(path, dt_line, f"frame time {dt_tok!r}; expected a positive number of seconds")
    fps = 1.0 / dt
    if abs(fps - round(fps)) < 1e-4 * fps:  # frame times are printed rounded (.0083333 for 120 fps)
        fps = float(round(fps))

    # ---- frames: vectorised checks, then one float conversion
    body = data[pos:]
    first_line = line_no + 1
    counts = line_token_counts(body)
    rows = np.flatnonzero(counts)
    wrong = rows[counts[rows] != n_channels]
    if wrong.size and (rows.size <= n_frames or wrong[0] <= rows[n_frames - 1]):
        k = int(wrong[0])
        hint = " (truncated file?)" if k == rows[-1] and counts[k] < n_channels else ""
        raise MocapParseError(
            path, first_line + k, f"frame line has {counts[k]} values, expected {n_channels} (the hierarchy's channel count){hint}"
        )
    if rows.size != n_frames:
        if rows.size < n_frames:
            last = first_line + (int(rows[-1]) if rows.size else -1)
            raise MocapParseError(
                path, last + 1, f"file ends after {rows.size} frames (truncated?); 'Frames: {n_frames}' on line {frames_line} expects {n_frames}"
            )
        raise MocapParseError(
            path, first_line + int(rows[n_frames]), f"frame line {n_frames + 1} beyond 'Frames: {n_frames}' (line {frames_line}); expected end of file"
        )
    try:
        values = np.array(body.split(), dtype=np.float64).reshape(n_frames, n_channels)
    except ValueError:
        lines = body.split(b"\n")
        for k in rows:
            for tok in lines[k].split():
                try:
                    float(tok)
                except ValueError:
                    raise MocapParseError(path, first_line + int(k), f"found {tok.decode('latin-1')[:40]!r}, expected a number") from None
        raise
    # a huge finite value (1e300) is as damaged as NaN: FK would overflow into NaN poses
    finite = np.isfinite(values) & (np.abs(values) <= MAX_ABS_VALUE)
    if not finite.all():
        r, c = np.argwhere(~finite)[0]
        raise MocapParseError(
            path, first_line + int(rows[r]),
            f"value {values[r, c]} in column {c + 1}; expected finite numbers within +-{MAX_ABS_VALUE:g}"
        )

    # ---- forward kinematics over all frames, in source units, source axes
    T, K = n_frames, len(joints)
    pos_g = np.empty((T, K, 3))
    rot_g = np.empty((T, K, 3, 3))
    # local rotations of all joints sharing a channel order in one call
    by_order: dict[str, list[int]] = {}
    for k, j in enumerate(joints):
        by_order.setdefault("".join(c[0] for c in j.channels if c.endswith("rotation")), []).append(k)
    local_rot = np.empty((T, K, 3, 3))
    for axes, ks in by_order.items():
        cols = [[joints[k].first_channel + i for i, c in enumerate(joints[k].channels) if c.endswith("rotation")] for k in ks]
        local_rot[:, ks] = euler_matrix(np.deg2rad(values[:, cols]).reshape(T, len(ks), len(axes)), axes)
    for k, j in enumerate(joints):
        cols = {c: j.first_channel + i for i, c in enumerate(j.channels)}
        local_t = np.broadcast_to(j.offset, (T, 3)).copy()
        for a_i, a in enumerate("xyz"):
            if f"{a}position" in cols:
                local_t[:, a_i] = values[:, cols[f"{a}position"]]
        local_r = local_rot[:, k]
        if j.parent < 0:
            pos_g[:, k], rot_g[:, k] = local_t, local_r
        else:
            rp = rot_g[:, j.parent]
            pos_g[:, k] = pos_g[:, j.parent] + np.einsum("tij,tj->ti", rp, local_t)
            rot_g[:, k] = rp @ local_r

    if unit is None or (isinstance(unit, str) and unit.lower() == "auto"):
        _, scale = infer_unit(path, pos_g[..., 1].max(axis=1) - pos_g[..., 1].min(axis=1))
    else:
        scale = unit_scale_of(unit)
    offsets = np.stack([j.offset for j in joints]) * scale
    positions, rotations, offsets = to_camera(pos_g * scale, rot_g, offsets)
    return Motion(
        fps=fps,
        joint_names=[j.name for j in joints],
        parents=[j.parent for j in joints],
        positions=positions,
        rotations=rotations,
        offsets=offsets,
        end_sites=[k for k, j in enumerate(joints) if j.end_site],
        source=path,
        unit_scale=scale,
        source_format="bvh",
    )
