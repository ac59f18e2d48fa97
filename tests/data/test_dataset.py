"""Tests of the on-disk dataset format: codec, writer, reader, splits, failure modes."""

import json
import os

import numpy as np
import pytest
import torch

from cascade_torch import BACKGROUND
from cascade_torch.data.dataset import (DatasetError, DatasetWriter, DepthDataset, clip_split, decode_frames,
                                        encode_frames, random_frame_split)

H, W = 24, 32
CAM = {"width": W, "height": H, "fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "near": 0.5, "far": 4.5}


def _frames(B: int, seed: int):
    """Random blobs of depth with labels, plus the odd cases a noisy sensor produces."""
    g = torch.Generator().manual_seed(seed)
    depth = torch.full((B, H, W), BACKGROUND)
    labels = torch.zeros(B, H, W, dtype=torch.uint8)
    for b in range(B):
        y0, x0 = (int(v) for v in torch.randint(0, 12, (2,), generator=g))
        h, w = (int(v) for v in torch.randint(3, 12, (2,), generator=g))
        depth[b, y0:y0 + h, x0:x0 + w] = 0.5 + 4.0 * torch.rand(h, w, generator=g)
        labels[b, y0:y0 + h, x0:x0 + w] = torch.randint(1, 22, (h, w), generator=g, dtype=torch.uint8)
    if B >= 3:
        depth[0, 1, 1] = 2.0  # a reading without a label (flying pixel)
        labels[1, 0, 0] = 5  # a label without a reading (dropout)
        depth[2] = BACKGROUND  # an empty frame
        labels[2] = 0
    return depth, labels


def _write(path, n_batches=3, B=8, clips=("a", "b", "c", "d", "e", "f"), fractions=(0.5, 0.25, 0.25)):
    rows = []
    with DatasetWriter(path, CAM, n_dof=38, n_joints=24, n_bones=24) as w:
        for i in range(n_batches):
            d, l = _frames(B, i)
            q = torch.randn(B, 38)
            bones = torch.rand(B, 24)
            joints = torch.randn(B, 24, 3)
            clip = torch.tensor([(i * B + k) % len(clips) for k in range(B)], dtype=torch.int32)
            frame = torch.arange(B, dtype=torch.int32) + i * B
            w.add(d, l, q, bones, joints, clip, frame, torch.zeros(B, dtype=torch.int32))
            rows.append((d, l, q, bones, joints, clip, frame))
        w.finish(list(clips), fractions, seed=4, config_yaml="data: {name: test}\n", manifest_extra={"created": "x"})
    cat = [torch.cat([r[k] for r in rows]) for k in range(7)]
    return cat


def test_codec_round_trip_exact_to_1mm():
    d, l = _frames(6, 0)
    enc = encode_frames(d, l)
    assert enc["values"].dtype == np.uint16 and enc["labels"].dtype == np.uint8
    ml = np.array([m.shape[0] for m in enc["masks"]])
    dd, ll = decode_frames(enc["bbox"], np.concatenate(enc["masks"]), ml, enc["values"], enc["labels"], H, W)
    assert torch.equal(ll, l)
    fg = d < BACKGROUND
    assert torch.equal(dd >= BACKGROUND, ~fg)
    assert (dd[~fg] == BACKGROUND).all()
    err = (dd[fg] - d[fg]).abs().max().item()
    assert err <= 0.0005 + 1e-6, err  # rounding to the nearest millimetre
    assert enc["bbox"][2].tolist() == [0, 0, 0, 0]


def test_round_trip_through_files(tmp_path):
    path = tmp_path / "ds"
    d, l, q, bones, joints, clip, frame = _write(path)
    ds = DepthDataset(path, split="all")
    assert len(ds) == 24
    assert ds.camera.width == W and ds.camera.height == H and ds.camera.fx == 30.0
    b = ds.batch(np.arange(24))
    assert b["depth"].shape == (24, H, W) and b["depth"].dtype == torch.float32
    assert torch.equal(b["labels"], l)
    fg = d < BACKGROUND
    assert (b["depth"][~fg] == BACKGROUND).all()
    assert (b["depth"][fg] - d[fg]).abs().max() <= 0.0005 + 1e-6
    assert torch.equal(b["q"], q) and torch.equal(b["bones"], bones) and torch.equal(b["joints"], joints)
    assert torch.equal(b["clip"], clip.long()) and torch.equal(b["frame"], frame.long())
    # Single items agree with the batch, in any order.
    for i in (5, 0, 23):
        s = ds[i]
        assert set(s) >= {"depth", "labels", "q", "bones", "joints", "clip"}
        assert s["depth"].shape == (H, W) and s["q"].shape == (38,) and s["joints"].shape == (24, 3)
        assert torch.equal(s["depth"], b["depth"][i]) and s["clip"] == "abcdef"[int(clip[i])]
    perm = ds.batch([7, 3, 7])
    assert torch.equal(perm["depth"][0], b["depth"][7]) and torch.equal(perm["depth"][1], b["depth"][3])
    assert torch.equal(ds.q, q) and ds.bones.shape == (24, 24)
    with pytest.raises(IndexError):
        ds[24]
    m = json.loads((path / "manifest.json").read_text())
    assert m["n_frames"] == 24 and m["bytes_per_frame"] > 0 and m["created"] == "x"
    assert (path / "config.yaml").read_text().startswith("data:")
    assert not any(p.name.startswith("ds.partial") for p in tmp_path.iterdir())


def test_pickles_without_copying_the_data(tmp_path):
    import pickle

    _write(tmp_path / "ds")
    ds = DepthDataset(tmp_path / "ds", split="train")
    blob = pickle.dumps(ds)
    assert len(blob) < 1000  # the folder is reopened, not the memmaps copied
    ds2 = pickle.loads(blob)
    assert len(ds2) == len(ds) and torch.equal(ds2.batch([0])["depth"], ds.batch([0])["depth"])


def test_clip_split_keeps_clips_whole(tmp_path):
    path = tmp_path / "ds"
    _write(path, n_batches=4, B=10, clips=tuple("abcdefghij"), fractions=(0.6, 0.2, 0.2))
    seen = {}
    total = 0
    for split in ("train", "val", "test"):
        ds = DepthDataset(path, split=split)
        assert len(ds) > 0, split
        total += len(ds)
        for c in set(ds.clips.tolist()):
            assert c not in seen, f"clip {c} in {seen.get(c)} and {split}"
            seen[c] = split
    assert total == 40 and len(seen) == 10
    m = json.loads((path / "manifest.json").read_text())
    listed = sum((m["splits"]["clip_ids"][s] for s in ("train", "val", "test")), [])
    assert sorted(listed) == list("abcdefghij")


def test_random_frame_protocol(tmp_path):
    path = tmp_path / "ds"
    _write(path, n_batches=4, B=10, clips=("a", "b"), fractions=(0.6, 0.2, 0.2))
    idx = {s: DepthDataset(path, split=s, protocol="random_frame").indices for s in ("train", "val", "test")}
    allidx = np.sort(np.concatenate(list(idx.values())))
    assert np.array_equal(allidx, np.arange(40))
    assert [len(idx[s]) for s in ("train", "val", "test")] == [24, 8, 8]
    # Frames of one clip land on both sides: what this protocol measures is memory.
    tr = set(DepthDataset(path, split="train", protocol="random_frame").clips.tolist())
    te = set(DepthDataset(path, split="test", protocol="random_frame").clips.tolist())
    assert tr & te
    with pytest.raises(ValueError, match="protocol"):
        DepthDataset(path, protocol="frames")
    with pytest.raises(ValueError, match="split"):
        DepthDataset(path, split="validation")


def test_split_functions():
    codes = clip_split([100, 1, 1, 1, 50, 50, 30, 20], (0.8, 0.1, 0.1), seed=0)
    assert set(codes.tolist()) == {0, 1, 2}
    assert np.array_equal(codes, clip_split([100, 1, 1, 1, 50, 50, 30, 20], (0.8, 0.1, 0.1), seed=0))
    r = random_frame_split(1000, (0.8, 0.1, 0.1), seed=1)
    assert np.bincount(r).tolist() == [800, 100, 100]
    with pytest.raises(ValueError):
        clip_split([1, 2], (0.5, -0.1, 0.6), seed=0)


def test_interrupted_write_leaves_nothing_readable(tmp_path):
    path = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="boom"):
        with DatasetWriter(path, CAM) as w:
            d, l = _frames(4, 0)
            w.add(d, l, torch.zeros(4, 38), torch.zeros(4, 24), torch.zeros(4, 24, 3),
                  torch.zeros(4, dtype=torch.int32), torch.arange(4, dtype=torch.int32),
                  torch.zeros(4, dtype=torch.int32))
            partial = w.tmp
            assert partial.is_dir()
            with pytest.raises(DatasetError):  # a build in progress is not a dataset
                DepthDataset(partial)
            raise RuntimeError("boom")
    assert not path.exists() and not partial.exists()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError):
        DepthDataset(path)


def test_partial_folder_with_manifest_is_rejected(tmp_path):
    # Killed between writing the manifest and the rename: the folder still has the partial name.
    _write(tmp_path / "ds")
    os.replace(tmp_path / "ds", tmp_path / "ds.partial-123")
    with pytest.raises(DatasetError, match="partial"):
        DepthDataset(tmp_path / "ds.partial-123")


def test_bad_paths_and_corruption(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        DepthDataset(tmp_path / "nope")
    f = tmp_path / "file.bin"
    f.write_bytes(b"x")
    with pytest.raises(DatasetError, match="not a folder"):
        DepthDataset(f)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="manifest"):
        DepthDataset(tmp_path / "empty")
    path = tmp_path / "ds"
    _write(path)
    with open(path / "depth.u16", "r+b") as fh:
        fh.truncate(10)
    with pytest.raises(DatasetError, match="truncated"):
        DepthDataset(path)
    m = json.loads((path / "manifest.json").read_text())
    m["version"] = 99
    (path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="version"):
        DepthDataset(path)


def test_writer_replaces_datasets_only(tmp_path):
    path = tmp_path / "ds"
    _write(path, n_batches=1)
    _write(path, n_batches=2)  # an older dataset is replaced
    assert len(DepthDataset(path, split="all")) == 16
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError):
        DatasetWriter(other, CAM)
    assert (other / "notes.txt").read_text() == "keep me"
    with DatasetWriter(tmp_path / "ds2", CAM) as w:
        with pytest.raises(ValueError, match="shape"):
            d, l = _frames(2, 0)
            w.add(d, l, torch.zeros(2, 37), torch.zeros(2, 24), torch.zeros(2, 24, 3),
                  torch.zeros(2, dtype=torch.int32), torch.zeros(2, dtype=torch.int32),
                  torch.zeros(2, dtype=torch.int32))
        with pytest.raises(ValueError, match="frames must be"):
            w.add(torch.zeros(1, 5, 5), torch.zeros(1, 5, 5, dtype=torch.uint8), torch.zeros(1, 38),
                  torch.zeros(1, 24), torch.zeros(1, 24, 3), torch.zeros(1, dtype=torch.int32),
                  torch.zeros(1, dtype=torch.int32), torch.zeros(1, dtype=torch.int32))


def test_foreground_crops_hold_the_frames(tmp_path):
    path = tmp_path / "ds"
    _write(path)
    ds = DepthDataset(path, split="train")
    ref = ds.batch(np.arange(len(ds)))["depth"]
    rows = [3, 0, 2]
    flat, offsets, boxes = ds.foreground_crops(rows, chunk=2)
    assert flat.dtype == np.uint16 and offsets.dtype == np.int64 and boxes.shape == (3, 4)
    for k, r in enumerate(rows):
        x0, y0, w, h = (int(v) for v in boxes[k])
        crop = flat[offsets[k]: offsets[k] + w * h].reshape(h, w).astype(np.float32) / 1000.0
        img = np.full((H, W), BACKGROUND, dtype=np.float32)
        img[y0: y0 + h, x0: x0 + w] = np.where(crop > 0, crop, np.float32(BACKGROUND))
        assert torch.equal(torch.from_numpy(img), ref[r])
    whole = ds.foreground_crops()
    assert whole[0].shape[0] >= flat.shape[0] and whole[1].shape == (len(ds),)


def _write_with_calibration(path, B=8, n_batches=2):
    """Frames and one T-pose calibration frame per frame (every frame its own body)."""
    tposes = []
    with DatasetWriter(path, CAM, n_dof=38, n_joints=24, n_bones=24) as w:
        for i in range(n_batches):
            d, l = _frames(B, i)
            w.add(d, l, torch.randn(B, 38), torch.rand(B, 24), torch.randn(B, 24, 3),
                  torch.tensor([(i * B + k) % 4 for k in range(B)], dtype=torch.int32),
                  torch.arange(B, dtype=torch.int32) + i * B, torch.zeros(B, dtype=torch.int32))
            td, tl = _frames(B, 100 + i)
            tq = torch.randn(B, 38)
            w.add_calibration(encode_frames(td, tl), tq)
            tposes.append((td, tl, tq))
        w.finish(["a", "b", "c", "d"], (0.5, 0.25, 0.25), seed=4)
    return [torch.cat([t[k] for t in tposes]) for k in range(3)]


def test_calibration_frames_round_trip_with_checksums(tmp_path):
    path = tmp_path / "ds"
    td, tl, tq = _write_with_calibration(path)
    ds = DepthDataset(path, split="all", verify="full")
    assert ds.has_calibration and ds.manifest["calibration"] == {"frames": 16, "bodies": 16, "pose": "t_pose"}
    assert torch.equal(ds.bodies, torch.arange(16))
    b = ds.calibration_batch(ds.bodies[[3, 0, 11]])
    want = torch.where(td[[3, 0, 11]] < 65.5, torch.round(td[[3, 0, 11]] * 1000) / 1000, td[[3, 0, 11]])
    assert torch.allclose(b["depth"], want, atol=1e-6) and torch.equal(b["labels"], tl[[3, 0, 11]])
    assert torch.equal(b["q"], tq[[3, 0, 11]])
    # a split sees the bodies of its own frames
    test = DepthDataset(path, split="test")
    assert torch.equal(test.bodies, torch.as_tensor(test.indices))
    # the calibration files are in the manifest's checksums: damage is found
    assert {"tpose_depth.u16", "tpose_bbox.npy", "tpose_q.npy", "body.npy"} <= set(ds.manifest["files"])
    with open(path / "tpose_depth.u16", "r+b") as fh:
        fh.seek(0)
        first = fh.read(2)
        fh.seek(0)
        fh.write(bytes([first[0] ^ 0xFF, first[1]]))
    with pytest.raises(DatasetError, match="tpose_depth.u16"):
        DepthDataset(path, verify="full")
    with pytest.raises(IndexError, match="out of range"):
        ds.calibration_batch([16])


def test_a_dataset_without_calibration_frames_loads_and_says_so(tmp_path):
    path = tmp_path / "old"
    _write(path)
    ds = DepthDataset(path, split="all")
    assert not ds.has_calibration and "calibration" not in ds.manifest
    assert not any(f.name.startswith("tpose_") for f in path.iterdir())
    with pytest.raises(DatasetError, match="no T-pose calibration frames"):
        ds.calibration_batch([0])
    with pytest.raises(DatasetError, match="no T-pose calibration frames"):
        ds.bodies


def test_every_frame_needs_its_calibration_frame(tmp_path):
    with pytest.raises(ValueError, match="calibration indices for 4"):
        with DatasetWriter(tmp_path / "ds", CAM) as w:
            d, l = _frames(8, 0)
            w.add(d, l, torch.randn(8, 38), torch.rand(8, 24), torch.randn(8, 24, 3),
                  torch.zeros(8, dtype=torch.int32), torch.arange(8, dtype=torch.int32),
                  torch.zeros(8, dtype=torch.int32))
            w.add_calibration(encode_frames(*_frames(4, 1)), torch.randn(4, 38))
            w.finish(["a"], (1.0, 0.0, 0.0), seed=0)
    assert not (tmp_path / "ds").exists()


def test_pages_read_are_handed_back_and_read_again_the_same(tmp_path):
    from cascade_torch.data.dataset import drop_pages

    path = tmp_path / "ds"
    _write(path)
    ds = DepthDataset(path, "all")
    first = ds.batch(np.arange(len(ds)))
    crops = ds.foreground_crops(chunk=3)
    assert ds._depth._mmap is not None  # a file mapping: what drop_pages releases
    drop_pages(ds._depth, np.array([0]), np.array([ds._depth.shape[0]]))
    again = ds.batch(np.arange(len(ds)))
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert all(np.array_equal(a, b) for a, b in zip(crops, ds.foreground_crops(chunk=5)))
    plain = np.arange(10)
    drop_pages(plain, np.array([0]), np.array([10]))  # not a mapping: left alone
    drop_pages(ds._mask, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    assert plain.tolist() == list(range(10))
