"""Acclaim ASF skeleton / AMC motion reader (the CMU motion-capture format).

`parse_asf` reads the skeleton (units, root, bonedata, hierarchy), `parse_amc`
the per-frame dof values, and `load_asf_amc` runs the Acclaim forward
kinematics over all frames at once and returns a `Motion` in metres and in the
camera frame. Conventions, as in the Acclaim specification and the CMU viewer:

- Lengths: the ':units length' value u means file units of inch * u, so a
  file value v is v / u * 0.0254 m (CMU: u = 0.45, 1 unit = 5.644 cm).
- A bone's `axis a b c XYZ` gives its local frame C: rotations about the listed
  axes applied in the listed order, i.e. C = Rz(c) @ Ry(b) @ Rx(a) for 'XYZ'
  (the numbers pair with the letters in order).
- The AMC dofs of a bone rotate about the axes of C, applied in the order the
  ASF 'dof' line lists them: for 'rx ry rz', M = Rz @ Ry @ Rx. The root uses
  its 'order' line the same way and its 'orientation' (with the root 'axis'
  order) as C; its translation dofs replace the ASF root 'position'.
- Global rotation relative to rest: W_b = W_parent @ C @ M @ C^T; the bone
  starts where its parent ends and ends at start + W_b @ (length * direction).

Each bone becomes a joint at its start (its pivot), the root a joint at the
root position, and each leaf bone's tip an extra joint `<bone>_end`.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from .errors import MAX_ABS_VALUE, MocapParseError, check_value
from .motion import Motion, euler_matrix, line_token_counts, read_checked, to_camera, unit_scale_of

__all__ = ["AsfBone", "AsfSkeleton", "AmcFrames", "parse_asf", "parse_amc", "load_asf_amc"]

_ROT_DOFS = ("rx", "ry", "rz")
_ROOT_DOFS = ("tx", "ty", "tz", "rx", "ry", "rz")


@dataclass
class AsfBone:
    """One ASF bone (source units, source axes; angles in radians)."""

    name: str
    direction: np.ndarray  # (3,) unit vector, global frame at rest
    length: float
    axis: np.ndarray  # (3,) radians, paired with axis_order
    axis_order: str  # e.g. 'XYZ'
    dofs: list[str] = field(default_factory=list)  # e.g. ['rx', 'ry', 'rz']
    limits: list[tuple[float, float]] = field(default_factory=list)  # radians, one per dof
    line: int = 0


@dataclass
class AsfSkeleton:
    """A parsed ASF file.

    Attributes:
        path: the file.
        length_unit: the ':units length' value (file units per inch).
        angle_in_degrees: whether the ASF 'angle' unit is degrees.
        root_order: dofs of the root in AMC column order, e.g. ['tx', .., 'rz'].
        root_axis_order: axis order of the root orientation, e.g. 'XYZ'.
        root_position: (3,) source units.
        root_orientation: (3,) radians.
        bones: name -> bone.
        children: parent name ('root' or a bone) -> child bone names.
    """

    path: str
    length_unit: float
    angle_in_degrees: bool
    root_order: list[str]
    root_axis_order: str
    root_position: np.ndarray
    root_orientation: np.ndarray
    bones: dict[str, AsfBone]
    children: dict[str, list[str]]

    @property
    def unit_scale(self) -> float:
        """Metres per file length unit."""
        return 0.0254 / self.length_unit

    def order(self) -> list[str]:
        """Bone names depth-first from the root (parents before children)."""
        out: list[str] = []
        stack = list(reversed(self.children.get("root", [])))
        while stack:
            b = stack.pop()
            out.append(b)
            stack.extend(reversed(self.children.get(b, [])))
        return out


@dataclass
class AmcFrames:
    """Raw AMC values: frame numbers and per-bone dof values in file units (angles as in the file)."""

    path: str
    frame_numbers: np.ndarray  # (T,) int64
    values: dict[str, np.ndarray]  # name -> (T, n_dof) float64
    angle_in_degrees: bool


# --------------------------------------------------------------------------- ASF


def _lines(data: bytes) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of every non-blank line, '#' comments removed."""
    out = []
    for i, raw in enumerate(data.decode("latin-1").split("\n"), 1):
        toks = raw.split("#", 1)[0].split()
        if toks:
            out.append((i, toks))
    return out


def _float(path: str, line: int, tok: str, what: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise MocapParseError(path, line, f"found {tok!r}, expected {what} (a number)") from None
    return check_value(path, line, v, what)


def _floats(path: str, line: int, toks: list[str], n: int, what: str) -> np.ndarray:
    if len(toks) < n:
        raise MocapParseError(path, line, f"found {len(toks)} values for {what}, expected {n}")
    return np.array([_float(path, line, t, what) for t in toks[:n]])


def _axis_order(path: str, line: int, tok: str) -> str:
    order = tok.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise MocapParseError(path, line, f"axis order {tok!r}; expected a permutation of XYZ")
    return order


def parse_asf(path: str | os.PathLike[str]) -> AsfSkeleton:
    """Read an Acclaim ASF skeleton.

    Args:
        path: the .asf file.

    Returns:
        The skeleton (source units, radians).

    Raises:
        MocapParseError: empty/binary/truncated file, a malformed or missing
            field, an unknown bone in the hierarchy, a bone outside it.
    """
    path = os.fspath(path)
    lines = _lines(read_checked(path))
    last_line = lines[-1][0] if lines else 1
    length_unit, angle_deg = 1.0, True
    root_order, root_axis = list(_ROOT_DOFS), "XYZ"
    root_pos, root_ori = np.zeros(3), np.zeros(3)
    raw_bones: list[dict] = []
    children: dict[str, list[str]] = {}
    seen_sections: set[str] = set()
    i = 0

    def section_end(j: int) -> int:
        while j < len(lines) and not lines[j][1][0].startswith(":"):
            j += 1
        return j

    while i < len(lines):
        ln, toks = lines[i]
        key = toks[0].lower()
        if not key.startswith(":"):
            raise MocapParseError(path, ln, f"found {toks[0]!r} outside a section; expected a ':keyword' line")
        seen_sections.add(key)
        j = section_end(i + 1)
        body = lines[i + 1 : j]
        if key == ":units":
            for bl, bt in body:
                if bt[0].lower() == "length" and len(bt) > 1:
                    length_unit = _float(path, bl, bt[1], "length unit")
                    if length_unit <= 0:
                        raise MocapParseError(path, bl, f"length unit {length_unit:g}; expected a positive number")
                elif bt[0].lower() == "angle" and len(bt) > 1:
                    if bt[1].lower() not in ("deg", "rad"):
                        raise MocapParseError(path, bl, f"angle unit {bt[1]!r}; expected 'deg' or 'rad'")
                    angle_deg = bt[1].lower() == "deg"
        elif key == ":root":
            for bl, bt in body:
                k = bt[0].lower()
                if k == "order":
                    root_order = [t.lower() for t in bt[1:]]
                    if len(set(root_order)) != len(root_order) or not set(root_order) <= set(_ROOT_DOFS):
                        raise MocapParseError(path, bl, f"root order {bt[1:]}; expected distinct TX TY TZ RX RY RZ")
                elif k == "axis":
                    if len(bt) < 2:
                        raise MocapParseError(path, bl, "root axis without an order; expected e.g. 'axis XYZ'")
                    root_axis = _axis_order(path, bl, bt[1])
                elif k == "position":
                    root_pos = _floats(path, bl, bt[1:], 3, "root position")
                elif k == "orientation":
                    root_ori = _floats(path, bl, bt[1:], 3, "root orientation")
        elif key == ":bonedata":
            k = 0
            while k < len(body):
                bl, bt = body[k]
                if bt[0].lower() != "begin":
                    raise MocapParseError(path, bl, f"found {bt[0]!r} in bonedata; expected 'begin'")
                bone: dict = {"line": bl, "dof": [], "limits": []}
                k += 1
                while True:
                    if k >= len(body):
                        raise MocapParseError(path, (body[-1][0] if body else ln), "bone block not closed (truncated file?); expected 'end'")
                    fl, ft = body[k]
                    f = ft[0].lower()
                    k += 1
                    if f == "end":
                        break
                    if f == "name" and len(ft) > 1:
                        bone["name"] = ft[1]
                    elif f == "direction":
                        bone["direction"] = (_floats(path, fl, ft[1:], 3, "direction"), fl)
                    elif f == "length":
                        bone["length"] = _floats(path, fl, ft[1:], 1, "length")[0]
                    elif f == "axis":
                        bone["axis"] = _floats(path, fl, ft[1:], 3, "axis angles")
                        if len(ft) < 5:
                            raise MocapParseError(path, fl, "axis line without an order; expected e.g. 'axis 0 0 20 XYZ'")
                        bone["axis_order"] = _axis_order(path, fl, ft[4])
                    elif f == "dof":
                        bone["dof"] = [t.lower() for t in ft[1:]]
                        bone["dof_line"] = fl
                    elif f == "limits" or f.startswith("("):
                        nums = re.findall(r"[^\s()]+", " ".join(ft[1:] if f == "limits" else ft))
                        if len(nums) % 2:
                            raise MocapParseError(path, fl, f"limits {ft} have an odd count of numbers; expected (low high) pairs")
                        for a in range(0, len(nums), 2):
                            try:  # 'inf' / '-inf' are legal Acclaim limits
                                bone["limits"].append((float(nums[a]), float(nums[a + 1])))
                            except ValueError:
                                raise MocapParseError(path, fl, f"limits {ft}; expected (low high) number pairs") from None
                raw_bones.append(bone)
        elif key == ":hierarchy":
            for bl, bt in body:
                if bt[0].lower() in ("begin", "end"):
                    continue
                children.setdefault(bt[0], []).extend(bt[1:])
        i = j

    if ":bonedata" not in seen_sections:
        raise MocapParseError(path, last_line, "no ':bonedata' section (truncated or not an ASF file?)")
    if ":hierarchy" not in seen_sections:
        raise MocapParseError(path, last_line, "no ':hierarchy' section (truncated file?); expected ':hierarchy' after ':bonedata'")
    to_rad = math.pi / 180.0 if angle_deg else 1.0
    bones: dict[str, AsfBone] = {}
    for b in raw_bones:
        for req in ("name", "direction", "length"):
            if req not in b:
                raise MocapParseError(path, b["line"], f"bone block has no '{req}'; expected name, direction, length, axis")
        name = b["name"]
        if name in bones or name.lower() == "root":
            raise MocapParseError(path, b["line"], f"bone name {name!r} repeated (or 'root'); expected unique bone names")
        d, dl = b["direction"]
        norm = float(np.linalg.norm(d))
        if norm == 0 and b["length"] != 0:
            raise MocapParseError(path, dl, f"bone {name} has a zero direction; expected a unit vector")
        for dof in b["dof"]:
            if dof not in _ROT_DOFS:
                raise MocapParseError(path, b["dof_line"], f"dof {dof!r} of bone {name} is not supported; expected rx, ry, rz")
        bones[name] = AsfBone(
            name=name,
            direction=d / norm if norm > 0 else d,
            length=float(b["length"]),
            axis=b.get("axis", np.zeros(3)) * to_rad,
            axis_order=b.get("axis_order", "XYZ"),
            dofs=list(b["dof"]),
            limits=[(lo * to_rad, hi * to_rad) for lo, hi in b["limits"]],
            line=b["line"],
        )
    hier_line = next((ln for ln, t in lines if t[0].lower() == ":hierarchy"), last_line)
    placed: set[str] = set()
    for parent, kids in children.items():
        if parent != "root" and parent not in bones:
            raise MocapParseError(path, hier_line, f"hierarchy names parent {parent!r}, which is not a bone; expected 'root' or a bone")
        for kid in kids:
            if kid not in bones:
                raise MocapParseError(path, hier_line, f"hierarchy names child {kid!r}, which is not a bone of ':bonedata'")
            if kid in placed:
                raise MocapParseError(path, hier_line, f"bone {kid!r} has two parents in the hierarchy; expected one")
            placed.add(kid)
    skel = AsfSkeleton(path, length_unit, angle_deg, root_order, root_axis, root_pos, root_ori * to_rad, bones, children)
    reached = skel.order()
    if len(reached) != len(bones):
        missing = sorted(set(bones) - set(reached))
        raise MocapParseError(path, hier_line, f"bones {missing} are not reachable from 'root' in the hierarchy")
    return skel


# --------------------------------------------------------------------------- AMC


def _amc_header(path: str, data: bytes) -> tuple[int, int, bool | None]:
    """Byte offset and line number where frames start, and the ':DEGREES'/':RADIANS' flag."""
    pos, line, degrees = 0, 0, None
    while pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        text = data[pos:end].strip()
        if text and not text.startswith(b"#") and not text.startswith(b":"):
            return pos, line + 1, degrees
        if text.upper().startswith(b":DEG"):
            degrees = True
        elif text.upper().startswith(b":RAD"):
            degrees = False
        pos, line = end + 1, line + 1
    raise MocapParseError(path, line, "no frames after the header (truncated file?); expected a frame number line")


def _is_frame_number(tok: bytes) -> bool:
    return tok.isdigit()


def _layout(skel: AsfSkeleton) -> dict[str, int]:
    n = {b: len(bone.dofs) for b, bone in skel.bones.items()}
    n["root"] = len(skel.root_order)
    return n


def _parse_amc_fast(body: bytes, counts: np.ndarray, skel: AsfSkeleton) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
    """Vectorised reading when every frame lists the same bones in the same order as the first.

    Returns None when that does not hold or anything is off; the exact parser then
    reads the file and reports the first problem with its line.
    """
    rows = np.flatnonzero(counts)
    if rows.size == 0:
        return None
    tokens = body.split()
    starts = np.cumsum(counts) - counts  # first token index of each line
    if counts[rows[0]] != 1 or not _is_frame_number(tokens[starts[rows[0]]]):
        return None
    ndof = _layout(skel)
    names: list[bytes] = []
    for r in rows[1:]:
        tok = tokens[starts[r]]
        if counts[r] == 1 and _is_frame_number(tok):
            break
        name = tok.decode("latin-1")
        if name not in ndof or counts[r] != 1 + ndof[name] or tok in names:
            return None
        names.append(tok)
    P = 1 + len(names)
    required = {b for b, n in ndof.items() if n > 0}
    if not required <= {n.decode("latin-1") for n in names} or rows.size % P:
        return None
    T = rows.size // P
    grid = rows.reshape(T, P)
    pattern = np.array([1] + [1 + ndof[n.decode("latin-1")] for n in names])
    if not np.array_equal(counts[grid], np.broadcast_to(pattern, (T, P))):
        return None
    tok_arr = np.array(tokens, dtype=object)
    first_tok = starts[grid]  # (T, P)
    if not (tok_arr[first_tok[:, 1:]] == np.array(names, dtype=object)[None, :]).all():
        return None
    frame_tok = tok_arr[first_tok[:, 0]]
    if not all(map(_is_frame_number, frame_tok)):
        return None
    frames = frame_tok.astype(np.int64)
    if T > 1 and not np.all(np.diff(frames) == 1):
        return None
    is_value = np.ones(len(tokens), dtype=bool)
    is_value[first_tok.ravel()] = False
    try:
        vals = tok_arr[is_value].astype(np.float64).reshape(T, -1)
    except ValueError:
        return None
    if not (np.isfinite(vals) & (np.abs(vals) <= MAX_ABS_VALUE)).all():
        return None  # the exact parser names the line
    out, col = {}, 0
    for n in names:
        name = n.decode("latin-1")
        out[name] = vals[:, col : col + ndof[name]]
        col += ndof[name]
    return frames, out


def _parse_amc_exact(path: str, body: bytes, first_line: int, skel: AsfSkeleton) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Line-by-line reading with a precise error for the first problem."""
    ndof = _layout(skel)
    required = {b for b, n in ndof.items() if n > 0}
    frames: list[int] = []
    rows: dict[str, list[list[float]]] = {b: [] for b in ndof}
    current: dict[str, list[float]] = {}
    frame_line = first_line

    def close_frame(at_line: int, truncated: bool) -> None:
        missing = sorted(required - set(current))
        if missing:
            hint = " (truncated file?)" if truncated else ""
            raise MocapParseError(
                path, frame_line, f"frame {frames[-1]} lacks bones {missing}{hint}; expected every bone with dofs in each frame"
            )
        for b in ndof:
            rows[b].append(current.get(b, []))

    lines = body.split(b"\n")
    last = max((k for k, raw in enumerate(lines) if raw.strip()), default=-1)
    for k, raw in enumerate(lines):
        toks = raw.split()
        if not toks:
            continue
        ln = first_line + k
        hint = " (truncated file?)" if k == last else ""
        if len(toks) == 1 and _is_frame_number(toks[0]):
            num = int(toks[0])
            if frames:
                close_frame(ln, False)
                if num != frames[-1] + 1:
                    kind = "non-monotonic" if num <= frames[-1] else "skipped"
                    raise MocapParseError(path, ln, f"frame number {num} after {frames[-1]} ({kind}); expected {frames[-1] + 1}")
            frames.append(num)
            current, frame_line = {}, ln
            continue
        name = toks[0].decode("latin-1")
        if not frames:
            raise MocapParseError(path, ln, f"found {name!r} before any frame number; expected a frame number line")
        if name not in ndof:
            raise MocapParseError(path, ln, f"bone {name!r} is not in the skeleton {skel.path}; expected one of {sorted(ndof)}")
        if name in current:
            raise MocapParseError(path, ln, f"bone {name!r} listed twice in frame {frames[-1]}; expected once per frame")
        vals = toks[1:]
        if len(vals) != ndof[name]:
            raise MocapParseError(path, ln, f"bone {name!r} has {len(vals)} values, expected {ndof[name]} (its dofs in the ASF){hint}")
        nums = []
        for v in vals:
            try:
                nums.append(float(v))
            except ValueError:
                raise MocapParseError(path, ln, f"found {v.decode('latin-1')[:40]!r} for bone {name!r}, expected a number{hint}") from None
        if not all(math.isfinite(v) for v in nums):
            raise MocapParseError(path, ln, f"bone {name!r} has a non-finite value {vals}; expected finite numbers")
        for v in nums:
            check_value(path, ln, v, f"value of bone {name!r}")
        current[name] = nums
    if not frames:
        raise MocapParseError(path, first_line, "no frame number line; expected frames after the header")
    close_frame(first_line + len(lines), True)
    return np.array(frames, dtype=np.int64), {
        b: np.array(v, dtype=np.float64).reshape(len(frames), ndof[b]) for b, v in rows.items() if b in required
    }


def parse_amc(path: str | os.PathLike[str], skel: AsfSkeleton) -> AmcFrames:
    """Read AMC frames against a skeleton.

    Args:
        path: the .amc file.
        skel: its ASF skeleton (bone names and dof counts).

    Returns:
        Frame numbers and per-bone values (every bone with dofs present).

    Raises:
        MocapParseError: empty/binary file, a bone not in the ASF, a wrong value
            count, a frame lacking bones (also a truncated last frame),
            non-consecutive frame numbers, non-numeric or non-finite values.
    """
    path = os.fspath(path)
    data = read_checked(path)
    start, first_line, degrees = _amc_header(path, data)
    body = data[start:]
    fast = _parse_amc_fast(body, line_token_counts(body), skel)
    frames, values = fast if fast is not None else _parse_amc_exact(path, body, first_line, skel)
    return AmcFrames(path, frames, values, skel.angle_in_degrees if degrees is None else degrees)


# --------------------------------------------------------------------------- FK


def _acclaim_rotation(angles: np.ndarray, dofs: list[str]) -> np.ndarray:
    """(T, 3, 3) rotation of dof angles (T, n) radians, first listed dof applied first."""
    if not dofs:
        return np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3))
    return euler_matrix(angles[..., ::-1], "".join(d[1] for d in reversed(dofs)))


def load_asf_amc(
    amc_path: str | os.PathLike[str],
    asf: str | os.PathLike[str] | AsfSkeleton,
    unit: str | float | None = None,
    fps: float = 120.0,
) -> Motion:
    """Read an AMC motion with its ASF skeleton into a `Motion` (metres, camera frame).

    Args:
        amc_path: the .amc file.
        asf: the .asf file or an already parsed skeleton.
        unit: None to use the ASF ':units length' (the normal case), or a name
            of `LENGTH_UNITS` / metres per file unit to override it.
        fps: the capture rate; AMC files do not carry one (CMU: 120).

    Returns:
        Motion at `fps`, joints
        'root', every bone at its start, and `<bone>_end` for leaf bones.

    Raises:
        MocapParseError: see `parse_asf` and `parse_amc`.
    """
    skel = asf if isinstance(asf, AsfSkeleton) else parse_asf(asf)
    amc = parse_amc(amc_path, skel)
    to_rad = math.pi / 180.0 if amc.angle_in_degrees else 1.0
    scale = skel.unit_scale if unit is None else unit_scale_of(unit)
    T = amc.frame_numbers.size

    names, parents, offs, ends = ["root"], [-1], [skel.root_position.copy()], []
    root_vals = amc.values["root"]
    root_t = skel.root_position[None, :].repeat(T, 0)
    for a_i, a in enumerate("xyz"):
        if f"t{a}" in skel.root_order:
            root_t[:, a_i] = root_vals[:, skel.root_order.index(f"t{a}")]
    root_rot_dofs = [d for d in skel.root_order if d.startswith("r")]
    M = _acclaim_rotation(root_vals[:, [skel.root_order.index(d) for d in root_rot_dofs]] * to_rad, root_rot_dofs)
    C = euler_matrix(skel.root_orientation[::-1], skel.root_axis_order[::-1])
    pos_list, rot_list = [root_t], [C @ M @ C.T]

    joint_of: dict[str, int] = {"root": 0}
    tip_of: dict[str, np.ndarray] = {"root": root_t}  # (T, 3) where a child of this node starts
    parent_of = {kid: p for p, kids in skel.children.items() for kid in kids}
    for b in skel.order():
        bone = skel.bones[b]
        p = parent_of[b]
        C = euler_matrix(bone.axis[::-1], bone.axis_order[::-1])
        if bone.dofs:
            M = _acclaim_rotation(amc.values[b] * to_rad, bone.dofs)
            W = rot_list[joint_of[p]] @ (C @ M @ C.T)
        else:
            W = rot_list[joint_of[p]].copy()
        start = tip_of[p]
        vec = bone.length * bone.direction
        joint_of[b] = len(names)
        names.append(b)
        parents.append(joint_of[p])
        offs.append(np.zeros(3) if p == "root" else skel.bones[p].length * skel.bones[p].direction)
        pos_list.append(start)
        rot_list.append(W)
        tip_of[b] = start + np.einsum("tij,j->ti", W, vec)
        if not skel.children.get(b):
            ends.append(len(names))
            names.append(f"{b}_end")
            parents.append(joint_of[b])
            offs.append(vec)
            pos_list.append(tip_of[b])
            rot_list.append(W)

    positions, rotations, offsets = to_camera(
        np.stack(pos_list, 1) * scale, np.stack([np.broadcast_to(r, (T, 3, 3)) for r in rot_list], 1), np.stack(offs) * scale
    )
    return Motion(
        fps=fps,
        joint_names=names,
        parents=parents,
        positions=positions,
        rotations=rotations,
        offsets=offsets,
        end_sites=ends,
        source=os.fspath(amc_path),
        unit_scale=scale,
        source_format="asf/amc",
    )
