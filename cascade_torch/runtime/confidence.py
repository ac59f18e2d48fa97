"""How far an estimate can be trusted, per frame and per joint, from the frame itself.

`infer` writes, next to the `person` flag, two figures that compare the fitted body
with what the camera saw:

- `quality` (`BodyAgreement`): the depth agreement of the fitted body with the
  observed pixels. The estimated pose is rendered as the capsule body
  (`render.raster.DepthRenderer`, the renderer of the training data) at the camera;
  a pixel agrees when the person's observed depth and the rendered depth are both
  there and differ by at most `tolerance` (conf/runtime.yaml `quality.tolerance`,
  5 cm). The figure is agreeing pixels / pixels of either (observed person or rendered
  body), an intersection over union with a depth test, in [0, 1]: 1 means every
  observed person pixel is explained by the body and the body shows nowhere else. A
  rendered pixel where the scene holds a surface in front of the body (a desk, a chair
  back) does not count against it: the body may be hidden there. Body pixels outside
  the image are not compared (a person cut by the image border is not penalised for
  the legs below it). Every pixel counts once, so the figure weighs body parts by
  their area: a misplaced hand moves it less than a misplaced torso. Frames wider than
  `quality.max_width` (320) pixels are compared on a k x k reduced grid (the observed
  depth by block minimum).
- `in_view` (`joints_in_view`): per joint, whether the observation supports it:
  the joint projects inside the image, lies in front of the camera, and some person
  pixel within `radius` (5 cm at the joint's depth) has a depth between `front`
  (35 cm) in front of the joint and `behind` (10 cm) behind it (a joint lies inside
  the body, under its surface), and so does the point a third of the way along the
  bone to one of its children (end sites: to the parent), so that a knee estimated at
  the lower edge of what the camera sees, its shin below, is not in view. Joints
  beyond the image border, in a blanked or occluded region, or floating where nothing
  was seen are not in view; their positions are the model's guess.

Both cost little next to the model: `tools/eval_partial_views.py` and the README give
the measured figures.
"""

from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch

from .. import BACKGROUND

__all__ = ["BodyAgreement", "joints_in_view", "confidence_defaults"]


def confidence_defaults() -> Dict[str, Any]:
    """`quality` and `in_view` of conf/runtime.yaml (tolerances in metres)."""
    from ..config.defaults import node_defaults

    return {"quality": node_defaults("quality", "runtime"), "in_view": node_defaults("in_view", "runtime")}


def joints_in_view(joints: np.ndarray, person: np.ndarray, camera: Mapping[str, Any],
                   parents: Optional[Sequence[int]] = None, radius: Optional[float] = None,
                   front: Optional[float] = None, behind: Optional[float] = None) -> np.ndarray:
    """Which joints the observed person pixels support (module docstring).

    With `parents`, a joint also needs support a third of the way along the bone to one of
    its children (an end site: towards its parent): a knee estimated at the lower edge of
    what the camera sees, with its shin in the blanked rows or beyond the image border,
    is not in view, while a knee whose shin shows is.

    Args:
        joints: (J, 3) metres, camera frame.
        person: (H, W) float32 metres of the person's pixels, `BACKGROUND` elsewhere (the
            foreground cut's depth).
        camera: dict with fx, fy, cx, cy.
        parents: (J,) parent index per joint (-1 for the root), or None for the point test only.
        radius: search radius around the projection, metres at the joint's depth.
        front, behind: the depth window, metres in front of / behind the joint.
            None: `in_view` of conf/runtime.yaml.

    Returns:
        (J,) bool.
    """
    if radius is None or front is None or behind is None:
        d = confidence_defaults()["in_view"]
        radius = float(d["radius"]) if radius is None else radius
        front = float(d["front"]) if front is None else front
        behind = float(d["behind"]) if behind is None else behind
    H, W = person.shape
    fx, fy, cx, cy = (float(camera[k]) for k in ("fx", "fy", "cx", "cy"))
    J = np.asarray(joints, dtype=np.float64)

    def seen(x: float, y: float, z: float) -> bool:
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)) or z <= 1e-3:
            return False
        u, v = fx * x / z + cx, fy * y / z + cy
        if not (-0.5 <= u < W - 0.5 and -0.5 <= v < H - 0.5):
            return False
        r = max(1, int(np.ceil(radius * max(fx, fy) / z)))
        ui, vi = int(round(u)), int(round(v))
        win = person[max(vi - r, 0): vi + r + 1, max(ui - r, 0): ui + r + 1]
        return bool(((win >= z - front) & (win <= z + behind) & (win < 0.5 * BACKGROUND)).any())

    out = np.array([seen(*J[j]) for j in range(J.shape[0])], dtype=bool)
    if parents is None:
        return out
    children: Dict[int, List[int]] = {}
    for j, p in enumerate(parents):
        if int(p) >= 0:
            children.setdefault(int(p), []).append(j)
    for j in np.nonzero(out)[0]:
        nb = children.get(int(j)) or ([int(parents[j])] if int(parents[j]) >= 0 else [])
        if nb and not any(seen(*(J[j] + (J[c] - J[j]) / 3.0)) for c in nb):
            out[j] = False
    return out


class BodyAgreement:
    """The `quality` figure of a fitted body: depth agreement with the observed pixels.

    Args:
        camera: dict with width, height, fx, fy, cx, cy, near, far (the camera the model
            runs at).
        tolerance: largest observed-rendered depth difference of an agreeing pixel,
            metres; None: `quality.tolerance` of conf/runtime.yaml.
    """

    def __init__(self, camera: Mapping[str, Any], tolerance: Optional[float] = None,
                 max_width: Optional[int] = None) -> None:
        from ..camera.pinhole import Camera
        from ..render.raster import DepthRenderer
        from ..skeleton.body import BodyModel

        c = {k: camera[k] for k in ("width", "height", "fx", "fy", "cx", "cy", "near", "far")}
        self.camera = Camera.from_dict(c)
        cfg = confidence_defaults()["quality"]
        mw = int(cfg["max_width"] if max_width is None else max_width)
        # frames wider than max_width are compared on a k x k reduced grid (the observed depth
        # by block minimum, the nearest surface, as infer reduces frames): the figure counts
        # areas, and rendering a 640 x 480 frame costs about 4x a 320 x 240 one
        k = max(1, -(-int(c["width"]) // mw))
        while k > 1 and (int(c["width"]) % k or int(c["height"]) % k):
            k -= 1
        self.reduce = k
        grid = Camera(int(c["width"]) // k, int(c["height"]) // k, float(c["fx"]) / k, float(c["fy"]) / k,
                      (float(c["cx"]) + 0.5) / k - 0.5, (float(c["cy"]) + 0.5) / k - 0.5, float(c["near"]),
                      float(c["far"]))
        self.renderer = DepthRenderer(grid, BodyModel())
        self.default_bones = self.renderer.body.skeleton.default_bones()
        self.tolerance = float(cfg["tolerance"] if tolerance is None else tolerance)

    def _reduced(self, a: np.ndarray) -> np.ndarray:
        """(..., H, W) -> (..., H / k, W / k) block minimum (k = `reduce`)."""
        k = self.reduce
        if k == 1:
            return a
        # k * k strided views: numpy's min over the axes of a reshaped array is ~20x slower
        out = a[..., ::k, ::k].copy()
        for dy in range(k):
            for dx in range(k):
                if dy or dx:
                    np.minimum(out, a[..., dy::k, dx::k], out=out)
        return out

    def render(self, q: torch.Tensor, bones: Optional[torch.Tensor] = None) -> np.ndarray:
        """(B, H / k, W / k) float32 metres of the bodies of poses q (B, 38), `BACKGROUND` where none
        (k = `reduce`: 1 up to `quality.max_width` pixels wide).

        Args:
            q: (B, 38) poses. bones: (n_bones,) or (B, n_bones); the default body if None.
        """
        q = q.reshape(-1, q.shape[-1]).to(torch.float32)
        b = self.default_bones if bones is None else bones
        b = b.reshape(-1, b.shape[-1]).to(torch.float32).expand(q.shape[0], -1)
        with torch.no_grad():
            depth, _ = self.renderer(q, b)
        return depth.numpy()

    def score(self, rendered: np.ndarray, person: np.ndarray, scene: Optional[np.ndarray] = None) -> float:
        """The quality figure of one frame from its rendered body (class docstring); 0 when
        neither the observed person nor the body has a pixel.

        Args:
            rendered: (H / k, W / k) float32 metres of the fitted body (`render`).
            person: (H, W) float32 metres of the person's observed pixels, `BACKGROUND` elsewhere.
            scene: (H, W) the whole frame (metres, `BACKGROUND` where nothing was measured),
                for the occlusion test; None: no occluders.
        """
        person = self._reduced(person)
        scene = None if scene is None else self._reduced(scene)
        tol = self.tolerance
        obs = person < 0.5 * BACKGROUND
        body = rendered < 0.5 * BACKGROUND
        agree = obs & body & (np.abs(person - rendered) <= tol)
        union = obs | body
        if scene is not None:
            union &= ~(body & ~obs & (scene < rendered - tol))  # something in front hides the body there
        n = int(union.sum())
        return float(agree.sum()) / n if n else 0.0

    def __call__(self, q: torch.Tensor, person: np.ndarray, scene: Optional[np.ndarray] = None,
                 bones: Optional[torch.Tensor] = None) -> List[float]:
        """Quality figures of a batch of frames: the bodies are rendered together (rendering
        one frame at a time costs about 14x more per frame: the renderer's fixed cost).

        Args:
            q: (B, 38) the estimated poses.
            person: (B, H, W) float32 metres of the persons' observed pixels, `BACKGROUND` elsewhere.
            scene: (B, H, W) the whole frames, or None.
            bones: (n_bones,) or (B, n_bones) the bodies the model estimated with; default if None.

        Returns:
            B floats in [0, 1].
        """
        rendered = self.render(q, bones)
        return [self.score(rendered[i], person[i], None if scene is None else scene[i])
                for i in range(rendered.shape[0])]
