"""Pictures: depth frames colour-mapped, skeletons drawn over them, grids of pictures.

One set of drawing functions for every picture the package makes (TensorBoard
overlays during training, `evaluate save_images=true`, `infer`'s overlays and
video, `tools/preview_dataset.py`). Every image here is RGB `uint8`; writers
that go through OpenCV convert to BGR at the last moment (`to_bgr`).
"""
from typing import Optional, Sequence, Tuple, Union

import numpy as np
from torch import Tensor

from .. import BACKGROUND

RGB = Tuple[int, int, int]
TRUE_RGB: RGB = (40, 255, 40)
PRED_RGB: RGB = (255, 40, 200)
LEFT_RGB: RGB = (80, 255, 80)
RIGHT_RGB: RGB = (255, 80, 255)
CENTRE_RGB: RGB = (255, 255, 255)
JOINT_RGB: RGB = (255, 255, 0)


def project_joints(joints: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole projection for drawing.

    Args:
        joints: (J, 3) camera-frame metres.
        fx, fy, cx, cy: intrinsics in pixels.

    Returns:
        (J, 2) float64 pixel coordinates; NaN for joints at or behind the camera.
    """
    j = np.asarray(joints, dtype=np.float64)
    z = j[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([fx * j[:, 0] / z + cx, fy * j[:, 1] / z + cy], 1)
    uv[~(z > 1e-6)] = np.nan
    return uv


def colour_depth(depth: Union[np.ndarray, Tensor], mask: Optional[np.ndarray] = None,
                 scene: Optional[np.ndarray] = None, dim: float = 1.0) -> np.ndarray:
    """A depth frame as a colour picture: the person near (red) to far (blue), the rest black or grey.

    The colour range runs from the 1st to the 99th percentile of the person's
    depths, so a few flying pixels (sensor noise) do not flatten the colours.

    Args:
        depth: (H, W) float32 metres, `BACKGROUND` where nothing was measured.
        mask: (H, W) bool person pixels; default: every measured pixel.
        scene: (H, W) float32 metres of the whole recorded scene, drawn in grey
            behind the person (infer's raw frames); None for black.
        dim: brightness of the person's colours (so skeletons drawn on top stand out).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    import cv2

    d = depth.detach().cpu().numpy() if isinstance(depth, Tensor) else np.asarray(depth)
    d = d.astype(np.float32)
    fg = ((d > 0) & (d < BACKGROUND * 0.5)) if mask is None else np.asarray(mask, dtype=bool)
    out = np.zeros(d.shape + (3,), np.uint8)
    if scene is not None:
        seen = (scene < BACKGROUND * 0.5) & np.isfinite(scene)
        if seen.any():
            lo, span = float(scene[seen].min()), max(float(np.ptp(scene[seen])), 1e-6)
            grey = np.clip(255 - (scene - lo) / span * 200, 40, 255) * 0.35
            out[...] = np.where(seen, grey, 0).astype(np.uint8)[..., None]
    if fg.any():
        lo, hi = (float(v) for v in np.percentile(d[fg], [1.0, 99.0]))
        near = np.zeros(d.shape, np.uint8)
        near[fg] = np.clip(255.0 * (hi - d[fg]) / max(hi - lo, 1e-6), 0, 255).astype(np.uint8)
        rgb = cv2.cvtColor(cv2.applyColorMap(near, getattr(cv2, "COLORMAP_TURBO", cv2.COLORMAP_JET)),
                           cv2.COLOR_BGR2RGB)
        out[fg] = (rgb[fg].astype(np.float32) * dim).astype(np.uint8)
    return out


def side_colours(joint_names: Sequence[str]) -> list:
    """Per-joint bone colours: the body's left side green, right magenta, centre white."""
    out = []
    for n in joint_names:
        if n.startswith("l") and n != "lowerback":
            out.append(LEFT_RGB)
        elif n.startswith("r") and n not in ("root", "radius"):
            out.append(RIGHT_RGB)
        else:
            out.append(CENTRE_RGB)
    return out


def draw_skeleton(img: np.ndarray, uv: np.ndarray, parents: Sequence[int],
                  colours: Union[RGB, Sequence[RGB]], thickness: int = 2,
                  joint_colour: Optional[RGB] = None) -> np.ndarray:
    """Draw bones (joint to parent) and joints onto `img` in place.

    Args:
        img: (H, W, 3) uint8 RGB.
        uv: (J, 2) pixel coordinates; joints with NaN or absurd values are skipped.
        parents: (J,) parent index per joint (-1 for the root).
        colours: one RGB for the whole skeleton, or one per joint (the bone to its parent).
        thickness: line width in pixels; joint dots get radius `thickness + 1`.
        joint_colour: colour of the joint dots; default: the bone colour.

    Returns:
        `img`.
    """
    import cv2

    per_joint = list(colours) if isinstance(colours[0], (tuple, list)) else [colours] * len(parents)
    ok = np.isfinite(uv).all(1) & (np.abs(np.nan_to_num(uv)) < 1e5).all(1)
    pts = [(int(round(u)), int(round(v))) if k else (0, 0) for (u, v), k in zip(np.nan_to_num(uv), ok)]
    for j, p in enumerate(int(p) for p in parents):
        if p >= 0 and ok[j] and ok[p]:
            cv2.line(img, pts[p], pts[j], tuple(per_joint[j]), thickness, cv2.LINE_AA)
    for j in range(len(parents)):
        if ok[j]:
            cv2.circle(img, pts[j], thickness + 1, tuple(joint_colour or per_joint[j]), -1, cv2.LINE_AA)
    return img


def write_caption(img: np.ndarray, text: str, line: int = 0, scale: float = 0.45) -> np.ndarray:
    """White text in the top-left corner of `img` (in place), on the `line`-th text row."""
    import cv2

    cv2.putText(img, text, (4, 16 + 18 * line), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                cv2.LINE_AA)
    return img


def to_bgr(img: np.ndarray) -> np.ndarray:
    """RGB -> BGR for OpenCV writers (`cv2.imencode`, `cv2.VideoWriter`)."""
    return np.ascontiguousarray(img[..., ::-1])


def draw_pose_overlay(depth: Tensor, gt_joints: Optional[Tensor], pred_joints: Optional[Tensor],
                      parents: Sequence[int], camera: object, size: Optional[int] = 256,
                      caption: Optional[str] = None) -> np.ndarray:
    """Draw the true (green) and predicted (magenta) skeletons over a colour-mapped depth frame.

    Args:
        depth: (H, W) float32 metres.
        gt_joints, pred_joints: (J, 3) camera-frame metres, or None to skip one.
        parents: (J,) parent index per joint (-1 for the root).
        camera: a `Camera` (its `fx`, `fy`, `cx`, `cy` project the joints).
        size: crop a square around the person and both skeletons and resize it to
            `size` x `size` pixels; None keeps the whole frame.
        caption: text written in the top-left corner.

    Returns:
        (size, size, 3) (or (H, W, 3)) uint8 RGB.
    """
    import cv2

    img = colour_depth(depth, dim=0.6)
    H, W = img.shape[:2]
    K = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
    sets = [(project_joints(j.detach().double().cpu().numpy(), *K), c)
            for j, c in ((gt_joints, TRUE_RGB), (pred_joints, PRED_RGB)) if j is not None]
    scale, x0, y0 = 1.0, 0.0, 0.0
    if size is not None:
        ys, xs = np.nonzero(img.any(-1))
        pts = np.concatenate([uv[np.isfinite(uv).all(1)] for uv, _ in sets] + [np.stack([xs, ys], 1)], 0)
        pts = pts[(pts[:, 0] > -W) & (pts[:, 0] < 2 * W) & (pts[:, 1] > -H) & (pts[:, 1] < 2 * H)]
        if len(pts):
            lo, hi = pts.min(0), pts.max(0)
            c, half = (lo + hi) / 2.0, max(hi - lo) / 2.0 * 1.1 + 4.0
        else:
            c, half = np.array([W / 2.0, H / 2.0]), max(W, H) / 2.0
        x0, y0 = c[0] - half, c[1] - half
        scale = size / (2.0 * half)
        M = np.array([[scale, 0.0, -x0 * scale], [0.0, scale, -y0 * scale]])
        img = cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_NEAREST, borderValue=(0, 0, 0))
    thick = 2 if size is None or size >= 200 else 1
    for uv, colour in sets:
        draw_skeleton(img, (uv - np.array([x0, y0])) * scale, parents, colour, thick)
    if caption:
        write_caption(img, caption, scale=0.4)
    return img


def tile_images(images: Sequence[np.ndarray], cols: int = 2) -> np.ndarray:
    """Tile equal-size (H, W, 3) pictures into a grid (rows of `cols`), white gaps between them."""
    if not images:
        raise ValueError("tile_images needs at least one image")
    h, w, _ = images[0].shape
    cols = max(1, min(cols, len(images)))
    rows = -(-len(images) // cols)
    gap = 4
    out = np.full((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[r * (h + gap):r * (h + gap) + h, c * (w + gap):c * (w + gap) + w] = im
    return out
