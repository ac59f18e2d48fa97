"""Frames stored as foreground crops in one flat array, read without full images.

Training reads depth at millions of probe pixels from datasets that would not fit
in memory as full images. `CompactDepth` keeps each frame as the dense uint16
millimetre crop of its foreground bounding box (about 40 KB a frame at 2-3 m, from
`data.dataset.DepthDataset.foreground_crops`) and reads probes straight from there,
bit-identical to decoding the images first.
`SpilledDepth` keeps the same crops in an unlinked temporary file instead and reads
the crops of a chunk of frames when they are probed: the training frames of a paper-size
run (159 K frames, about 45 KB each) would otherwise hold 7 GB of memory for the whole fit.
`DepthSource` is any of the three forms: full images `(B, H, W)`, a `CompactDepth` or a
`SpilledDepth`.
"""

import os
import tempfile
from typing import IO, Any, Optional, Tuple, Union

import numpy as np

import torch
from torch import Tensor

from .. import BACKGROUND

__all__ = ["CompactDepth", "DepthSource", "SpilledDepth", "source_len", "source_select"]


class _CropTable:
    """Where each stored frame's crop lies and which stored frames a view holds.

    The layout `CompactDepth` (crops in memory) and `SpilledDepth` (crops in a file) share.

    Args:
        offsets: (N,) int64 start of each stored frame's crop (elements).
        bboxes: (N, 4) int (x0, y0, w, h) per stored frame.
        height, width: full image size.
        indices: (B,) long stored-frame index of each batch row; all if None.
        scale: metres per stored unit.
        background_value: stored value meaning "no foreground".
    """

    def __init__(self, offsets: Tensor, bboxes: Tensor, height: int, width: int,
                 indices: Optional[Tensor], scale: float, background_value: int) -> None:
        if bboxes.dim() != 2 or bboxes.shape[1] != 4 or offsets.shape != bboxes.shape[:1]:
            raise ValueError(f"bboxes must be (N, 4) and offsets (N,), got {tuple(bboxes.shape)} and "
                             f"{tuple(offsets.shape)}")
        self.offsets = offsets.long()
        self.bboxes = bboxes.long()
        self.height, self.width = int(height), int(width)
        self.indices = torch.arange(bboxes.shape[0]) if indices is None else torch.as_tensor(indices).long()
        self.scale = float(scale)
        self.background_value = int(background_value)

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    @property
    def shape(self) -> Tuple[int, int, int]:
        return (len(self), self.height, self.width)


class CompactDepth(_CropTable):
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
        super().__init__(offsets, bboxes, height, width, indices, scale, background_value)
        self.flat = flat
        # torch.take has no uint16 kernel: read uint16 storage through an int16 view.
        # Values of 2**15 mm (32.8 m) and above then turn negative; like 0 they are
        # not a depth a Kinect reports, so `raw > 0` rejects them together with the
        # usual background codes 0 and 65535 in one comparison.
        self._flat_view = flat.view(torch.int16) if flat.dtype == torch.uint16 else flat
        self._extra_bg = 0 < self.background_value < 32768
        inv = 1.0 / self.scale
        self._inv_scale: Optional[float] = float(round(inv)) if abs(inv - round(inv)) < 1e-9 * inv else None

    def select(self, rows: Tensor) -> "CompactDepth":
        """The sub-batch `rows` (indices into this source's batch dimension)."""
        return CompactDepth(self.flat, self.offsets, self.bboxes, self.height, self.width,
                            self.indices[torch.as_tensor(rows).long()], self.scale, self.background_value)

    def loaded(self) -> "CompactDepth":
        """The frames in memory: this source itself (`SpilledDepth.loaded` reads them)."""
        return self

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
    def from_dataset(ds: Any, rows: Optional[Any] = None, chunk: int = 4096) -> "CompactDepth":
        """Dense foreground crops of a `data.dataset.DepthDataset` split (no full images).

        Args:
            ds: a `DepthDataset` (see `DepthDataset.foreground_crops`).
            rows: positions in the split to take (all if None), in order.
            chunk: frames decoded per numpy pass.
        """
        flat, offsets, boxes = ds.foreground_crops(rows, chunk)
        return CompactDepth(torch.from_numpy(flat), torch.from_numpy(offsets), torch.from_numpy(boxes),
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


class SpilledDepth(_CropTable):
    """Foreground crops like `CompactDepth`'s, kept in a temporary file and read per chunk.

    The crops of every stored frame lie back to back in one unlinked file (native uint16,
    the `flat` of a `CompactDepth`), so they take disk (and, while memory is free, the
    kernel's page cache) instead of the process's memory, and nothing is left behind
    when the process ends, however it ends. `select` is a view, like `CompactDepth.select`;
    reading depth (`read`, `read_points`, `images`) first reads the crops of the view's
    frames into a `CompactDepth` (`loaded`), so a caller bounds the memory by probing a
    chunk of frames at a time, as `model.features.compute_features` does. The pixels read
    are the same bits as the in-memory crops'.

    Args:
        file: the open binary file holding the crops (shared by every view).
        offsets: (N,) int64 element offset of each stored frame's crop in the file.
        bboxes: (N, 4) int (x0, y0, w, h) per stored frame.
        height, width: full image size.
        indices: (B,) long stored-frame index of each batch row; all if None.
        scale: metres per stored unit.
        background_value: stored value meaning "no foreground".
    """

    def __init__(self, file: IO[bytes], offsets: Tensor, bboxes: Tensor, height: int, width: int,
                 indices: Optional[Tensor] = None, scale: float = 0.001, background_value: int = 0) -> None:
        super().__init__(offsets, bboxes, height, width, indices, scale, background_value)
        self.file = file

    def select(self, rows: Tensor) -> "SpilledDepth":
        """The sub-batch `rows` (indices into this source's batch dimension), read nothing yet."""
        return SpilledDepth(self.file, self.offsets, self.bboxes, self.height, self.width,
                            self.indices[torch.as_tensor(rows).long()], self.scale, self.background_value)

    def loaded(self) -> CompactDepth:
        """The crops of this view's frames read into memory: a `CompactDepth` of B frames.

        Frames whose crops follow each other in the file (a chunk of consecutive rows) are
        read with one system call per run of them.
        """
        idx = self.indices
        bb = self.bboxes[idx]
        sizes = bb[:, 2] * bb[:, 3]  # (B,) elements of each crop
        offs = torch.cumsum(sizes, 0) - sizes  # (B,) where each lands in the chunk
        flat = np.empty(int(sizes.sum()), dtype=np.uint16)
        start = self.offsets[idx]
        if idx.numel():
            # runs of frames stored back to back: one read each
            brk = torch.nonzero(start[1:] != start[:-1] + sizes[:-1]).flatten() + 1
            bounds = [0] + brk.tolist() + [idx.numel()]
            fd = self.file.fileno()
            for a, b in zip(bounds[:-1], bounds[1:]):
                lo, hi = int(offs[a]), int(offs[b - 1] + sizes[b - 1])
                _pread_into(fd, flat[lo:hi], int(start[a]) * 2)
        return CompactDepth(torch.from_numpy(flat), offs, bb, self.height, self.width, scale=self.scale,
                            background_value=self.background_value)

    def read(self, u: Tensor, v: Tensor, inside: Tensor) -> Tensor:
        """`CompactDepth.read` of this view's frames (read from the file first)."""
        return self.loaded().read(u, v, inside)

    def read_points(self, X: Tensor, intrinsics: Tensor) -> Tensor:
        """`CompactDepth.read_points` of this view's frames (read from the file first)."""
        return self.loaded().read_points(X, intrinsics)

    def images(self, rows: Optional[Tensor] = None) -> Tensor:
        """Decompress into full images (tests and previews only): (B, H, W) float32."""
        return (self if rows is None else self.select(rows)).loaded().images()

    @staticmethod
    def _writer(directory: Optional[str]) -> IO[bytes]:
        # an unlinked file: the kernel removes it when the last descriptor closes, also
        # when the process is killed
        return tempfile.TemporaryFile(prefix="cascade_torch-crops-", dir=directory)

    @staticmethod
    def from_dataset(ds: Any, rows: Optional[Any] = None, chunk: int = 512,
                     directory: Optional[str] = None) -> "SpilledDepth":
        """`CompactDepth.from_dataset`'s crops, written to a temporary file chunk by chunk.

        Only `chunk` frames are decoded at a time (the decoder's temporaries are about
        300 KB a frame), so neither the crops nor the decoding hold the split in memory.

        Args:
            ds: a `DepthDataset` (see `DepthDataset.foreground_crops`).
            rows: positions in the split to take (all if None), in order.
            chunk: frames decoded per pass.
            directory: where the temporary file goes (None: the system's temporary folder).
        """
        sel = np.arange(len(ds), dtype=np.int64) if rows is None else np.asarray(
            rows.cpu().numpy() if isinstance(rows, Tensor) else rows, dtype=np.int64).reshape(-1)
        f = SpilledDepth._writer(directory)
        offsets, boxes, pos = [], [], 0
        for a in range(0, sel.shape[0], chunk):
            flat, off, box = ds.foreground_crops(sel[a: a + chunk], chunk)
            f.write(memoryview(np.ascontiguousarray(flat, dtype=np.uint16)))
            offsets.append(off + pos)
            boxes.append(box)
            pos += int(flat.shape[0])
        f.flush()
        off_all = np.concatenate(offsets) if offsets else np.zeros(0, dtype=np.int64)
        box_all = np.concatenate(boxes) if boxes else np.zeros((0, 4), dtype=np.int64)
        return SpilledDepth(f, torch.from_numpy(off_all), torch.from_numpy(box_all), int(ds.height), int(ds.width),
                            scale=0.001, background_value=0)

    @staticmethod
    def spill(src: CompactDepth, directory: Optional[str] = None, chunk: int = 4096) -> "SpilledDepth":
        """The frames of an in-memory `CompactDepth` (its batch rows, in order) moved to a file.

        Raises:
            ValueError: `src` is not stored as uint16 (other storage reads values of 2**15
                and above as depth, which the file's uint16 would not).
        """
        if src.flat.dtype != torch.uint16:
            raise ValueError(f"only uint16 crops can be spilled to a file, got {src.flat.dtype}")
        f = SpilledDepth._writer(directory)
        offsets, boxes, pos = [], [], 0
        for a in range(0, len(src), chunk):
            part = src.select(torch.arange(a, min(len(src), a + chunk)))
            bb = part.bboxes[part.indices]
            sizes = bb[:, 2] * bb[:, 3]
            for i, n in zip(part.offsets[part.indices].tolist(), sizes.tolist()):
                f.write(memoryview(src.flat[i: i + n].numpy()))
            offsets.append(torch.cumsum(sizes, 0) - sizes + pos)
            boxes.append(bb)
            pos += int(sizes.sum())
        f.flush()
        off = torch.cat(offsets) if offsets else torch.zeros(0, dtype=torch.long)
        box = torch.cat(boxes) if boxes else torch.zeros(0, 4, dtype=torch.long)
        return SpilledDepth(f, off, box, src.height, src.width, scale=src.scale,
                            background_value=src.background_value)


def _pread_into(fd: int, out: np.ndarray, offset: int) -> None:
    """Fill `out` with the bytes of `fd` from `offset` on (positional reads: no shared file
    position, so threads may read at once).

    Raises:
        OSError: the file ends early (truncated while in use).
    """
    view = memoryview(out).cast("B")
    done = 0
    while done < view.nbytes:
        n = os.preadv(fd, [view[done:]], offset + done)
        if n <= 0:
            raise OSError(f"temporary depth file ends at byte {offset + done}, {view.nbytes - done} bytes short")
        done += n


DepthSource = Union[Tensor, CompactDepth, SpilledDepth]


def source_len(source: DepthSource) -> int:
    """Number of frames B of a depth source."""
    return int(source.shape[0]) if isinstance(source, Tensor) else len(source)


def source_select(source: DepthSource, rows: Tensor) -> DepthSource:
    """Rows `rows` of a depth source (a view for compact storage)."""
    return source[rows] if isinstance(source, Tensor) else source.select(rows)
