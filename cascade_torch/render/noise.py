"""Kinect v2 (time-of-flight) sensor noise applied to exact synthetic depth images.

The renderer produces exact depth; a real Kinect v2 adds axial noise that grows with
distance and with the angle between the viewing ray and the surface normal, jitters
silhouettes (lateral noise) and smears them into "flying" mixed pixels between fore-
and background, returns nothing at grazing incidence and at some edges, and reports
whole millimetres. `KinectNoise` models each effect with its own switch, draws all
randomness from an explicit `torch.Generator`, and keeps the renderer's invariant:
labels are 0 exactly where depth is `BACKGROUND`.

Axial model (Fankhauser et al., "Kinect v2 for mobile robot navigation: evaluation and
modeling", ICAR 2015), z in metres, theta the incidence angle in radians:

    sigma_z(z, theta) [mm] = 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^(3/2) theta^2 / (pi/2 - theta)^2

NOT VERIFIED against the paper itself: its text was not available while writing this
module. The constants agree with two independent third-party implementations that cite
the paper. The same sources give a lateral noise of about 1.6 px, the default
`lateral_sigma_px`. Incidence angles come from surface normals estimated from the clean
depth image.

All per-pixel work runs on lists of the pixels each effect can touch (the foreground,
its neighbours, the silhouette band), so the cost follows the person's size on screen
like the renderer's.
"""

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .. import BACKGROUND
from .raster import single_threaded_ops

__all__ = ["KinectNoise", "axial_sigma", "incidence_cosine"]


def axial_sigma(z: Tensor, theta: Tensor) -> Tensor:
    """Axial (depth) noise standard deviation of the Kinect v2, metres.

    Args:
        z: (...) depth in metres. theta: (...) incidence angle in radians, in [0, pi/2).

    Returns:
        (...) sigma in metres (Fankhauser et al. 2015; see the module docstring).
    """
    th = theta.clamp(0.0, math.pi / 2 - 1e-3)
    zc = z.clamp_min(0.0)
    mm = 1.5 - 0.5 * zc + 0.3 * zc * zc + 0.1 * zc.pow(1.5) * th * th / (math.pi / 2 - th) ** 2
    return mm * 1e-3


def incidence_cosine(depth: Tensor, x: Tensor, y: Tensor, fx: float, fy: float) -> Tensor:
    """Cosine of the angle between each pixel's viewing ray and the surface normal.

    The depth derivatives along u and v are one-sided differences, taking per axis the
    side with the smaller step: a discontinuity or the background (a step of ~100 m) on
    one side does not bend the normal, and a pixel with steps on both sides (a
    one-pixel sliver, a silhouette corner) comes out at grazing incidence. With
    z_u, z_v the derivatives, p = fx z_u, r = fy z_v and the ray (x, y, 1), the normal
    is (-p, -r, x p + y r + z), so cos = z / (|normal| |ray|).

    Args:
        depth: (B, H, W) metres. x: (B or 1, 1, W) and y: (B or 1, H, 1) ray coordinates
            (u - cx)/fx and (v - cy)/fy of the pixels. fx, fy: focal lengths.

    Returns:
        (B, H, W) cosines in [0, 1]; meaningful at foreground pixels only. Pixels at the
        image border use the inner side only.
    """
    zp = F.pad(depth.unsqueeze(1), (1, 1, 1, 1), mode="replicate").squeeze(1)
    return _incidence_cos(depth, zp[:, 1:-1, 2:], zp[:, 1:-1, :-2], zp[:, 2:, 1:-1], zp[:, :-2, 1:-1], x, y, fx, fy)


def _incidence_cos(z: Tensor, zr: Tensor, zl: Tensor, zd: Tensor, zu: Tensor, x: Tensor, y: Tensor,
                   fx: float, fy: float) -> Tensor:
    """`incidence_cosine` from a pixel's depth z, its right/left/down/up neighbours and
    its ray (x, y, 1); all arguments broadcast together."""

    def deriv(fwd: Tensor, bwd: Tensor) -> Tensor:
        df, db = fwd - z, z - bwd
        s = (db.abs() - df.abs()).sign_()  # +1: the forward step is smaller
        return torch.addcmul(0.5 * (df + db), s, 0.5 * (df - db))

    p, r = deriv(zr, zl).mul_(fx), deriv(zd, zu).mul_(fy)
    nz = torch.addcmul(torch.addcmul(z, x, p), y, r)
    norm2 = (p * p).addcmul_(r, r).addcmul_(nz, nz).mul_(x * x + y * y + 1.0)
    return (z / norm2.sqrt_().clamp_min_(1e-30)).clamp_(0.0, 1.0)


class KinectNoise(nn.Module):
    """Kinect v2 depth noise; every effect has its own switch (Hydra-friendly kwargs).

    Args:
        axial: Gaussian depth noise with `axial_sigma(z, theta)` times `axial_scale`.
        lateral: silhouette jitter: pixels within `lateral_band` px of a depth
            discontinuity (either side) take depth and label from a neighbour displaced by
            a rounded Gaussian offset of `lateral_sigma_px` per axis, clipped to the band.
        flying: mixed pixels: a pixel on the near side of a discontinuity moves towards
            the far side by a uniform fraction, with probability `flying_prob`; against the
            background (no return within range) by up to `flying_max` metres.
        dropout: pixels at grazing incidence return nothing with probability rising
            linearly from 0 at `grazing_deg[0]` to 1 at `grazing_deg[1]`; silhouette
            pixels drop with probability `edge_dropout_prob`; any pixel with
            `random_dropout`.
        quantize: round depth to `quantum` metres (1 mm, the sensor's unit).
        edge_threshold: depth step (metres) between 4-neighbours that counts as an edge.

    Call: `noise(depth, labels, camera, generator) -> (depth, labels)`, shapes (B, H, W).
    The same inputs and generator state give bit-identical outputs.
    """

    supports_inplace = True  # the renderer may pass inplace=True and fg_index
    CHUNK = 8  # frames processed together: keeps the per-pixel lists cache-sized

    def __init__(self, axial: bool = True, lateral: bool = True, flying: bool = True, dropout: bool = True,
                 quantize: bool = True, axial_scale: float = 1.0, lateral_sigma_px: float = 1.6,
                 lateral_band: int = 2, flying_prob: float = 0.3, flying_max: float = 0.15,
                 grazing_deg: Tuple[float, float] = (75.0, 85.0), edge_dropout_prob: float = 0.1,
                 random_dropout: float = 0.0, quantum: float = 0.001, edge_threshold: float = 0.05) -> None:
        super().__init__()
        try:
            g0, g1 = (float(x) for x in grazing_deg)
        except (TypeError, ValueError):
            raise ValueError(f"KinectNoise grazing_deg must be a pair of degrees, got {grazing_deg!r}") from None
        checks = [
            ("axial_scale", axial_scale, axial_scale >= 0),
            ("lateral_sigma_px", lateral_sigma_px, lateral_sigma_px >= 0),
            ("lateral_band", lateral_band, isinstance(lateral_band, int) and 0 <= lateral_band <= 8),
            ("flying_prob", flying_prob, 0 <= flying_prob <= 1), ("flying_max", flying_max, flying_max >= 0),
            ("grazing_deg", grazing_deg, 0 < g0 < g1 <= 90),
            ("edge_dropout_prob", edge_dropout_prob, 0 <= edge_dropout_prob <= 1),
            ("random_dropout", random_dropout, 0 <= random_dropout <= 1), ("quantum", quantum, quantum > 0),
            ("edge_threshold", edge_threshold, edge_threshold > 0),
        ]
        for name, value, ok in checks:
            if not ok:
                raise ValueError(f"KinectNoise {name} is out of range: {value!r}")
        self.axial, self.lateral, self.flying = bool(axial), bool(lateral), bool(flying)
        self.dropout, self.quantize = bool(dropout), bool(quantize)
        self.axial_scale, self.lateral_sigma_px = float(axial_scale), float(lateral_sigma_px)
        self.lateral_band = lateral_band
        self.flying_prob, self.flying_max = float(flying_prob), float(flying_max)
        self.grazing = (math.radians(g0), math.radians(g1))
        self.edge_dropout_prob, self.random_dropout = float(edge_dropout_prob), float(random_dropout)
        self.quantum, self.edge_threshold = float(quantum), float(edge_threshold)

    def extra_repr(self) -> str:
        on = [n for n in ("axial", "lateral", "flying", "dropout", "quantize") if getattr(self, n)]
        return "on=" + ",".join(on)

    # ------------------------------------------------------------------ entry point
    def forward(self, depth: Tensor, labels: Tensor, camera, generator: Optional[torch.Generator] = None,
                inplace: bool = False, fg_index: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        """Apply the enabled effects.

        Args:
            depth: (B, H, W) float32 exact depth in metres, `BACKGROUND` where nothing.
            labels: (B, H, W) uint8 part labels.
            camera: `camera.Camera` (intrinsics for the incidence angles, depth range).
            generator: randomness; a generator seeded with 0 if None.
            inplace: overwrite `depth` and `labels` instead of copying them.
            fg_index: optional (N,) long flat indices into depth.view(-1) of exactly the
                foreground pixels, in any fixed order (the renderer knows them and saves a
                full-image scan). The random draws follow this order, so another order gives
                different, equally distributed noise.

        Returns:
            depth (B, H, W) float32, labels (B, H, W) uint8, 0 exactly where depth is
            `BACKGROUND`. The same inputs and generator state give bit-identical outputs.
        """
        if depth.dim() != 3 or depth.shape != labels.shape:
            raise ValueError(
                f"depth and labels must both be (B, H, W), got {list(depth.shape)} and {list(labels.shape)}")
        g = generator if generator is not None else torch.Generator().manual_seed(0)
        with single_threaded_ops(), torch.no_grad():
            d = depth if inplace else depth.clone()
            lab = labels if inplace else labels.clone()
            B, H, W = depth.shape
            if fg_index is not None:
                frame = torch.div(fg_index, H * W, rounding_mode="floor")
            # Fixed chunks of frames bound the scratch memory; the draws depend only on the
            # inputs, not on how a caller batched them internally.
            for s in range(0, B, self.CHUNK):
                e = min(B, s + self.CHUNK)
                zs, ls = depth[s:e].reshape(-1), labels[s:e].reshape(-1)
                if fg_index is None:
                    idx = (zs < BACKGROUND).nonzero().squeeze(1)
                else:
                    idx = fg_index[((frame >= s) & (frame < e)).nonzero().squeeze(1)] - s * H * W
                if idx.numel() > 0:
                    # Every read of the clean images happens before the first write, so in
                    # place the sources may be the outputs.
                    self._apply(zs, ls, d[s:e].view(-1), lab[s:e].view(-1), (e - s, H, W), idx, camera, g)
            return d, lab

    def _attributes(self, zs: Tensor, idx: Tensor, shape: torch.Size, camera
                    ) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """Depth, incidence cosine, deepest 4-neighbour and near-edge flag at flat pixels
        `idx` of the clean image, from neighbours read by index (clamped at the image
        border, which is not an edge)."""
        B, H, W = shape
        rest = idx % (H * W)
        v = torch.div(rest, W, rounding_mode="floor")
        u = rest - v * W
        z0 = zs.index_select(0, idx)
        zr = zs.index_select(0, idx + (u < W - 1).long())
        zl = zs.index_select(0, idx - (u > 0).long())
        zd = zs.index_select(0, idx + (v < H - 1).long() * W)
        zu = zs.index_select(0, idx - (v > 0).long() * W)
        xs = (u.to(torch.float32) - camera.cx) / camera.fx
        ys = (v.to(torch.float32) - camera.cy) / camera.fy
        cos = _incidence_cos(z0, zr, zl, zd, zu, xs, ys, camera.fx, camera.fy)
        far = torch.maximum(torch.maximum(zr, zl), torch.maximum(zd, zu))
        return z0, cos, far, (far - z0) > self.edge_threshold

    def _scratch_for(self, n: int) -> Tensor:
        """A reusable int32 buffer of at least n entries: its pages stay mapped between
        calls (a fresh one page-faults on every scattered write). Entries are only read
        where written in the same call, except in the membership test, which tolerates
        stale values."""
        buf = getattr(self, "_scratch", None)
        if buf is None or buf.numel() < n:
            buf = torch.empty(n, dtype=torch.int32)
            self._scratch = buf
        return buf[:n]

    def _apply(self, zs: Tensor, ls: Tensor, zo: Tensor, lo: Tensor, shape: torch.Size, F_: Tensor,
               camera, g: torch.Generator) -> None:
        """Noise from the clean flat images (zs, ls) into the flat outputs (zo, lo).

        All per-pixel work runs on index lists: the foreground F_, its 4-neighbours, and
        the silhouette band of the lateral jitter.
        """
        B, H, W = shape
        HW = H * W
        zv, cf, ff, ef = self._attributes(zs, F_, shape, camera)
        lv, pos = ls.index_select(0, F_), F_

        if self.lateral and self.lateral_band > 0 and self.lateral_sigma_px > 0:
            r = self.lateral_band
            E = F_.index_select(0, ef.nonzero().squeeze(1))
            if E.numel() > 0:
                # The band: pixels within r (Chebyshev) of an edge pixel, first occurrences only.
                ev = torch.div(E % HW, W, rounding_mode="floor")
                eu = E % W
                dv = torch.arange(-r, r + 1).repeat_interleave(2 * r + 1)
                du = torch.arange(-r, r + 1).repeat(2 * r + 1)
                # Clamping at the image border only adds duplicates, which are dropped below.
                cv = (ev.unsqueeze(1) + dv).clamp_(0, H - 1)
                cu = (eu.unsqueeze(1) + du).clamp_(0, W - 1)
                cand = ((E - ev * W - eu).unsqueeze(1) + cv * W + cu).view(-1)
                order = torch.arange(cand.numel(), dtype=torch.int32)
                first = self._scratch_for(B * HW)
                # (include_self=False would touch the whole buffer; reset only the candidates.)
                first.index_fill_(0, cand, cand.numel())
                first.scatter_reduce_(0, cand, order, "amin")
                band = cand.index_select(0, (first.index_select(0, cand) == order).nonzero().squeeze(1))
                # Foreground pixels in the band: their scratch entry names a candidate at the
                # same pixel (stale entries from earlier calls cannot pass this test).
                o = first.index_select(0, F_).clamp_(0, cand.numel() - 1).long()
                inband = cand.index_select(0, o) == F_
                bv = torch.div(band % HW, W, rounding_mode="floor")
                bu = band % W
                off = torch.randn(2, band.numel(), generator=g) * self.lateral_sigma_px
                off = off.round_().clamp_(-r, r).long()
                src = band - bv * W - bu + (bv + off[0]).clamp(0, H - 1) * W + (bu + off[1]).clamp(0, W - 1)
                now_fg = zs.index_select(0, src) < BACKGROUND
                ko = (~inband).nonzero().squeeze(1)
                kn = now_fg.nonzero().squeeze(1)
                sk = src.index_select(0, kn)
                zb, cb, fb, eb = self._attributes(zs, sk, shape, camera)
                lb = ls.index_select(0, sk)
                # The last reads of the clean images are done: outputs may alias them.
                gone = band.index_select(0, (~now_fg).nonzero().squeeze(1))  # now showing background
                zo.index_fill_(0, gone, BACKGROUND)
                lo.index_fill_(0, gone, 0)

                def merge(old: Tensor, new: Tensor) -> Tensor:
                    return torch.cat([old.index_select(0, ko), new])

                pos = merge(F_, band.index_select(0, kn))
                zv, lv = merge(zv, zb), merge(lv, lb)
                cf, ff, ef = merge(cf, cb), merge(ff, fb), merge(ef, eb)

        if self.flying and self.flying_prob > 0:
            eidx = ef.nonzero().squeeze(1)
            if eidx.numel() > 0:
                rnd = torch.rand(2, eidx.numel(), generator=g)
                z1, fe = zv[eidx], ff[eidx]
                target = torch.where(fe >= BACKGROUND, z1 + self.flying_max, fe)
                zv = zv.clone()
                zv[eidx] = torch.where(rnd[0] < self.flying_prob, z1 + rnd[1] * (target - z1), z1)
        keep = torch.ones(zv.shape, dtype=torch.bool)
        theta = torch.acos(cf) if self.axial or self.dropout else None
        if self.axial and self.axial_scale > 0 and theta is not None:
            zv = zv + axial_sigma(zv, theta) * self.axial_scale * torch.randn(zv.shape, generator=g)
        if self.dropout and theta is not None:
            g0, g1 = self.grazing
            # Probability linear in the angle between the two thresholds.
            p = ((theta - g0) / (g1 - g0)).clamp_(0.0, 1.0)
            if self.edge_dropout_prob > 0:
                sil = ef & (ff >= BACKGROUND)
                p = torch.where(sil, (p + self.edge_dropout_prob).clamp_(max=1.0), p)
            if self.random_dropout > 0:
                p = 1.0 - (1.0 - p) * (1.0 - self.random_dropout)
            keep &= torch.rand(zv.shape, generator=g) >= p
        if self.quantize:
            inv = 1.0 / self.quantum
            if abs(inv - round(inv)) < 1e-6:  # 1 mm: k / 1000 is the float nearest to k mm
                zv = torch.round(zv * round(inv)) / round(inv)
            else:
                zv = torch.round(zv / self.quantum) * self.quantum
        keep &= (zv >= camera.near) & (zv <= camera.far)
        zo.index_copy_(0, pos, torch.where(keep, zv, torch.full_like(zv, BACKGROUND)).to(torch.float32))
        lo.index_copy_(0, pos, torch.where(keep, lv, torch.zeros_like(lv)))
