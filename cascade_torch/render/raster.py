"""Synthetic depth images with body-part labels by exact analytic ray casting.

The body is the union of `body.py`'s primitives (round cones, some squashed per
axis); a pixel's depth is the nearest ray-primitive intersection, solved in closed
form, and its label the hit primitive's part. Work is binned in 8 x 8 pixel tiles:
each primitive's two bounding spheres are projected exactly to the image, and only
the tiles within the projected hull are tested, so the cost follows the person's
size on screen. Per (tile, primitive) pair the ray-quadric coefficients are exact
quadratic polynomials of the pixel offset inside the tile; they are computed once per
pair and expanded over the tile's 64 pixels by one matrix product, which leaves about
thirty float32 element operations per tested pixel. The depth buffer is a
min-reduction of 32-bit keys (depth bits with the primitive index in the lowest five
mantissa bits) over the touched tiles only. A nearest hit outside the camera's
[near, far] range reads as background, as on the sensor. Everything runs with one
intra-op thread (see `single_threaded_ops`); `DepthRenderer(threads=N)` renders frames
on N worker threads. `raycast_reference` is an independent, slow sphere tracer used
by the tests.
"""

import contextlib
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Dict, Iterator, Optional, Tuple

import torch
from torch import Tensor, nn

from .. import BACKGROUND
from ..skeleton.body import BodyModel, Primitives, check_bones
from ..camera.pinhole import Camera

__all__ = ["BACKGROUND", "DepthRenderer", "render", "raycast_reference", "single_threaded_ops"]

_INF = float("inf")


_THREAD_LOCK = threading.Lock()
_THREAD_USERS = [0, 1]  # active renders, intra-op thread count to restore


@contextlib.contextmanager
def single_threaded_ops() -> Iterator[None]:
    """Run torch ops with one intra-op thread for the duration (restored afterwards).

    The renderer's ops are small; on a loaded machine, OpenMP teams of two or more
    threads spin on each other and run 5-15x slower than one thread. Parallelism comes
    from frame-level worker threads instead (`DepthRenderer(threads=...)`). Re-entrant
    and safe to nest across threads: the setting is restored when the last user leaves.
    """
    with _THREAD_LOCK:
        if _THREAD_USERS[0] == 0:
            _THREAD_USERS[1] = torch.get_num_threads()
            if _THREAD_USERS[1] != 1:
                torch.set_num_threads(1)
        _THREAD_USERS[0] += 1
    try:
        yield
    finally:
        with _THREAD_LOCK:
            _THREAD_USERS[0] -= 1
            if _THREAD_USERS[0] == 0 and _THREAD_USERS[1] != 1:
                torch.set_num_threads(_THREAD_USERS[1])


def _sphere_bbox(c: Tensor, r: Tensor, cam: Camera) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Exact pixel bounding box of projected spheres.

    Args:
        c: (..., 3) centres, r: (...,) radii (metres, float64).

    Returns:
        u_lo, u_hi, v_lo, v_hi: (...,) pixel coordinates. front: (...,) bool, False where the
        sphere is not entirely in front of the camera (its box is then meaningless).
    """
    front = c[..., 2] - r > 1e-6

    def span(x: Tensor, f: float, p: float) -> Tuple[Tensor, Tensor]:
        # Tangent lines from the centre of projection to the circle (x, z) of radius r.
        rho = torch.sqrt(x * x + c[..., 2] ** 2)
        alpha = torch.atan2(x, c[..., 2])
        beta = torch.asin(torch.clamp(r / rho, max=1.0))
        return f * torch.tan(alpha - beta) + p, f * torch.tan(alpha + beta) + p

    u_lo, u_hi = span(c[..., 0], cam.fx, cam.cx)
    v_lo, v_hi = span(c[..., 1], cam.fy, cam.cy)
    return u_lo, u_hi, v_lo, v_hi, front


def _sphere_disc(c: Tensor, r: Tensor, cam: Camera) -> Tuple[Tensor, Tensor, Tensor]:
    """A pixel disc containing the projection of each sphere (in front of the camera).

    The sphere subtends a cone of half angle beta = asin(r/|c|) around its centre's
    direction, at angle theta from the optical axis. Its image is an ellipse whose major
    axis is radial, from f tan(theta - beta) to f tan(theta + beta) from the principal
    point; the disc is centred there with the semi-major axis as radius (with fx != fy the
    larger focal length keeps it conservative).

    Returns:
        u, v: (...,) disc centres in pixels. rad: (...,) radii in pixels (inf: anywhere).
    """
    rho = c.norm(dim=-1)
    lat = torch.hypot(c[..., 0], c[..., 1])
    theta = torch.atan2(lat, c[..., 2])
    beta = torch.asin(torch.clamp(r / rho, max=1.0))
    # Beyond ~80 deg off axis the disc would be huge and tan ill-conditioned: callers treat
    # such spheres as covering everything (rad = inf).
    wide = theta + beta > 1.4
    t_hi = torch.tan(torch.clamp(theta + beta, max=1.4))
    t_lo = torch.tan(theta - beta)
    mid = 0.5 * (t_hi + t_lo)
    safe = torch.where(lat > 1e-12, lat, torch.ones_like(lat))
    cos_p = torch.where(lat > 1e-12, c[..., 0] / safe, torch.ones_like(lat))
    sin_p = torch.where(lat > 1e-12, c[..., 1] / safe, torch.zeros_like(lat))
    rad = 0.5 * (t_hi - t_lo) * max(cam.fx, cam.fy)
    rad = torch.where(wide, torch.full_like(rad, _INF), rad)
    return cam.fx * mid * cos_p + cam.cx, cam.fy * mid * sin_p + cam.cy, rad


class DepthRenderer(nn.Module):
    """Batched analytic depth + label renderer for one camera.

    Args:
        camera: the depth camera (`Camera.kinect_v2()` if None).
        body: the body model (default skeleton and primitives if None).
        max_batch: frames rendered per internal pass (bounds peak memory).
        chunk_pairs: (tile, primitive) pairs expanded to pixels at once (cache-sized).
        threads: worker threads rendering different frames concurrently (torch ops release
            the GIL). While rendering, torch's intra-op thread count is held at 1 (see
            `single_threaded_ops`), so `threads` is the number of cores used.
    """

    TILE = 8

    def __init__(self, camera: Optional[Camera] = None, body: Optional[BodyModel] = None,
                 max_batch: int = 64, chunk_pairs: int = 512, threads: int = 1) -> None:
        super().__init__()
        self.camera = camera if camera is not None else Camera.kinect_v2()
        self.body = body if body is not None else BodyModel()
        if max_batch < 1 or chunk_pairs < 1:
            raise ValueError(f"max_batch and chunk_pairs must be >= 1, got {max_batch}, {chunk_pairs}")
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be a positive int, got {threads!r}")
        self.threads = threads
        self.max_batch = int(max_batch)
        self.chunk_pairs = int(chunk_pairs)
        T = self.TILE
        self.n_tx = -(-self.camera.width // T)
        self.n_ty = -(-self.camera.height // T)
        j, i = torch.meshgrid(torch.arange(T, dtype=torch.float32), torch.arange(T, dtype=torch.float32),
                              indexing="ij")
        i, j = i.reshape(-1), j.reshape(-1)  # pixel order inside a tile: row-major
        self.register_buffer("basis", torch.stack([torch.ones_like(i), i, j, i * i, i * j, j * j]), persistent=False)
        self.register_buffer("pix", torch.arange(T * T, dtype=torch.long), persistent=False)
        K = self.body.n_primitives
        if K > 31:
            raise ValueError(f"at most 31 primitives fit the 5-bit depth key, got {K}")
        # lut[primitive index + 1] = part label; index 0 (background) stays 0.
        lut = torch.zeros(32, dtype=torch.uint8)
        lut[1:K + 1] = self.body.part.to(torch.uint8)
        self.register_buffer("part_lut", lut, persistent=False)
        self.part_is_index = bool(torch.equal(self.body.part, torch.arange(1, K + 1)))
        bg_bits = torch.tensor([BACKGROUND], dtype=torch.float32).view(torch.int32)
        if int(bg_bits.item()) & 31:
            raise ValueError("BACKGROUND must have zero low mantissa bits to share the depth key")
        self.bg_key = int(bg_bits.item()) | 31
        near_bits = torch.tensor([self.camera.near], dtype=torch.float32).view(torch.int32)
        far_bits = torch.tensor([self.camera.far], dtype=torch.float32).view(torch.int32)
        self.near_key = int(near_bits.item()) & -32  # smallest key of a depth >= near
        self.far_key = int(far_bits.item()) | 31  # largest key of a depth <= far
        self.register_buffer("rows", torch.arange(T, dtype=torch.long), persistent=False)

    # ------------------------------------------------------------------ public API
    def forward(self, q: Tensor, bones: Tensor, noise: Optional[nn.Module] = None,
                generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Tensor]:
        """Render depth and part labels.

        Args:
            q: (B, 38) joint coordinates (root position in the camera frame, metres).
            bones: (n_bones,) or (B, n_bones) metres.
            noise: optional sensor model called as `noise(depth, labels, camera, generator)`
                (e.g. `noise.KinectNoise`), applied after the exact render, once over the whole
                batch in frame order; a model with `supports_inplace` also gets
                `inplace=True` and the foreground pixel list (`fg_index`).
            generator: randomness for `noise`.

        Returns:
            depth: (B, H, W) float32 metres, `BACKGROUND` where no body part is hit.
            labels: (B, H, W) uint8 part labels (`body.PART_NAMES`), 0 where depth is background.
        """
        q, bones = self._check(q, bones)
        B = q.shape[0]
        H, W = self.camera.height, self.camera.width
        depth = torch.empty(B, H, W, dtype=torch.float32)
        labels = torch.empty(B, H, W, dtype=torch.uint8)
        # With several workers, split the batch evenly (in max_batch pieces at most).
        per = min(self.max_batch, max(1, -(-B // self.threads)))
        spans = [(s, min(B, s + per)) for s in range(0, B, per)]

        want_fg = noise is not None and getattr(noise, "supports_inplace", False)
        fg_parts: Dict[int, Optional[Tensor]] = {}

        def work(span: Tuple[int, int]) -> None:
            s, e = span
            with torch.no_grad():
                fg = self._render_exact(q[s:e], bones if bones.shape[0] == 1 else bones[s:e], depth[s:e],
                                        labels[s:e], want_fg)
                fg_parts[s] = None if fg is None else fg + s * H * W

        with single_threaded_ops():
            if self.threads > 1 and len(spans) > 1:
                with ThreadPoolExecutor(self.threads) as pool:
                    list(pool.map(work, spans))
            else:
                for span in spans:
                    work(span)
            if noise is not None:
                # Sequentially and in frame order, so that the generator's draws do not
                # depend on `threads` or `max_batch`.
                with torch.no_grad():
                    if want_fg:
                        parts = [fg_parts[s] for s, _ in spans]
                        fg_index = torch.cat([p for p in parts if p is not None]) if all(
                            p is not None for p in parts) else None
                        depth, labels = noise(depth, labels, self.camera, generator, inplace=True, fg_index=fg_index)
                    else:
                        depth, labels = noise(depth, labels, self.camera, generator)
        return depth, labels

    # ------------------------------------------------------------------ internals
    def _check(self, q: Tensor, bones: Tensor) -> Tuple[Tensor, Tensor]:
        if not isinstance(q, Tensor):
            q = torch.as_tensor(q)
        if q.dim() != 2 or q.shape[1] != 38:
            raise ValueError(f"q must have shape (B, 38), got {list(q.shape)}")
        if not bool(torch.isfinite(q).all()):
            raise ValueError("q must be finite")
        return q, check_bones(bones, q.shape[0])

    def _pairs(self, P: Primitives) -> Tuple[Tensor, Tensor, Tensor]:
        """(frame*K + primitive, tile x, tile y) of every tile a primitive may cover."""
        cam, T = self.camera, self.TILE
        B, K = P.ra.shape
        c = torch.stack([P.centre_a, P.centre_b], 2)  # (B, K, 2, 3)
        r = torch.stack([P.bound_a, P.bound_b], 2)  # (B, K, 2)
        u_lo, u_hi, v_lo, v_hi, front = _sphere_bbox(c, r, cam)
        du, dv, rad = _sphere_disc(c, r, cam)
        big = 1e7
        # A sphere reaching behind the camera plane may project anywhere: test all tiles.
        u_lo = torch.where(front, u_lo, torch.full_like(u_lo, -big))
        u_hi = torch.where(front, u_hi, torch.full_like(u_hi, big))
        v_lo = torch.where(front, v_lo, torch.full_like(v_lo, -big))
        v_hi = torch.where(front, v_hi, torch.full_like(v_hi, big))
        rad = torch.where(front, rad, torch.full_like(rad, big))
        beyond = (c[..., 2] - r > cam.far).all(-1)  # entirely past the far plane
        px0 = torch.ceil(u_lo.min(-1).values).clamp(0, cam.width - 1)
        px1 = torch.floor(u_hi.max(-1).values).clamp(-1, cam.width - 1)
        py0 = torch.ceil(v_lo.min(-1).values).clamp(0, cam.height - 1)
        py1 = torch.floor(v_hi.max(-1).values).clamp(-1, cam.height - 1)
        tx0 = torch.div(px0, T, rounding_mode="floor").long()
        tx1 = torch.div(px1, T, rounding_mode="floor").long()
        ty0 = torch.div(py0, T, rounding_mode="floor").long()
        ty1 = torch.div(py1, T, rounding_mode="floor").long()
        empty = (px1 < px0) | (py1 < py0) | beyond
        ntx = torch.where(empty, torch.zeros_like(tx0), tx1 - tx0 + 1).reshape(-1)
        nty = torch.where(empty, torch.zeros_like(ty0), ty1 - ty0 + 1).reshape(-1)
        counts = ntx * nty
        total = int(counts.sum())
        pid = torch.repeat_interleave(torch.arange(B * K), counts)
        start = torch.cumsum(counts, 0) - counts
        local = torch.arange(total) - start[pid]
        w = ntx[pid]
        tx = tx0.reshape(-1)[pid] + local % w
        ty = ty0.reshape(-1)[pid] + torch.div(local, w, rounding_mode="floor")
        # Tile centre to the segment between the disc centres, against the larger disc radius
        # plus the tile's half diagonal (measured between pixel centres).
        pcx = tx.to(torch.float64) * T + (T - 1) * 0.5
        pcy = ty.to(torch.float64) * T + (T - 1) * 0.5
        du, dv, rad = du.reshape(-1, 2)[pid], dv.reshape(-1, 2)[pid], rad.reshape(-1, 2)[pid]
        sx, sy = du[:, 1] - du[:, 0], dv[:, 1] - dv[:, 0]
        ox, oy = pcx - du[:, 0], pcy - dv[:, 0]
        h = ((ox * sx + oy * sy) / (sx * sx + sy * sy).clamp_min(1e-12)).clamp(0.0, 1.0)
        dist2 = (ox - h * sx) ** 2 + (oy - h * sy) ** 2
        reach = rad.max(-1).values + (T - 1) * 0.5 * math.sqrt(2.0)
        keep = dist2 <= reach * reach
        return pid[keep], tx[keep], ty[keep]

    def _primitive_polynomials(self, P: Primitives) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Per (frame, primitive): the ray-intersection quantities as quadratics in the ray.

        A pixel's ray is X(t) = t d with d = (x, y, 1), x = (u - cx)/fx, y = (v - cy)/fy,
        and t its depth. Write t = t0 + tau with t0 the primitive's centre depth, which
        keeps the float32 numbers small near the surface. In scaled local coordinates the
        ray is o + tau e with o, e linear in (x, y). With the axis unit w, length L,
        s = sin phi = (ra - rb)/L and c2 = cos^2 phi, oa = o - a, ob = o - b:
          cone side: A tau^2 + 2 hB tau + C = 0,  A = c2 |e|^2 - (w.e)^2,
                     hB = c2 (oa.e) - (w.oa)(w.e) + s ra (w.e),
                     C = c2 |oa|^2 - (w.oa)^2 - ra^2 + 2 s ra (w.oa),
                     valid where |w.(oa + tau e) - mid| <= half (the tangent band
                     [ra s, L + rb s]);
          end spheres: |e|^2 tau^2 + 2 (oa.e) tau + |oa|^2 - ra^2 = 0 (the same for b).
        Every quantity is a product of two linear forms, hence an exact quadratic in
        (x, y). It is expanded in float64 about the ray (xr, yr) through the primitive's
        projected centre, so that the float32 evaluation near the primitive involves no
        large cancelling terms.

        Returns:
            poly: (6, 10, B*K) float32 coefficients of [1, dx, dy, dx^2, dx dy, dy^2]
                (dx = x - xr, dy = y - yr) for the quantities
                [-A, hB, C, -|e|^2, (oa.e + ob.e)/2, (ob.e - oa.e)/2,
                 (Ca + Cb)/2, (Cb - Ca)/2, w.oa - mid, w.e] with Ca = |oa|^2 - ra^2 and
                Cb = |ob|^2 - rb^2.
            half: (B*K,) float32 half width of the tangent band (negative: no side).
            t0: (B*K,) float32.
            ref: (B*K, 2) float64 reference ray (xr, yr).
            simple: (B*K,) bool, True where every ray that can meet the primitive has A > 0
                (so only the near root of the side quadric matters, see `_intersect_simple`).
        """
        cam = self.camera
        B, K = P.ra.shape
        f64 = torch.float64
        BK = B * K
        M = P.M.reshape(BK, 3, 3)
        a, b = P.a.reshape(BK, 3), P.b.reshape(BK, 3)
        ra, rb = P.ra.reshape(-1), P.rb.reshape(-1)
        ca, cb = P.centre_a.reshape(BK, 3), P.centre_b.reshape(BK, 3)
        t0 = (ca[:, 2] + cb[:, 2]) * 0.5
        cen = (ca + cb) * 0.5
        xr, yr = cen[:, 0] / cen[:, 2], cen[:, 1] / cen[:, 2]
        ba = b - a
        L = ba.norm(dim=-1)
        cone = L > (ra - rb).abs() + 1e-9  # otherwise the hull is the larger end sphere
        Ls = torch.where(cone, L, torch.ones_like(L))
        w = torch.where(cone.unsqueeze(-1), ba / Ls.unsqueeze(-1), torch.tensor([0.0, 1.0, 0.0], dtype=f64))
        s = torch.where(cone, (ra - rb) / Ls, torch.zeros_like(L))
        c2 = 1.0 - s * s
        lo, hi = ra * s, L + rb * s
        mid = torch.where(cone, 0.5 * (lo + hi), torch.zeros_like(L))
        half = torch.where(cone, 0.5 * (hi - lo), torch.full_like(L, -1.0))
        # Without a side, both end spheres become the larger one.
        big_b = ~cone & (rb > ra)
        a_eff = torch.where(big_b.unsqueeze(-1), b, a)
        r_eff = torch.where(big_b, rb, ra)
        a2 = torch.where(cone.unsqueeze(-1), a, a_eff)
        b2 = torch.where(cone.unsqueeze(-1), b, a_eff)
        ra2, rb2 = torch.where(cone, ra, r_eff), torch.where(cone, rb, r_eff)
        Mo = (M @ P.origin.reshape(BK, 3, 1)).squeeze(-1)
        M0, M1, M2 = M[:, :, 0], M[:, :, 1], M[:, :, 2]
        # Linear forms [constant, dx, dy] about the reference ray: d = (xr + dx, yr + dy, 1).
        e0 = M2 + xr.unsqueeze(-1) * M0 + yr.unsqueeze(-1) * M1
        t0e = t0.unsqueeze(-1)
        OA = torch.stack([t0e * e0 - Mo - a2, t0e * M0, t0e * M1], 1)  # (BK, 3, 3)
        OB = OA.clone()
        OB[:, 0] -= b2 - a2
        D = torch.stack([e0, M0, M1], 1)
        # All dot products at once: rows OA0, OAx, OAy, OB0, D0, Dx, Dy, w.
        F_ = torch.cat([OA, OB[:, :1], D, w.unsqueeze(1)], 1)  # (BK, 8, 3)
        G = F_ @ F_.transpose(1, 2)  # (BK, 8, 8)

        def prod(f: Tuple[int, int, int], g: Tuple[int, int, int]) -> Tensor:
            (f0, fx, fy), (g0, gx, gy) = f, g
            return torch.stack([G[:, f0, g0], G[:, f0, gx] + G[:, fx, g0], G[:, f0, gy] + G[:, fy, g0],
                                G[:, fx, gx], G[:, fx, gy] + G[:, fy, gx], G[:, fy, gy]], 1)

        oa_f, ob_f, d_f = (0, 1, 2), (3, 1, 2), (4, 5, 6)
        dd = prod(d_f, d_f)
        ma, mb = prod(oa_f, d_f), prod(ob_f, d_f)
        oo, bb = prod(oa_f, oa_f), prod(ob_f, ob_f)
        Ca, Cb = oo.clone(), bb.clone()
        Ca[:, 0] -= ra2 * ra2
        Cb[:, 0] -= rb2 * rb2
        # Scalar forms w.oa and w.e as [constant, dx, dy].
        y0 = torch.stack([G[:, 7, 0], G[:, 7, 1], G[:, 7, 2]], 1)
        yd = torch.stack([G[:, 7, 4], G[:, 7, 5], G[:, 7, 6]], 1)

        def sprod(f: Tensor, g: Tensor) -> Tensor:
            return torch.stack([f[:, 0] * g[:, 0], f[:, 0] * g[:, 1] + f[:, 1] * g[:, 0],
                                f[:, 0] * g[:, 2] + f[:, 2] * g[:, 0], f[:, 1] * g[:, 1],
                                f[:, 1] * g[:, 2] + f[:, 2] * g[:, 1], f[:, 2] * g[:, 2]], 1)

        def lin(f: Tensor) -> Tensor:
            return torch.cat([f, torch.zeros_like(f)], 1)

        c2e, se, rae = c2.unsqueeze(-1), s.unsqueeze(-1), ra.unsqueeze(-1)
        A = c2e * dd - sprod(yd, yd)
        hB = c2e * ma - sprod(y0, yd) + (se * rae) * lin(yd)
        C = c2e * oo - sprod(y0, y0) + (2.0 * se * rae) * lin(y0)
        C[:, 0] -= ra * ra
        # Pure spheres: a side quadric with real roots that never lie in the (empty) band.
        one = torch.zeros(BK, 6, dtype=f64)
        one[:, 0] = 1.0
        cone6 = cone.unsqueeze(-1)
        A = torch.where(cone6, A, one)
        hB = torch.where(cone6, hB, torch.zeros_like(hB))
        C = torch.where(cone6, C, -one)
        y0m = lin(y0)
        y0m[:, 0] -= mid
        y0m = torch.where(cone6, y0m, torch.zeros_like(y0m))
        ydl = torch.where(cone6, lin(yd), torch.zeros_like(y0m))
        # -A and -|e|^2 are stored: the roots divide by them, which saves a negation per pixel.
        poly = torch.stack([-A, hB, C, -dd, 0.5 * (ma + mb), 0.5 * (mb - ma), 0.5 * (Ca + Cb), 0.5 * (Cb - Ca),
                            y0m, ydl], 0).permute(2, 0, 1)  # (6, 10, BK)
        # A > 0 for every ray through the primitive's bounding sphere (local coordinates)?
        o_cam = -Mo
        cl = 0.5 * (a + b)
        Rl = 0.5 * L + torch.maximum(ra, rb)
        dv = cl - o_cam
        dist = dv.norm(dim=-1)
        psi = torch.asin(torch.clamp(Rl / dist, max=1.0))
        ang = torch.acos(torch.clamp(((dv * w).sum(-1)).abs() / dist, max=1.0))
        simple = ~cone | ((dist > Rl) & (ang > torch.asin(s.abs()) + psi + 1e-3))
        return poly.to(torch.float32).contiguous(), half.to(torch.float32), t0.to(torch.float32), torch.stack([xr, yr], -1), simple

    def _pair_coefficients(self, poly: Tensor, ref: Tensor, pid: Tensor, tx: Tensor, ty: Tensor) -> Tensor:
        """Re-expand each pair's quadratics about its tile origin, in pixel offsets (i, j).

        Args:
            poly: (6, 10, B*K) float32 from `_primitive_polynomials`; ref: (B*K, 2) float64.
            pid, tx, ty: (P,).

        Returns:
            (6, 10, P) float32 coefficients of [1, i, j, i^2, i j, j^2] per quantity and pair
            (every (quantity, monomial) row contiguous over pairs).
        """
        cam, T = self.camera, self.TILE
        c0, c1, c2, c3, c4, c5 = poly.index_select(2, pid).unbind(0)  # each (10, P)
        rf = ref[pid]
        dx = ((tx.to(torch.float64) * T - cam.cx) / cam.fx - rf[:, 0]).to(torch.float32)
        dy = ((ty.to(torch.float64) * T - cam.cy) / cam.fy - rf[:, 1]).to(torch.float32)
        ix, iy = 1.0 / cam.fx, 1.0 / cam.fy
        u = torch.addcmul(c1, c3, dx).addcmul_(c4, dy)
        const = torch.addcmul(c0, dx, u).addcmul_(dy, torch.addcmul(c2, c5, dy))
        ci = torch.addcmul(u, c3, dx).mul_(ix)
        cj = torch.addcmul(c2, c4, dx).addcmul_(c5, dy, value=2.0).mul_(iy)
        return torch.stack([const, ci, cj, c3 * (ix * ix), c4 * (ix * iy), c5 * (iy * iy)], 0)

    def _render_exact(self, q: Tensor, bones: Tensor, depth: Tensor, labels: Tensor,
                      want_fg: bool = False) -> Optional[Tensor]:
        """Render into `depth` (B, H, W) float32 and `labels` (B, H, W) uint8 in place.

        Returns the flat indices (into depth.view(-1)) of the foreground pixels if
        `want_fg` (in tile order), else None.
        """
        cam, T = self.camera, self.TILE
        B = q.shape[0]
        H, W = cam.height, cam.width
        Hp, Wp = self.n_ty * T, self.n_tx * T
        padded = Hp != H or Wp != W
        if padded:
            dbuf = torch.full((B, Hp, Wp), BACKGROUND, dtype=torch.float32)
            lbuf = torch.zeros(B, Hp, Wp, dtype=torch.uint8)
        else:
            dbuf, lbuf = depth.fill_(BACKGROUND), labels.zero_()
        P = self.body.primitives(q, bones)
        K = P.ra.shape[1]
        pid, tx, ty = self._pairs(P)
        if pid.numel() > 0:
            poly, half, t0, ref, simple = self._primitive_polynomials(P)
            # Pairs that need both roots of the side quadric go last, into their own chunks.
            order = torch.argsort((~simple[pid]).to(torch.int8), stable=True)
            pid, tx, ty = pid[order], tx[order], ty[order]
            n_simple = int(simple[pid].sum())
            prim = (pid % K).to(torch.int32).unsqueeze(1)
            tile_key = (torch.div(pid, K, rounding_mode="floor") * self.n_ty + ty) * self.n_tx + tx
            slots, slot_of = torch.unique(tile_key, return_inverse=True)
            zbuf = torch.full((slots.shape[0] * T * T,), self.bg_key, dtype=torch.int32)
            base = slot_of * (T * T)
            n = pid.shape[0]
            coef = self._pair_coefficients(poly, ref, pid, tx, ty)  # (6, 10, n)
            half_p, t0_p = half[pid].unsqueeze(1), t0[pid].unsqueeze(1)
            bounds = list(range(0, n_simple, self.chunk_pairs)) + [n_simple]
            bounds += list(range(n_simple + self.chunk_pairs, n, self.chunk_pairs)) + [n]
            for c0, c1 in zip(bounds[:-1], bounds[1:]):
                if c1 <= c0:
                    continue
                # (10, pairs, 6) as transposed views: no copy before the GEMM.
                V = torch.matmul(coef[:, :, c0:c1].permute(1, 2, 0), self.basis)  # (10, pairs, 64)
                kernel = self._intersect_simple if c0 < n_simple else self._intersect_full
                t = kernel(V, half_p[c0:c1], t0_p[c0:c1])
                # Depth bits with the primitive index in the 5 lowest mantissa bits: positive
                # floats order like their bit patterns, so one int32 min picks the nearest
                # hit and carries its primitive along (depth truncated by < 2^-18 relative).
                key = t.view(torch.int32).bitwise_and_(-32).bitwise_or_(prim[c0:c1])
                idx = base[c0:c1].unsqueeze(1) + self.pix
                zbuf.scatter_reduce_(0, idx.view(-1), key.view(-1), "amin")
            # A nearest hit outside [near, far] is no return, as on the sensor; the background
            # key decodes to exactly BACKGROUND and label 0.
            out = (zbuf < self.near_key) | (zbuf > self.far_key)
            zbuf.masked_fill_(out, self.bg_key)
            z = (zbuf & -32).view(torch.float32)
            lab = ((zbuf & 31) + 1).bitwise_and_(31).to(torch.uint8)
            if not self.part_is_index:
                lab = self.part_lut[lab.long()]
            # Each tile row is one 8-pixel segment of an image row: copy segments.
            nt = self.n_ty * self.n_tx
            sb = torch.div(slots, nt, rounding_mode="floor")
            sy = torch.div(slots % nt, self.n_tx, rounding_mode="floor")
            sx = slots % self.n_tx
            seg = (((sb * Hp + sy * T).unsqueeze(1) + self.rows) * self.n_tx + sx.unsqueeze(1)).view(-1)
            dbuf.view(-1, T).index_copy_(0, seg, z.view(-1, T))
            lbuf.view(-1, T).index_copy_(0, seg, lab.view(-1, T))
            if want_fg and not padded:
                flat = (seg.view(-1, T, 1) * T + self.rows).view(-1)  # aligned with z
                fg = flat[lab != 0]
            else:
                fg = None
        else:
            fg = torch.zeros(0, dtype=torch.long) if want_fg and not padded else None
        if padded:
            depth.copy_(dbuf[:, :H, :W])
            labels.copy_(lbuf[:, :H, :W])
        return fg

    # Both kernels use float arithmetic only: on CPU, torch's bool masks and `where` cost
    # ~20x a multiply, and sqrt of zero or negative inputs takes a slow path. A rejected
    # root is pushed beyond `far` by adding a huge multiple of how much it violates its
    # condition (negative discriminant, outside the tangent band) instead of masking.
    _HUGE = 1e20

    def _intersect_simple(self, V: Tensor, half: Tensor, t0: Tensor) -> Tensor:
        """Nearest hit depth per pixel where A > 0: (P, 64) float32, huge where missed.

        With A > 0 the near root r1 of the side quadric is where the ray enters the infinite
        cone. If it lies in the tangent band it is the hit; otherwise the ray can only enter
        through the end cap on the side of the band it missed (the cross-section at the band
        edge lies inside that end sphere), so one sphere, chosen by the side, is solved.
        """
        nA, hB, C, ndd, ms, md, Cs, Cd, y0m, yd = V.unbind(0)
        huge = self._HUGE
        disc = torch.addcmul(hB * hB, nA, C)
        sq = disc.abs().sqrt_()
        miss = disc.clamp_max_(0.0)  # <= 0, nonzero where the line misses the infinite cone
        r1 = (hB + sq).div_(nA)
        yy = torch.addcmul(y0m, r1, yd)  # axial position relative to the band centre
        side = yy.sign()
        outside = yy.abs_().sub_(half).clamp_min_(0.0).sign_()  # 1 outside the band, else 0
        m = torch.addcmul(ms, side, md)
        h = torch.addcmul(m * m, ndd, torch.addcmul(Cs, side, Cd))
        rs = h.abs().sqrt_().add_(m).div_(ndd)
        rs.sub_(h.clamp_max_(0.0), alpha=huge)
        hit = torch.addcmul(r1, outside, rs.sub_(r1))
        return hit.sub_(miss, alpha=huge).add_(t0)

    def _intersect_full(self, V: Tensor, half: Tensor, t0: Tensor) -> Tensor:
        """Nearest hit depth per pixel, any A: (P, 64) float32, huge where missed.

        Both roots of the side quadric are kept where they lie in the tangent band (when A
        < 0 the ray runs within the cone's half angle of its axis and the far root can be
        the entry), and both end spheres are solved.
        """
        nA, hB, C, ndd, ms, md, Cs, Cd, y0m, yd = V.unbind(0)
        huge = self._HUGE
        disc = torch.addcmul(hB * hB, nA, C)
        sq = disc.abs().sqrt_()
        miss = disc.clamp_max_(0.0)
        inv = nA.reciprocal()
        r1 = (hB + sq).mul_(inv)
        r2 = (hB - sq).mul_(inv)
        out1 = torch.addcmul(y0m, r1, yd).abs_().sub_(half).clamp_min_(0.0).sub_(miss)
        out2 = torch.addcmul(y0m, r2, yd).abs_().sub_(half).clamp_min_(0.0).sub_(miss)
        best = torch.minimum(r1.add_(out1, alpha=huge), r2.add_(out2, alpha=huge))
        inv_d = ndd.reciprocal()
        for m, c in ((ms - md, Cs - Cd), (ms + md, Cs + Cd)):
            h = torch.addcmul(m * m, ndd, c)
            root = h.abs().sqrt_().add_(m).mul_(inv_d)
            best = torch.minimum(best, root.sub_(h.clamp_max_(0.0), alpha=huge))
        return best.add_(t0)


_RENDERERS: Dict[Tuple, DepthRenderer] = {}


def render(q: Tensor, bones: Tensor, camera: Optional[Camera] = None, noise: Optional[nn.Module] = None,
           generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Tensor]:
    """Render depth images and part labels of bodies in poses `q`.

    Args:
        q: (B, 38) joint coordinates; q[:, 0:3] is the pelvis position in the camera frame.
        bones: (n_bones,) or (B, n_bones) metres (lengths then radii).
        camera: the camera; Kinect v2 if None.
        noise: optional sensor noise model (`noise.KinectNoise`) applied after rendering.
        generator: randomness for the noise.

    Returns:
        depth: (B, H, W) float32 metres, `BACKGROUND` (100.0) where nothing is hit or the hit
        lies outside [camera.near, camera.far].
        labels: (B, H, W) uint8 part labels, 0 exactly where depth is `BACKGROUND`.

    Raises:
        ValueError (`body.BonesShapeError`) for a bad `bones`; ValueError for a bad `q`.
    """
    cam = camera if camera is not None else Camera.kinect_v2()
    key = tuple(sorted(cam.to_dict().items()))
    r = _RENDERERS.get(key)
    if r is None:
        r = DepthRenderer(cam)
        _RENDERERS[key] = r
    return r(q, bones, noise=noise, generator=generator)


# --------------------------------------------------------------------------- reference
def _round_cone_sdf(x: Tensor, a: Tensor, b: Tensor, ra: Tensor, rb: Tensor) -> Tensor:
    """Exact signed distance to round cones (convex hull of two spheres), float64.

    Args:
        x: (..., 3) points; a, b: (..., 3) end centres; ra, rb: (...,) radii.
    """
    ba = b - a
    L = ba.norm(dim=-1)
    da = (x - a).norm(dim=-1) - ra
    db = (x - b).norm(dim=-1) - rb
    both = torch.minimum(da, db)
    cone = L > (ra - rb).abs() + 1e-12
    Ls = torch.where(cone, L, torch.ones_like(L))
    w = ba / Ls.unsqueeze(-1)
    y = ((x - a) * w).sum(-1)
    rho = (x - a - y.unsqueeze(-1) * w).norm(dim=-1)
    sin = torch.where(cone, (ra - rb) / Ls, torch.zeros_like(L))
    cos = torch.sqrt(1.0 - sin * sin)
    k = y * cos - rho * sin  # position along the tangent line in the (axis, radial) plane
    side = y * sin + rho * cos - ra
    d = torch.where(k < 0, da, torch.where(k > L * cos, db, side))
    return torch.where(cone, d, both)


def raycast_reference(q: Tensor, bones: Tensor, camera: Camera, pixels: Tensor, iterations: int = 300,
                      body: Optional[BodyModel] = None, return_ambiguous: bool = False):
    """Brute-force ray casting for tests: sphere tracing of every primitive, no culling.

    Each pixel's ray is marched against each primitive separately with the primitive's
    exact signed distance function (float64; steps kept safe under the per-axis scale).
    Rays that stall close to a surface (grazing) are resolved by a fine scan for a sign
    change of the distance along the ray followed by bisection. The nearest hit wins.
    Shares only the primitive definitions (`body.py`) with `DepthRenderer`, not its
    closed-form solver or its tile culling.

    Args:
        q: (B, 38). bones: (n_bones,) or (B, n_bones). camera: the camera.
        pixels: (B, N, 2) integer pixel coordinates (u = column, v = row).
        iterations: sphere-tracing steps.
        return_ambiguous: also return a (B, N) bool flag for rays whose answer is
            numerically fragile: a tangent contact within 1e-7 m without a resolvable
            crossing, a march that did not finish in `iterations` steps, or two primitives hit within 0.1 mm of each other (a label tie at the renderer's depth-key resolution).

    Returns:
        depth: (B, N) float64 metres (`BACKGROUND` for misses or hits outside [near, far]).
        labels: (B, N) long part labels (0 for background). [ambiguous: (B, N) bool.]
    """
    with single_threaded_ops(), torch.no_grad():
        return _raycast_reference(q, bones, camera, pixels, iterations, body, return_ambiguous)


def _raycast_reference(q: Tensor, bones: Tensor, camera: Camera, pixels: Tensor, iterations: int,
                       body: Optional[BodyModel], return_ambiguous: bool):
    body = body if body is not None else BodyModel()
    P = body.primitives(q, bones)
    f64 = torch.float64
    B, N = pixels.shape[0], pixels.shape[1]
    u, v = pixels[..., 0].to(f64), pixels[..., 1].to(f64)
    d = torch.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, torch.ones_like(u)], -1)  # (B, N, 3)
    dn = d.norm(dim=-1)
    smin = body.scale.min(-1).values  # (K,)
    K = smin.shape[0]
    M = P.M.unsqueeze(1)  # (B, 1, K, 3, 3)
    o = -(M @ P.origin.unsqueeze(1).unsqueeze(-1)).squeeze(-1)  # camera centre, local coords (B, 1, K, 3)
    e = (M @ d.unsqueeze(2).unsqueeze(-1)).squeeze(-1)  # (B, N, K, 3)
    a, b = P.a.unsqueeze(1), P.b.unsqueeze(1)
    ra, rb = P.ra.unsqueeze(1), P.rb.unsqueeze(1)
    step_scale = smin / dn.unsqueeze(-1)  # world-safe depth step per unit of local distance

    def sdf(t: Tensor) -> Tensor:
        return _round_cone_sdf(o + t.unsqueeze(-1) * e, a, b, ra, rb)

    t = torch.zeros(B, N, K, dtype=f64)
    limit = camera.far + 1.0
    for _ in range(iterations):
        t = torch.where(t < limit, t + sdf(t).clamp_min(0.0) * step_scale, t)
    dist = sdf(t)
    hit = (dist.abs() < 1e-10) & (t < limit)
    unfinished = ~hit & (t < limit) & (dist * smin >= 1e-3)  # still marching: undecided
    # Stalled near a surface: scan 5 cm ahead in 0.05 mm steps for a crossing, then bisect.
    stall = ~hit & (t < limit) & (dist * smin < 1e-3)
    tangent = torch.zeros_like(hit)
    if bool(stall.any()):
        idx = stall.nonzero(as_tuple=True)
        ts, es, os_ = t[idx], e[idx], o.expand(B, N, K, 3)[idx]
        aa, bb_ = a.expand(B, N, K, 3)[idx], b.expand(B, N, K, 3)[idx]
        rra, rrb = ra.expand(B, N, K)[idx], rb.expand(B, N, K)[idx]
        steps = torch.linspace(0.0, 0.05, 1001, dtype=f64)
        tt = ts.unsqueeze(1) + steps  # (S, 1001)
        vals = _round_cone_sdf(os_.unsqueeze(1) + tt.unsqueeze(-1) * es.unsqueeze(1), aa.unsqueeze(1),
                               bb_.unsqueeze(1), rra.unsqueeze(1), rrb.unsqueeze(1))
        neg = vals < 0
        found = neg.any(1)
        first = torch.argmax(neg.to(torch.int8), 1)
        hi_t = tt.gather(1, first.unsqueeze(1)).squeeze(1)
        lo_t = hi_t - (steps[1] - steps[0])
        for _ in range(60):
            mid = 0.5 * (lo_t + hi_t)
            vm = _round_cone_sdf(os_ + mid.unsqueeze(-1) * es, aa, bb_, rra, rrb)
            lo_t = torch.where(vm >= 0, mid, lo_t)
            hi_t = torch.where(vm >= 0, hi_t, mid)
        t[idx] = torch.where(found, hi_t, ts)
        hit[idx] = found
        tangent[idx] = ~found & (vals.abs().min(1).values * smin[idx[2]] < 1e-7)
    th = torch.where(hit, t, torch.full_like(t, _INF))
    best, k = th.min(-1)
    lab = P.part[k]
    valid = torch.isfinite(best) & (best >= camera.near) & (best <= camera.far)
    depth = torch.where(valid, best, torch.full_like(best, BACKGROUND))
    labels = torch.where(valid, lab, torch.zeros_like(lab))
    if return_ambiguous:
        srt = th.sort(-1).values
        tie = valid & ((srt[..., 1] - srt[..., 0]) < 1e-4)
        touch = ((tangent | unfinished) & (t < best.unsqueeze(-1) + 1e-6)).any(-1)
        return depth, labels, tie | touch
    return depth, labels
