"""Kinematic pose-indexed depth features of the paper's Eq. 6-8.

A feature is a pair of probes, each a 3D offset attached to a joint's frame in the
canonical (q = 0) pose. Under the current pose estimate the offsets move with the
joints' world transforms (`x = p_i + R_i @ offset`, Eq. 7), are projected into the
depth image, and the feature is the difference of the two depths read there
(Eq. 6). Half of the features use the same joint for both probes (unary), half two
different joints (binary); offsets are uniform in a ball whose radius adapts to the
body part (Eq. 8, see `joint_probe_radii`). `mode="relative"` (an extension, the
cascade's default) replaces each probe's depth by its clamped distance to the
surface behind it, `clamp(d - z_probe, +-clip)`, before differencing: the value
then says where the body lies relative to the current estimate, which generalised
better to unseen clips (`combine_probes`).

The module keeps pure tensor functions (`probe_points`, `project_probes`,
`read_image`, `features_from_image`), which the scripted model calls, apart from the
eager helpers (`FeatureSpec`, `sample_features`, `CompactDepth`, `compute_features`)
used in training. Depth can be read from full in-memory images `(B, H, W)` or
straight from the dataset's compact storage (per-frame foreground bounding box in a
flat uint16 millimetre array), which never builds full images.
"""

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from .. import BACKGROUND
from ..skeleton.definition import DEFAULT_LENGTHS, DEFAULT_RADII, LENGTH_NAMES, RADIUS_NAMES, Skeleton

# --------------------------------------------------------------------------- Eq. 8
# Each anchor joint belongs to one body part; the part's (bone length, segment
# radius) pair sets its probe radius relative to the limbs (the criterion radius).
_ROOT_PART_JOINTS = ("root",)
_TORSO_PART_JOINTS = ("upperback", "head", "lclavicle", "rclavicle")
_ROOT_PART = ("lowerback", "abdomen")  # root -> upperback segment, its girth
_TORSO_PART = ("upperback", "chest")  # upperback -> neck segment, its girth
_LIMB_PARTS = (("humerus", "upperarm"), ("radius", "forearm"), ("femur", "thigh"), ("tibia", "shin"))


def _part_product(length: str, radius: str, lengths: Sequence[float], radii: Sequence[float]) -> float:
    return float(lengths[LENGTH_NAMES.index(length)]) * float(radii[RADIUS_NAMES.index(radius)])


def part_radius_ratios(bones: Optional[Tensor] = None) -> Dict[str, float]:
    """Eq. 8's ratios `Bl * Br / (Bl^l * Br^l)` for the root and torso parts.

    The limb reference `Bl^l * Br^l` is the mean of `length * radius` over the four
    long limb bones (humerus/upper arm, radius/forearm, femur/thigh, tibia/shin).
    The root part is the lower back (root to upperback) with the abdomen radius, the
    torso part the upper back with the chest radius. With the default bones the
    ratios are 1.565 (root) and 2.269 (torso), so a 100 mm criterion gives probe
    balls of 156.5 mm and 226.9 mm.

    Args:
        bones: (n_bones,) lengths then radii, metres; the default adult if None.

    Returns:
        {"root": ratio, "torso": ratio, "limb": 1.0}
    """
    if bones is None:
        lengths, radii = list(DEFAULT_LENGTHS), list(DEFAULT_RADII)
    else:
        b = [float(v) for v in bones.reshape(-1).tolist()]
        lengths, radii = b[: len(LENGTH_NAMES)], b[len(LENGTH_NAMES):]
    limb = sum(_part_product(l, r, lengths, radii) for l, r in _LIMB_PARTS) / len(_LIMB_PARTS)
    return {
        "root": _part_product(*_ROOT_PART, lengths, radii) / limb,
        "torso": _part_product(*_TORSO_PART, lengths, radii) / limb,
        "limb": 1.0,
    }


def joint_probe_radii(skeleton: Skeleton, probe_radius: float, bones: Optional[Tensor] = None) -> Tensor:
    """Probe-ball radius per anchor joint (Eq. 8), metres.

    `root` uses the root-part ratio, upperback/head/clavicles the torso-part ratio,
    every limb joint (humeri, radii, hands, femurs, tibiae, feet, toes and end
    sites) the criterion `probe_radius` itself.

    Returns:
        (J,) float32.
    """
    ratio = part_radius_ratios(bones)
    out = []
    for name in skeleton.joint_names:
        part = "root" if name in _ROOT_PART_JOINTS else "torso" if name in _TORSO_PART_JOINTS else "limb"
        out.append(probe_radius * ratio[part])
    return torch.tensor(out, dtype=torch.float32)


# ----------------------------------------------------------------------- the spec
@dataclass
class FeatureSpec:
    """F pose-indexed features: two probes, each an offset in a joint's canonical frame.

    Attributes:
        joint_a, joint_b: (F,) long anchor joint of each probe.
        offset_a, offset_b: (F, 3) float32 offsets in the anchor's local frame
            (equal to the world axes in the canonical pose q = 0), metres.
    """

    joint_a: Tensor
    joint_b: Tensor
    offset_a: Tensor
    offset_b: Tensor

    def __post_init__(self) -> None:
        F = self.joint_a.shape[0]
        for name, t, shape in (("joint_b", self.joint_b, (F,)), ("offset_a", self.offset_a, (F, 3)),
                               ("offset_b", self.offset_b, (F, 3))):
            if tuple(t.shape) != shape:
                raise ValueError(f"FeatureSpec.{name} must have shape {shape}, got {tuple(t.shape)}")
        self.joint_a = self.joint_a.long()
        self.joint_b = self.joint_b.long()
        self.offset_a = self.offset_a.float()
        self.offset_b = self.offset_b.float()

    def __len__(self) -> int:
        return int(self.joint_a.shape[0])

    def subset(self, index: Tensor) -> "FeatureSpec":
        """The features at `index` (e.g. only those a forest uses)."""
        return FeatureSpec(self.joint_a[index], self.joint_b[index], self.offset_a[index], self.offset_b[index])

    def tensors(self) -> Dict[str, Tensor]:
        return {"joint_a": self.joint_a, "joint_b": self.joint_b, "offset_a": self.offset_a,
                "offset_b": self.offset_b}


def candidate_joints(skeleton: Skeleton, group: str) -> List[int]:
    """Anchor joints of a stage: the group's joints and their parents, sorted."""
    if group not in skeleton.group_joints:
        raise ValueError(f"unknown group {group!r}; expected one of {sorted(skeleton.group_joints)}")
    parents = skeleton.parents.tolist()
    js = set(skeleton.group_joints[group])
    js |= {parents[j] for j in list(js) if parents[j] >= 0}
    return sorted(js)


def _uniform_ball(n: int, radius: Tensor, generator: Optional[torch.Generator]) -> Tensor:
    d = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
    r = torch.rand(n, generator=generator, dtype=torch.float64).pow(1.0 / 3.0)
    return (d * (r * radius.double()).unsqueeze(1)).float()


def sample_features(
    skeleton: Skeleton,
    group: str,
    n_features: int,
    probe_radius: float = 0.1,
    unary_fraction: float = 0.5,
    generator: Optional[torch.Generator] = None,
) -> FeatureSpec:
    """Draw a stage's features (paper §4.2.2, Eq. 8).

    Anchors come from `candidate_joints(skeleton, group)`. A fraction
    `unary_fraction` of the features (rounded) use one joint for both probes; the
    others a pair of distinct joints, uniformly among ordered pairs. Each offset is
    uniform in the ball of its anchor's radius (`joint_probe_radii`).

    Args:
        skeleton: the skeleton.
        group: stage group name (`root`, `torso`, `left_arm`, ...).
        n_features: F > 0.
        probe_radius: the limbs' (criterion) radius of Eq. 8, metres, > 0.
        unary_fraction: in [0, 1].
        generator: the only source of randomness.

    Returns:
        FeatureSpec with F features.
    """
    if n_features <= 0:
        raise ValueError(f"n_features must be > 0, got {n_features}")
    if not probe_radius > 0:
        raise ValueError(f"probe_radius must be > 0 metres, got {probe_radius}")
    if not 0.0 <= unary_fraction <= 1.0:
        raise ValueError(f"unary_fraction must be in [0, 1], got {unary_fraction}")
    cand = torch.tensor(candidate_joints(skeleton, group), dtype=torch.long)
    n_unary = int(round(n_features * unary_fraction))
    if cand.numel() < 2:
        n_unary = n_features
    n_bin = n_features - n_unary
    ja = torch.empty(n_features, dtype=torch.long)
    jb = torch.empty(n_features, dtype=torch.long)
    u = cand[torch.randint(cand.numel(), (n_unary,), generator=generator)]
    ja[:n_unary], jb[:n_unary] = u, u
    if n_bin:
        C = cand.numel()
        first = torch.randint(C, (n_bin,), generator=generator)
        # second != first: draw from C - 1 and skip over first.
        second = torch.randint(C - 1, (n_bin,), generator=generator)
        second = second + (second >= first).long()
        ja[n_unary:], jb[n_unary:] = cand[first], cand[second]
    radii = joint_probe_radii(skeleton, probe_radius)
    oa = _uniform_ball(n_features, radii[ja], generator)
    ob = _uniform_ball(n_features, radii[jb], generator)
    return FeatureSpec(ja, jb, oa, ob)


# ------------------------------------------------------------ pure tensor functions
def probe_matrix(joint_a: Tensor, joint_b: Tensor, offset_a: Tensor, offset_b: Tensor) -> Tuple[Tensor, Tensor]:
    """Coefficients turning stacked anchor-joint transforms into probe points.

    Only the U distinct anchor joints enter. With `M[b, c, 4 u + k] = R[b, anchors[u],
    c, k]` (k < 3) and `p[b, anchors[u], c]` (k = 3), the probe points are `M @ A`:
    one small matmul for all 2F probes.

    Returns:
        anchors: (U,) long distinct anchor joints.
        A: (4 U, 2 F) float32; columns 0..F-1 are the `a` probes, F..2F-1 the `b` probes.
    """
    joints = torch.cat([joint_a, joint_b])
    anchors, slot = torch.unique(joints, sorted=True, return_inverse=True)
    off = torch.cat([offset_a, offset_b], 0).float()
    n = joints.shape[0]
    A = torch.zeros(anchors.shape[0], 4, n, dtype=off.dtype, device=off.device)
    cols = torch.arange(n, device=off.device)
    A[slot, 0, cols] = off[:, 0]
    A[slot, 1, cols] = off[:, 1]
    A[slot, 2, cols] = off[:, 2]
    A[slot, 3, cols] = 1.0
    return anchors, A.reshape(4 * anchors.shape[0], n)


def probe_points(R: Tensor, p: Tensor, anchors: Tensor, A: Tensor) -> Tensor:
    """World probe positions `p_i + R_i @ offset` for all probes.

    Args:
        R: (B, J, 3, 3) joint world rotations. p: (B, J, 3) joint positions.
        anchors: (U,) long. A: (4 U, P) from `probe_matrix`.

    Returns:
        (3, B, P) probe coordinates x, y, z (coordinate first, so each is contiguous), metres.
    """
    B = p.shape[0]
    M = torch.cat([R[:, anchors], p[:, anchors].unsqueeze(-1)], -1)  # (B, U, 3, 4)
    M = M.permute(2, 0, 1, 3).reshape(3 * B, 4 * anchors.shape[0])
    return torch.mm(M.to(A.dtype), A).view(3, B, A.shape[1])


def project_probes(X: Tensor, intrinsics: Tensor, height: int, width: int) -> Tuple[Tensor, Tensor, Tensor]:
    """Nearest pixel of each probe.

    Args:
        X: (3, B, P) points in the camera frame.
        intrinsics: (4,) fx, fy, cx, cy.
        height, width: image size.

    Returns:
        u, v: (B, P) long pixel column / row (floor(x + 0.5), clamped into the image);
        inside: (B, P) bool, False for probes behind the camera or off the image.
    """
    x, y, z = X[0], X[1], X[2]
    front = z > 1e-6
    zs = torch.where(front, z, torch.ones_like(z))
    uf = torch.floor(intrinsics[0] * x / zs + intrinsics[2] + 0.5)
    vf = torch.floor(intrinsics[1] * y / zs + intrinsics[3] + 0.5)
    inside = front & (uf >= 0) & (uf <= width - 1) & (vf >= 0) & (vf <= height - 1)
    u = uf.clamp(0, width - 1).long()
    v = vf.clamp(0, height - 1).long()
    return u, v, inside


def read_image(depth: Tensor, u: Tensor, v: Tensor, inside: Tensor) -> Tensor:
    """Depth at pixels of full images; `BACKGROUND` where `inside` is False.

    Args:
        depth: (B, H, W) float32 metres. u, v, inside: (B, P).

    Returns:
        (B, P) float32.
    """
    B, H, W = depth.shape
    d = torch.gather(depth.reshape(B, H * W), 1, v * W + u)
    # 100.0 = BACKGROUND, spelled out because TorchScript cannot read module globals.
    return torch.where(inside, d, torch.full_like(d, 100.0))


FEATURE_MODES: Tuple[str, ...] = ("depth_difference", "relative")


def combine_probes(d: Tensor, z: Tensor, mode: int, clip: float) -> Tensor:
    """Feature values from the depths read at the 2F probes.

    Args:
        d: (B, 2 F) depth read at each probe (a probes first).
        z: (B, 2 F) each probe's own depth (camera z).
        mode: 0 = Eq. 6, `d_a - d_b`; 1 = "relative", `c(d_a - z_a) - c(d_b - z_b)` with
            `c` clamping to [-clip, clip]: how far in front of / behind each probe the
            surface is, so the value says where the body lies relative to the current
            estimate (an extension of the paper; see DESIGN notes in cascade.py).
        clip: metres, for mode 1.

    Returns:
        (B, F) float32.
    """
    F = d.shape[1] // 2
    if mode == 1:
        d = (d - z).clamp(-clip, clip)
    return d[:, :F] - d[:, F:]


def features_from_image(
    depth: Tensor, R: Tensor, p: Tensor, anchors: Tensor, A: Tensor, intrinsics: Tensor,
    mode: int = 0, clip: float = 0.5,
) -> Tensor:
    """Eq. 6 for full images (or its relative variant, see `combine_probes`).

    Args:
        depth: (B, H, W) float32 metres. R: (B, J, 3, 3). p: (B, J, 3).
        anchors, A: from `probe_matrix`. intrinsics: (4,) fx, fy, cx, cy.
        mode, clip: see `combine_probes`.

    Returns:
        (B, F) float32.
    """
    X = probe_points(R, p, anchors, A)
    u, v, inside = project_probes(X, intrinsics, depth.shape[1], depth.shape[2])
    d = read_image(depth, u, v, inside)
    return combine_probes(d, X[2], mode, clip)


# ------------------------------------------------------------------ depth sources
class CompactDepth:
    """Read-only view of frames stored as foreground crops in one flat array.

    Frame `n` occupies `flat[offsets[n] : offsets[n] + h_n * w_n]`, the row-major
    crop `bboxes[n] = (x0, y0, w, h)` of an `height x width` image, in units of
    `scale` metres (millimetres: 0.001). Stored values equal to `background_value`,
    zero, or (for uint16 storage) 2**15 and above, and every pixel outside the
    crop, read `BACKGROUND`. `indices` selects which
    stored frames make up this source's batch dimension.

    Args:
        flat: (T,) integer tensor (uint16/int16/int32; a memory-mapped array works).
        offsets: (N,) int64 start of each stored frame in `flat`.
        bboxes: (N, 4) int (x0, y0, w, h) per stored frame.
        height, width: full image size.
        indices: (B,) long stored-frame index of each batch row; all if None.
        scale: metres per stored unit.
        background_value: stored value meaning "no foreground".
    """

    def __init__(self, flat: Tensor, offsets: Tensor, bboxes: Tensor, height: int, width: int,
                 indices: Optional[Tensor] = None, scale: float = 0.001, background_value: int = 0) -> None:
        if flat.dim() != 1:
            raise ValueError(f"flat must be 1-D, got shape {tuple(flat.shape)}")
        if bboxes.dim() != 2 or bboxes.shape[1] != 4 or offsets.shape != bboxes.shape[:1]:
            raise ValueError(f"bboxes must be (N, 4) and offsets (N,), got {tuple(bboxes.shape)} and "
                             f"{tuple(offsets.shape)}")
        self.flat = flat
        self.offsets = offsets.long()
        self.bboxes = bboxes.long()
        self.height, self.width = int(height), int(width)
        self.indices = torch.arange(bboxes.shape[0]) if indices is None else torch.as_tensor(indices).long()
        self.scale = float(scale)
        self.background_value = int(background_value)
        # torch.take has no uint16 kernel: read uint16 storage through an int16 view.
        # Values of 2**15 mm (32.8 m) and above then turn negative; like 0 they are
        # not a depth a Kinect reports, so `raw > 0` rejects them together with the
        # usual background codes 0 and 65535 in one comparison.
        self._flat_view = flat.view(torch.int16) if flat.dtype == torch.uint16 else flat
        self._extra_bg = 0 < self.background_value < 32768
        inv = 1.0 / self.scale
        self._inv_scale: Optional[float] = float(round(inv)) if abs(inv - round(inv)) < 1e-9 * inv else None

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    @property
    def shape(self) -> Tuple[int, int, int]:
        return (len(self), self.height, self.width)

    def select(self, rows: Tensor) -> "CompactDepth":
        """The sub-batch `rows` (indices into this source's batch dimension)."""
        return CompactDepth(self.flat, self.offsets, self.bboxes, self.height, self.width,
                            self.indices[torch.as_tensor(rows).long()], self.scale, self.background_value)

    def read(self, u: Tensor, v: Tensor, inside: Tensor) -> Tensor:
        """Depth at pixels `(u, v)`: (B, P) long each; returns (B, P) float32 metres."""
        bb = self.bboxes[self.indices]  # (B, 4)
        x0, y0, w, h = (bb[:, i: i + 1] for i in range(4))
        cu, cv = u - x0, v - y0
        ok = inside & (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
        idx = self.offsets[self.indices].unsqueeze(1) + cv * w + cu
        return self._gather(idx, ok.clone())

    def _gather(self, idx: Tensor, ok: Tensor) -> Tensor:
        # Arithmetic masking instead of where/masked_fill: those run an order of
        # magnitude slower on random masks, and stored values are always finite.
        if self._flat_view.numel() == 0:
            return torch.full(idx.shape, BACKGROUND)
        raw = torch.take(self._flat_view, idx.mul_(ok))
        ok &= raw > 0
        if self._extra_bg:
            ok &= raw != self.background_value
        okf = ok.to(torch.float32)
        d = raw.to(torch.float32)
        if self._inv_scale is not None:
            # Mask in stored units, where every value is an integer below 2**24 so
            # (d - bg) * ok + bg is exact, then divide by 1/scale (1000 for mm):
            # bit-identical to the dataset reader's `mm / 1000.0`.
            bg = BACKGROUND * self._inv_scale
            return d.sub_(bg).mul_(okf).add_(bg).div_(self._inv_scale)
        return d.mul_(self.scale).sub_(BACKGROUND).mul_(okf).add_(BACKGROUND)

    def read_flat(self, idx: Tensor) -> Tensor:
        """Depth (metres, float32) at absolute positions `idx` of `flat`; `BACKGROUND` for
        stored no-reading codes. Any shape."""
        return self._gather(idx.clone(), torch.ones(idx.shape, dtype=torch.bool))

    def read_points(self, X: Tensor, intrinsics: Tensor) -> Tensor:
        """Depth under camera-frame points, the fast path of training.

        The crop test replaces the image-bounds test (a crop lies inside the image),
        and the pixel arithmetic runs in place on float32 (crop-local indices stay
        far below 2**24, so they are exact).

        Args:
            X: (3, B, P) points, consumed (overwritten). intrinsics: (4,) fx, fy, cx, cy.

        Returns:
            (B, P) float32 metres, `BACKGROUND` off the crop or where nothing was seen.
        """
        bb = self.bboxes[self.indices].to(torch.float32)
        fx, fy, cx, cy = (float(v) for v in intrinsics.tolist())
        x, y, z = X[0], X[1], X[2]
        ok = z > 1e-6
        iz = torch.reciprocal(z.clamp_(min=1e-6))
        cu = x.mul_(iz).mul_(fx).add_(cx + 0.5).floor_().sub_(bb[:, 0:1])
        cv = y.mul_(iz).mul_(fy).add_(cy + 0.5).floor_().sub_(bb[:, 1:2])
        w, h = bb[:, 2:3], bb[:, 3:4]
        ok &= (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
        idx = cv.mul_(w).add_(cu).long().add_(self.offsets[self.indices].unsqueeze(1))
        return self._gather(idx, ok)

    def images(self, rows: Optional[Tensor] = None) -> Tensor:
        """Decompress into full images (tests and previews only): (B, H, W) float32."""
        src = self if rows is None else self.select(rows)
        B = len(src)
        vv, uu = torch.meshgrid(torch.arange(self.height), torch.arange(self.width), indexing="ij")
        u = uu.reshape(1, -1).expand(B, -1)
        v = vv.reshape(1, -1).expand(B, -1)
        d = src.read(u, v, torch.ones_like(u, dtype=torch.bool))
        return d.reshape(B, self.height, self.width)

    @staticmethod
    def from_dataset(ds, rows=None, chunk: int = 4096) -> "CompactDepth":
        """Dense foreground crops of a `data.DepthDataset` split (no full images).

        The dataset stores only foreground pixels plus a packed mask per bounding
        box; features need random access, so each frame's box is expanded once into
        a dense uint16 crop (0 = no reading), about 2 bytes per box pixel
        (~40 KB per frame at 2-3 m), and concatenated.

        Args:
            ds: a `DepthDataset` (its memory-mapped arrays are read directly).
            rows: positions in the split to take (all if None), in order.
            chunk: frames decoded per numpy pass.
        """
        import numpy as np

        from ..data.dataset import _ranges

        sel = np.arange(len(ds), dtype=np.int64) if rows is None else np.asarray(
            rows.numpy() if isinstance(rows, Tensor) else rows, dtype=np.int64)
        frames = ds.indices[sel]
        bbox = np.asarray(ds._bbox[frames]).astype(np.int64)  # y0, x0, h, w
        hw = bbox[:, 2] * bbox[:, 3]
        offsets = np.concatenate([[0], np.cumsum(hw)]).astype(np.int64)
        flat = np.zeros(int(offsets[-1]), dtype=np.uint16)
        for a in range(0, frames.shape[0], chunk):
            fr = frames[a: a + chunk]
            vs, ve = ds._voff[fr], ds._voff[fr + 1]
            ms, me = ds._moff[fr], ds._moff[fr + 1]
            bits = np.unpackbits(np.asarray(ds._mask[_ranges(ms, me - ms)]))
            h = hw[a: a + chunk]
            on = bits[_ranges(8 * (np.cumsum(me - ms) - (me - ms)), h)].astype(bool)
            dense = np.zeros(int(h.sum()), dtype=np.uint16)
            dense[on] = np.asarray(ds._depth[_ranges(vs, ve - vs)])
            flat[offsets[a]: offsets[a] + dense.shape[0]] = dense
        boxes = torch.from_numpy(np.stack([bbox[:, 1], bbox[:, 0], bbox[:, 3], bbox[:, 2]], 1).copy())
        return CompactDepth(torch.from_numpy(flat), torch.from_numpy(offsets[:-1].copy()), boxes,
                            int(ds.height), int(ds.width), scale=0.001, background_value=0)

    @staticmethod
    def from_images(depth: Tensor, scale: float = 0.001) -> "CompactDepth":
        """Compress full images (B, H, W) metres into crops (tests and small in-memory sets)."""
        B, H, W = depth.shape
        fg = depth < BACKGROUND * 0.5
        flats, offs, boxes, pos = [], [], [], 0
        for b in range(B):
            rows = torch.nonzero(fg[b].any(1)).flatten()
            cols = torch.nonzero(fg[b].any(0)).flatten()
            if rows.numel() == 0:
                boxes.append([0, 0, 0, 0])
                offs.append(pos)
                continue
            y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
            crop = depth[b, y0:y1, x0:x1]
            vals = torch.where(crop < BACKGROUND * 0.5, torch.round(crop / scale), torch.zeros_like(crop))
            flats.append(vals.clamp(0, 65535).to(torch.int32).reshape(-1))
            boxes.append([x0, y0, x1 - x0, y1 - y0])
            offs.append(pos)
            pos += flats[-1].numel()
        flat = torch.cat(flats) if flats else torch.zeros(0, dtype=torch.int32)
        return CompactDepth(flat.to(torch.uint16), torch.tensor(offs, dtype=torch.long),
                            torch.tensor(boxes, dtype=torch.long), H, W, scale=scale)


DepthSource = Union[Tensor, CompactDepth]


def source_len(source: DepthSource) -> int:
    return int(source.shape[0]) if isinstance(source, Tensor) else len(source)


def source_select(source: DepthSource, rows: Tensor) -> DepthSource:
    """Rows `rows` of a depth source (a view for compact storage)."""
    return source[rows] if isinstance(source, Tensor) else source.select(rows)


def _intrinsics(camera) -> Tuple[Tensor, int, int]:
    """(fx, fy, cx, cy) tensor and image size of a camera-like object or tensor."""
    if isinstance(camera, Tensor):
        raise TypeError("camera must be a Camera-like object with fx, fy, cx, cy, width, height")
    vals = [float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy")]
    return torch.tensor(vals, dtype=torch.float32), int(camera.height), int(camera.width)


def compute_features(
    spec: FeatureSpec,
    R: Tensor,
    p: Tensor,
    depth_source: DepthSource,
    camera,
    chunk: int = 1024,
    mode: str = "depth_difference",
    clip: float = 0.5,
) -> Tensor:
    """Eq. 6-7 for a batch: (B, F) float32 depth differences.

    Args:
        spec: the features.
        R: (B, J, 3, 3) joint world rotations under the current pose.
        p: (B, J, 3) joint world positions.
        depth_source: (B, H, W) float32 metres, or a `CompactDepth` of B frames.
        camera: object with `fx, fy, cx, cy, width, height` (e.g. `Camera.kinect_v2()`).
        chunk: frames per vectorised pass; about 1000 keeps the temporaries in cache.
        mode: "depth_difference" (Eq. 6) or "relative" (see `combine_probes`).
        clip: clamp of the relative mode, metres.

    Returns:
        (B, F) float32: depth at probe a minus depth at probe b, `BACKGROUND` for
        probes off the image.
    """
    intr, H, W = _intrinsics(camera)
    B, J = p.shape[0], p.shape[1]
    if R.shape != (B, J, 3, 3):
        raise ValueError(f"R must have shape ({B}, {J}, 3, 3), got {tuple(R.shape)}")
    if source_len(depth_source) != B:
        raise ValueError(f"depth source holds {source_len(depth_source)} frames, poses {B}")
    if isinstance(depth_source, Tensor) and tuple(depth_source.shape[1:]) != (H, W):
        raise ValueError(f"depth images are {tuple(depth_source.shape[1:])}, camera expects {(H, W)}")
    if isinstance(depth_source, CompactDepth) and (depth_source.height, depth_source.width) != (H, W):
        raise ValueError(f"compact depth is {(depth_source.height, depth_source.width)}, camera expects {(H, W)}")
    if mode not in FEATURE_MODES:
        raise ValueError(f"feature mode must be one of {list(FEATURE_MODES)}, got {mode!r}")
    m = FEATURE_MODES.index(mode)
    anchors, A = probe_matrix(spec.joint_a, spec.joint_b, spec.offset_a, spec.offset_b)
    F = len(spec)
    out = torch.empty(B, F, dtype=torch.float32)
    for s in range(0, B, chunk):
        e = min(B, s + chunk)
        X = probe_points(R[s:e].float(), p[s:e].float(), anchors, A)
        if isinstance(depth_source, Tensor):
            u, v, inside = project_probes(X, intr, H, W)
            d = read_image(depth_source[s:e], u, v, inside)
        else:
            d = depth_source.select(torch.arange(s, e)).read_points(X, intr)
        # read_points leaves z in place (only clamped at 1e-6, where d is BACKGROUND anyway)
        out[s:e] = combine_probes(d, X[2], m, clip)
    return out
