"""The `Motion` container shared by all mocap readers, and its resampling.

A `Motion` is what every reader (ASF/AMC, BVH) returns and what retargeting
consumes: per-frame global positions and rotations of the source skeleton's
joints (bone tips included as extra joints), in metres and in the camera frame
of DESIGN.md. Source files are Y-up; the readers convert once, at load time,
with `SOURCE_TO_CAMERA = diag(1, -1, -1)` (a 180 degree turn about x, so the
frame stays right-handed): an upright source person has the head towards -y,
and one facing +z in the source faces -z, i.e. the camera. The module also
holds the small rotation helpers (Euler products, quaternions, slerp) and the
byte-level helpers the readers use to check a file before parsing it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import MocapParseError

__all__ = [
    "Motion",
    "SOURCE_TO_CAMERA",
    "axis_rotation",
    "euler_matrix",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "slerp",
]

SOURCE_TO_CAMERA: np.ndarray = np.diag([1.0, -1.0, -1.0])
"""(3, 3) rotation taking Y-up mocap coordinates to the camera frame: (x, y, z)_cam = (x, -y, -z)_src."""


# --------------------------------------------------------------------------- rotations


def axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """Right-handed rotation matrices about one coordinate axis.

    Args:
        axis: 'x', 'y' or 'z' (either case).
        angle: (...,) radians.

    Returns:
        (..., 3, 3) float64 matrices R with R @ v rotating column vectors v.
    """
    angle = np.asarray(angle, dtype=np.float64)
    a = axis.lower()
    if a not in ("x", "y", "z"):
        raise ValueError(f"rotation axis must be 'x', 'y' or 'z', got {axis!r}")
    i = "xyz".index(a)
    j, k = (i + 1) % 3, (i + 2) % 3  # the plane rotated, in right-handed order
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., j, k] = -s
    out[..., k, j] = s
    return out


def euler_matrix(angles: np.ndarray, axes: str) -> np.ndarray:
    """Product of single-axis rotations taken in the order the axes are listed.

    `euler_matrix(a, "ZXY") = Rz(a[..., 0]) @ Rx(a[..., 1]) @ Ry(a[..., 2])`:
    intrinsic rotations in listed order (the BVH channel convention). For the
    Acclaim convention (first listed axis applied first) pass the reversed axes
    and angles.

    Args:
        angles: (..., n) radians, one column per letter of `axes`.
        axes: n letters from 'xyzXYZ'; n may be 0.

    Returns:
        (..., 3, 3) float64 rotation matrices.
    """
    angles = np.asarray(angles, dtype=np.float64)
    if angles.shape[-1] != len(axes):
        raise ValueError(f"got {angles.shape[-1]} angle columns for axes {axes!r}")
    if not axes:
        return np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    out = axis_rotation(axes[0], angles[..., 0])
    for i in range(1, len(axes)):
        out = out @ axis_rotation(axes[i], angles[..., i])
    return out


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) of rotation matrices, w >= 0.

    Uses the largest of the four candidate denominators per matrix so the
    result is accurate for every rotation (no branch is singular).

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) float64 quaternions.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2), each from the trace and one diagonal entry
    sq = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(sq, axis=-1)
    d21, d12 = R[..., 2, 1], R[..., 1, 2]
    d02, d20 = R[..., 0, 2], R[..., 2, 0]
    d10, d01 = R[..., 1, 0], R[..., 0, 1]
    # row i: 4 * q_i * (w, x, y, z)
    cand = np.stack(
        [
            np.stack([sq[..., 0], d21 - d12, d02 - d20, d10 - d01], -1),
            np.stack([d21 - d12, sq[..., 1], d01 + d10, d02 + d20], -1),
            np.stack([d02 - d20, d01 + d10, sq[..., 2], d12 + d21], -1),
            np.stack([d10 - d01, d02 + d20, d12 + d21, sq[..., 3]], -1),
        ],
        -2,
    )
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions (w, x, y, z); the input is normalised first.

    Args:
        q: (..., 4) quaternions.

    Returns:
        (..., 3, 3) float64 rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc.

    Args:
        q0, q1: (..., 4) unit quaternions (w, x, y, z).
        w: (...,) weights in [0, 1]; 0 gives q0, 1 gives q1.

    Returns:
        (..., 4) unit quaternions.
    """
    w = np.asarray(w, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # q and -q are the same rotation: take the short way
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / safe)
    b = np.where(small, w, np.sin(w * theta) / safe)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- container


@dataclass
class Motion:
    """Global joint trajectories of one clip, metres, camera frame (numpy float64).

    Joints are the source skeleton's joints in parent-before-child order plus one
    extra joint per bone tip (BVH End Site, tip of an ASF leaf bone), named
    `<parent>_end`. A joint's position is its pivot; its rotation turns the
    joint's rest (all channels zero) directions into the current ones, so for a
    rigid joint k with parent p:
    `positions[:, k] = positions[:, p] + rotations[:, p] @ offsets[k]`.
    Some joints may coincide (zero offsets, e.g. CMU `lhipjoint` at the root).

    Attributes:
        fps: frames per second.
        joint_names: (K,) source names; bone tips are `<parent>_end`.
        parents: (K,) parent index, -1 for a root; parents[k] < k.
        positions: (T, K, 3) float64 global positions, metres, camera frame.
        rotations: (T, K, 3, 3) float64 global rotations relative to the rest
            pose, camera frame (identity where all channels are zero; a bone
            tip carries its parent's rotation).
        offsets: (K, 3) float64 rest offsets from the parent joint, metres,
            camera frame (a root's entry is its rest position).
        end_sites: indices of the bone-tip joints.
        source: the file the motion was read from.
        unit_scale: metres per source length unit that was applied.
        source_format: 'asf/amc' or 'bvh'.
    """

    fps: float
    joint_names: list[str]
    parents: list[int]
    positions: np.ndarray
    rotations: np.ndarray
    offsets: np.ndarray
    end_sites: list[int] = field(default_factory=list)
    source: str = ""
    unit_scale: float = 1.0
    source_format: str = ""

    def __post_init__(self) -> None:
        K = len(self.joint_names)
        self.positions = np.asarray(self.positions, dtype=np.float64)
        self.rotations = np.asarray(self.rotations, dtype=np.float64)
        self.offsets = np.asarray(self.offsets, dtype=np.float64)
        self.parents = [int(p) for p in self.parents]
        self.end_sites = [int(e) for e in self.end_sites]
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be a positive finite number, got {self.fps!r}")
        self.fps = float(self.fps)
        if len(self.parents) != K:
            raise ValueError(f"parents has {len(self.parents)} entries, expected {K} (one per joint)")
        for k, p in enumerate(self.parents):
            if not -1 <= p < k:
                raise ValueError(f"parents[{k}] = {p}: expected -1 or an index below {k}")
        if self.positions.ndim != 3 or self.positions.shape[1:] != (K, 3):
            raise ValueError(f"positions has shape {self.positions.shape}, expected (T, {K}, 3)")
        T = self.positions.shape[0]
        if self.rotations.shape != (T, K, 3, 3):
            raise ValueError(f"rotations has shape {self.rotations.shape}, expected ({T}, {K}, 3, 3)")
        if self.offsets.shape != (K, 3):
            raise ValueError(f"offsets has shape {self.offsets.shape}, expected ({K}, 3)")
        if any(not 0 <= e < K for e in self.end_sites):
            raise ValueError(f"end_sites {self.end_sites} hold an index outside 0..{K - 1}")
        # the poses after FK: a value the readers let through must still never yield NaN joints
        for name, arr in (("positions", self.positions), ("rotations", self.rotations), ("offsets", self.offsets)):
            bad = ~np.isfinite(arr)
            if bad.any():
                at = np.argwhere(bad)[0]
                where = f"frame {int(at[0])}, joint {self.joint_names[int(at[1])]!r}" if arr.ndim >= 3 else \
                    f"joint {self.joint_names[int(at[0])]!r}"
                raise MocapParseError(self.source or "<motion>", None,
                                      f"{name} after forward kinematics are not finite at {where}; "
                                      f"expected finite poses (damaged or absurd channel values?)")

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.positions.shape[0])

    @property
    def num_joints(self) -> int:
        """K, the number of joints (bone tips included)."""
        return len(self.joint_names)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return max(self.num_frames - 1, 0) / self.fps

    def __len__(self) -> int:
        return self.num_frames

    def joint_index(self, name: str) -> int:
        """Index of a joint by its source name; KeyError naming the choices if absent."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r} in {self.source or 'motion'}; joints: {self.joint_names}") from None

    def bone_lengths(self) -> np.ndarray:
        """Per-frame distance of every joint from its parent.

        Returns:
            (T, K) float64 metres; 0 for roots.
        """
        par = np.array([max(p, 0) for p in self.parents])
        d = np.linalg.norm(self.positions - self.positions[:, par], axis=-1)
        d[:, [k for k, p in enumerate(self.parents) if p < 0]] = 0.0
        return d

    def __getitem__(self, index: slice | int | np.ndarray | list[int]) -> Motion:
        """Frames as a new Motion (an int keeps a length-1 frame axis); fps is unchanged."""
        if isinstance(index, (int, np.integer)):
            i = int(index) + (self.num_frames if index < 0 else 0)
            if not 0 <= i < self.num_frames:
                raise IndexError(f"frame {int(index)} out of range for {self.num_frames} frames")
            index = slice(i, i + 1)
        return replace(self, positions=self.positions[index].copy(), rotations=self.rotations[index].copy())

    def resample(self, fps: float = 30.0) -> Motion:
        """The clip at another frame rate, spanning the same time from the first frame.

        Output frame j is at time j / fps; frames run while that time is within
        the clip (n = floor((T - 1) * fps / self.fps) + 1). When every output
        time falls on a source frame (e.g. 120 -> 30 fps) the frames are picked
        exactly. Otherwise global rotations are slerped between the two
        neighbouring frames, root positions and joint-local translations are
        interpolated linearly, and positions are rebuilt along the chain, so
        bone lengths stay exactly those of the source (no chord shrinking).

        Args:
            fps: target frames per second, > 0.

        Returns:
            A new Motion with `fps` set to the target.
        """
        if not (isinstance(fps, (int, float, np.floating, np.integer)) and np.isfinite(fps) and fps > 0):
            raise ValueError(f"target fps must be a positive finite number, got {fps!r}")
        fps = float(fps)
        T = self.num_frames
        if T == 0:
            return replace(self, fps=fps)
        ratio = self.fps / fps  # source frames per output frame
        n = int(np.floor((T - 1) / ratio + 1e-9)) + 1
        t = np.arange(n, dtype=np.float64) * ratio
        i0 = np.floor(t + 1e-9).astype(np.int64)
        w = t - i0
        w[np.abs(w) < 1e-9] = 0.0
        i0 = np.clip(i0, 0, T - 1)
        i1 = np.minimum(i0 + 1, T - 1)
        if not np.any(w):
            return replace(self, fps=fps, positions=self.positions[i0].copy(), rotations=self.rotations[i0].copy())

        K = self.num_joints
        quat = matrix_to_quaternion(self.rotations)  # (T, K, 4)
        rot = quaternion_to_matrix(slerp(quat[i0], quat[i1], np.broadcast_to(w[:, None], (n, K))))
        pos = np.empty((n, K, 3))
        for k, p in enumerate(self.parents):
            if p < 0:
                pos[:, k] = (1 - w[:, None]) * self.positions[i0, k] + w[:, None] * self.positions[i1, k]
                continue
            # translation in the parent's frame: constant for rigid joints, so interpolating it keeps lengths
            rel = self.positions[:, k] - self.positions[:, p]
            local = np.einsum("tji,tj->ti", self.rotations[:, p], rel)
            loc = (1 - w[:, None]) * local[i0] + w[:, None] * local[i1]
            pos[:, k] = pos[:, p] + np.einsum("tij,tj->ti", rot[:, p], loc)
        return replace(self, fps=fps, positions=pos, rotations=rot)


# --------------------------------------------------------------------------- reader helpers

_TEXT_BYTES = bytes(range(32, 127)) + bytes(range(128, 256)) + b"\t\n\r\x0b\x0c"


def read_checked(path: str | os.PathLike[str]) -> bytes:
    """Bytes of a text mocap file, refusing missing, empty and binary files.

    Args:
        path: the file.

    Returns:
        The raw bytes (ASCII text; other bytes above 0x7f are left for the
        parser, which rejects them where a number or keyword is expected).

    Raises:
        MocapParseError: the file is missing, empty (only whitespace), or holds
            control bytes (NUL etc.), with the line of the first one.
    """
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise MocapParseError(path, None, f"cannot read file: {exc.strerror or exc}") from exc
    if not data.strip():
        raise MocapParseError(path, 1, "file is empty; expected a text motion-capture file")
    bad = data.translate(None, delete=_TEXT_BYTES)
    if bad:
        pos = min(data.index(bytes([c])) for c in set(bad))
        raise MocapParseError(
            path,
            data.count(b"\n", 0, pos) + 1,
            f"binary data (byte 0x{data[pos]:02x} at offset {pos}); expected a text motion-capture file",
        )
    return data


def line_token_counts(buf: bytes) -> np.ndarray:
    """Number of whitespace-separated tokens on every line, vectorised.

    Args:
        buf: ASCII text; lines end with '\\n' ('\\r' counts as whitespace).

    Returns:
        (buf.count(b'\\n') + 1,) int64 counts, same tokens as `bytes.split()`.
    """
    b = np.frombuffer(buf, dtype=np.uint8)
    n_lines = buf.count(b"\n") + 1
    if b.size == 0:
        return np.zeros(n_lines, dtype=np.int64)
    space = (b == 32) | ((b >= 9) & (b <= 13))
    start = ~space
    start[1:] &= space[:-1]
    # tokens started before each newline, differenced: a per-line count without a per-byte line index
    seen = np.cumsum(start, dtype=np.int64)
    return np.diff(np.concatenate(([0], seen[np.flatnonzero(b == 10)], seen[-1:])))


LENGTH_UNITS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,  # CMU ASF/BVH: the ASF ':units length 0.45' convention, 1 unit = 1/0.45 inch
}
"""Metres per unit of the length units a reader accepts by name."""


def unit_scale_of(unit: str | float) -> float:
    """Metres per source unit for a unit name of `LENGTH_UNITS` or a positive number.

    Raises:
        ValueError: an unknown name or a non-positive / non-finite number.
    """
    if isinstance(unit, str):
        try:
            return LENGTH_UNITS[unit.lower()]
        except KeyError:
            raise ValueError(f"unknown length unit {unit!r}; expected one of {sorted(LENGTH_UNITS)} or metres per unit") from None
    scale = float(unit)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"unit scale must be a positive number of metres per unit, got {unit!r}")
    return scale


def to_camera(positions: np.ndarray, rotations: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply `SOURCE_TO_CAMERA` (A = diag(1, -1, -1)) to Y-up data.

    Positions and offsets become A @ p; rotations become A @ R @ A^T, so the
    chain relation p_k = p_parent + R_parent @ offset_k still holds.

    Args:
        positions: (T, K, 3); rotations: (T, K, 3, 3); offsets: (K, 3).

    Returns:
        The three arrays in the camera frame (new arrays).
    """
    a = np.diag(SOURCE_TO_CAMERA)
    return positions * a, rotations * (a[:, None] * a[None, :]), offsets * a
