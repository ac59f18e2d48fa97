"""Tests of cascade_torch.data.compact: crops in memory and crops spilled to a file read the same bits."""

import os

import numpy as np
import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.data.compact import CompactDepth, SpilledDepth, source_len, source_select
from cascade_torch.data.dataset import DatasetWriter, DepthDataset

H, W = 40, 56
CAM = {"width": W, "height": H, "fx": 40.0, "fy": 40.0, "cx": 27.5, "cy": 19.5, "near": 0.5, "far": 4.5}


def _images(n: int, seed: int) -> torch.Tensor:
    """(n, H, W) millimetre-exact depth blobs, one empty frame, a dropout hole and a far reading."""
    g = torch.Generator().manual_seed(seed)
    d = torch.full((n, H, W), BACKGROUND)
    for b in range(n):
        y0, x0 = (int(v) for v in torch.randint(0, 20, (2,), generator=g))
        h, w = (int(v) for v in torch.randint(2, 20, (2,), generator=g))
        d[b, y0:y0 + h, x0:x0 + w] = torch.round((0.6 + 3.5 * torch.rand(h, w, generator=g)) * 1000) / 1000
    d[2] = BACKGROUND
    d[3, 5:9, 5:9] = BACKGROUND  # a hole inside the crop
    return d


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    n = 23
    d = _images(n, 0)
    path = tmp_path_factory.mktemp("compact") / "ds"
    with DatasetWriter(path, CAM, n_dof=38, n_joints=24, n_bones=24) as w:
        w.add(d, (d < 50).to(torch.uint8), torch.zeros(n, 38), torch.ones(n, 24), torch.zeros(n, 24, 3),
              torch.zeros(n, dtype=torch.long), torch.arange(n), torch.zeros(n, dtype=torch.long))
        w.finish(["c0"], (1.0, 0.0, 0.0), 0)
    return DepthDataset(path, "all", verify="full")


def _points(n: int, P: int, seed: int) -> torch.Tensor:
    """(3, n, P) camera-frame points, some outside the image and some behind the camera."""
    g = torch.Generator().manual_seed(seed)
    X = torch.empty(3, n, P)
    X[0] = 2.0 * torch.rand(n, P, generator=g) - 1.0
    X[1] = 1.6 * torch.rand(n, P, generator=g) - 0.8
    X[2] = 3.0 * torch.rand(n, P, generator=g) - 0.2
    return X


@pytest.mark.parametrize("chunk", [1, 4, 512])
def test_spilled_crops_read_like_crops_in_memory(dataset, tmp_path, chunk):
    mem = CompactDepth.from_dataset(dataset)
    spilled = SpilledDepth.from_dataset(dataset, chunk=chunk, directory=str(tmp_path))
    assert len(spilled) == len(mem) == source_len(spilled) and spilled.shape == (len(mem), H, W)
    assert torch.equal(spilled.images(), mem.images())
    assert torch.equal(spilled.loaded().flat, mem.flat)  # the same bytes, decoded chunk by chunk
    intr = torch.tensor([CAM["fx"], CAM["fy"], CAM["cx"], CAM["cy"]])
    X = _points(len(mem), 300, 1)
    assert torch.equal(spilled.read_points(X.clone(), intr), mem.read_points(X.clone(), intr))
    # views in any order, with repeats: read from the file on demand, the same bits
    rows = torch.tensor([7, 3, 3, 22, 0, 1, 2])
    assert torch.equal(source_select(spilled, rows).images(), mem.images(rows))
    u = torch.randint(-3, W + 3, (rows.numel(), 50), generator=torch.Generator().manual_seed(2))
    v = torch.randint(-3, H + 3, (rows.numel(), 50), generator=torch.Generator().manual_seed(3))
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    assert torch.equal(spilled.select(rows).read(u, v, inside), mem.select(rows).read(u, v, inside))


def test_spilled_file_leaves_nothing_behind(dataset, tmp_path):
    spilled = SpilledDepth.from_dataset(dataset, rows=[4, 5, 6], directory=str(tmp_path))
    assert os.listdir(tmp_path) == []  # unlinked at once: nothing to clean up after a crash
    assert torch.equal(spilled.images(), CompactDepth.from_dataset(dataset, rows=[4, 5, 6]).images())


def test_spilled_file_cut_short_is_an_error(dataset, tmp_path):
    spilled = SpilledDepth.from_dataset(dataset, directory=str(tmp_path))
    os.ftruncate(spilled.file.fileno(), 10)
    with pytest.raises(OSError, match="short"):
        spilled.images()


def test_spill_of_images_and_of_selected_rows():
    d = _images(9, 4)
    mem = CompactDepth.from_images(d)
    assert torch.equal(SpilledDepth.spill(mem, chunk=2).images(), d)
    rows = torch.tensor([8, 1, 5])
    assert torch.equal(SpilledDepth.spill(mem.select(rows)).images(), d[rows])
    as_int32 = CompactDepth(mem.flat.to(torch.int32), mem.offsets, mem.bboxes, H, W)
    with pytest.raises(ValueError, match="uint16"):
        SpilledDepth.spill(as_int32)


def test_empty_frames_and_empty_sets(tmp_path):
    d = torch.full((3, H, W), BACKGROUND)
    spilled = SpilledDepth.spill(CompactDepth.from_images(d), directory=str(tmp_path))
    assert torch.equal(spilled.images(), d)
    none = spilled.select(torch.zeros(0, dtype=torch.long))
    assert len(none) == 0 and none.images().shape == (0, H, W)


def test_damaged_dataset_is_refused_before_anything_is_spilled(dataset, tmp_path):
    import shutil

    from cascade_torch.data.dataset import DatasetError

    path = tmp_path / "ds"
    shutil.copytree(dataset.path, path)
    with open(path / "depth.u16", "r+b") as fh:
        fh.seek(7)
        b = fh.read(1)
        fh.seek(7)
        fh.write(bytes([b[0] ^ 0x40]))
    for level in ("quick", "full"):
        with pytest.raises(DatasetError, match="damaged"):
            DepthDataset(path, "all", verify=level)
