"""depth_io: reading depth files, unit and shape checks, foreground extraction."""

import cv2
import numpy as np
import pytest

from cascade_torch import BACKGROUND
from cascade_torch.camera.depth_io import (DepthFileError, check_shape, extract_foreground, fit_to_camera, list_inputs,
                                    read_depth)

H, W = 424, 512


def person_mm(z_mm: int = 2500) -> np.ndarray:
    """A crude body (torso + head + legs) as uint16 millimetres, 0 elsewhere."""
    a = np.zeros((H, W), np.uint16)
    a[120:260, 230:282] = z_mm  # torso
    a[90:120, 244:268] = z_mm + 30  # head
    a[260:380, 232:254] = z_mm + 10  # legs
    a[260:380, 258:280] = z_mm + 10
    return a


def test_png_millimetres_to_metres(tmp_path):
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), person_mm())
    f = read_depth(p, expected_shape=(H, W))
    assert f.depth.shape == (1, H, W) and f.depth.dtype == np.float32
    assert f.depth[0, 200, 250] == pytest.approx(2.5)
    assert f.depth[0, 0, 0] == BACKGROUND  # 0 = no reading
    assert f.notes == []


def test_truncated_png_names_the_file(tmp_path):
    p = tmp_path / "cut.png"
    cv2.imwrite(str(p), person_mm())
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DepthFileError, match="cut.png.*truncated"):
        read_depth(p)


def test_eight_bit_and_colour_png_rejected(tmp_path):
    p8 = tmp_path / "eight.png"
    cv2.imwrite(str(p8), (person_mm() // 20).astype(np.uint8))
    with pytest.raises(DepthFileError, match="eight.png.*16-bit"):
        read_depth(p8)
    pc = tmp_path / "colour.png"
    cv2.imwrite(str(pc), np.zeros((H, W, 3), np.uint16))
    with pytest.raises(DepthFileError, match="channels"):
        read_depth(pc)


def test_integer_metres_where_millimetres_expected(tmp_path):
    p = tmp_path / "metres.png"
    a = (person_mm() > 0).astype(np.uint16) * 3  # "3" = 3 m stored as integers
    cv2.imwrite(str(p), a)
    with pytest.raises(DepthFileError, match="looks like metres"):
        read_depth(p)


def test_float_units(tmp_path):
    m = np.where(person_mm() > 0, person_mm() / 1000.0, 0.0).astype(np.float32)
    pm = tmp_path / "m.npy"
    np.save(pm, m)
    f = read_depth(pm)
    assert f.depth[0, 200, 250] == pytest.approx(2.5) and f.notes == []
    # BACKGROUND-marked float frames (the package's own convention) read the same
    np.save(pm, np.where(m > 0, m, BACKGROUND).astype(np.float32))
    assert np.array_equal(read_depth(pm).depth, f.depth)
    pmm = tmp_path / "mm.npy"
    np.save(pmm, (m * 1000.0).astype(np.float32))
    g = read_depth(pmm)
    assert g.depth[0, 200, 250] == pytest.approx(2.5) and "rescaled" in g.notes[0]
    with pytest.raises(DepthFileError, match="looks like metres"):
        read_depth(pm, units="mm")
    with pytest.raises(DepthFileError, match="looks like millimetres"):
        read_depth(pmm, units="m")
    amb = tmp_path / "amb.npy"
    np.save(amb, np.where(m > 0, 40.0, 0.0).astype(np.float32))
    with pytest.raises(DepthFileError, match="cannot tell"):
        read_depth(amb)


def test_bad_dtype_and_npz(tmp_path):
    pb = tmp_path / "b.npy"
    np.save(pb, person_mm() > 0)
    with pytest.raises(DepthFileError, match="dtype bool"):
        read_depth(pb)
    pz = tmp_path / "seq.npz"
    np.savez(pz, depth=np.stack([person_mm(), person_mm(3000)]), other=np.zeros(3))
    f = read_depth(pz)
    assert f.depth.shape == (2, H, W) and f.depth[1, 200, 250] == pytest.approx(3.0)
    pz2 = tmp_path / "two.npz"
    np.savez(pz2, a=person_mm(), b=person_mm())
    with pytest.raises(DepthFileError, match="named 'depth'"):
        read_depth(pz2)


def test_shape_checks(tmp_path):
    check_shape((H, W), (H, W))
    with pytest.raises(DepthFileError, match="transposed"):
        check_shape((W, H), (H, W))
    p = tmp_path / "small.png"
    cv2.imwrite(str(p), person_mm()[::2, ::2].copy())
    with pytest.raises(DepthFileError, match="small.png.*256x212"):
        read_depth(p, expected_shape=(H, W))


def test_list_inputs(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), person_mm())
    (tmp_path / "notes.txt").write_text("0.png\n2.png\n")
    assert [p.name for p in list_inputs(tmp_path)] == ["0.png", "1.png", "2.png"]
    assert [p.name for p in list_inputs(tmp_path / "notes.txt")] == ["0.png", "2.png"]
    with pytest.raises(DepthFileError, match="no such"):
        list_inputs(tmp_path / "missing.png")


def test_foreground_range_and_components():
    d = read_depth_array(person_mm())
    d[:, 400:] = 3.6  # a wall at the right, in range, separated by background
    d[50:60, 20:30] = 1.0  # a small object near the camera
    fg = extract_foreground(d)
    assert fg.person
    assert fg.mask[200, 250] and fg.mask[100, 250] and fg.mask[300, 240]
    assert not fg.mask[:, 400:].any() and not fg.mask[55, 25]
    assert (fg.depth[~fg.mask] == BACKGROUND).all()


def test_foreground_cuts_wall_touching_person():
    d = read_depth_array(person_mm(2000))
    wall = d >= BACKGROUND
    d[wall] = 3.5  # the whole scene behind the person is a wall
    fg = extract_foreground(d)
    assert fg.person and fg.mask[200, 250]
    assert not fg.mask[10, 10] and fg.n_pixels < 20000


def test_background_subtraction_and_no_person():
    scene = np.full((H, W), 3.5, np.float32)
    d = read_depth_array(person_mm(2000))
    d[d >= BACKGROUND] = 3.5
    fg = extract_foreground(d, background=scene)
    assert fg.person and fg.mask[200, 250] and not fg.mask[10, 10]
    empty = extract_foreground(scene.copy(), background=scene)
    assert not empty.person and not empty.mask.any()
    blank = extract_foreground(np.full((H, W), BACKGROUND, np.float32))
    assert not blank.person


def read_depth_array(mm: np.ndarray) -> np.ndarray:
    return np.where(mm > 0, mm / 1000.0, BACKGROUND).astype(np.float32)


def test_fit_to_camera_integer_multiple():
    d = read_depth_array(person_mm())[None]
    half, note = fit_to_camera(d, (H // 2, W // 2), "x.png")
    assert half.shape == (1, H // 2, W // 2) and "2x2 block minimum" in note
    assert half[0, 100, 125] == pytest.approx(2.5)
    same, none = fit_to_camera(d, (H, W))
    assert none is None and same is d
    with pytest.raises(DepthFileError, match="x.png"):
        fit_to_camera(d, (100, 100), "x.png")


def test_foreground_in_a_room_without_a_background_frame():
    # rendered rooms (floor, walls, boxes): the floor plane is removed by RANSAC, the person
    # is the component that looks like one; person pixels recall and precision against labels
    import torch

    from cascade_torch.camera.depth_io import floor_mask
    from cascade_torch.camera.pinhole import Camera
    from cascade_torch.data.build import floor_heights, place
    from cascade_torch.render.raster import render
    from cascade_torch.render.scene import add_room, room_depth
    from cascade_torch.skeleton.body import BodyModel
    from cascade_torch.skeleton.definition import Skeleton

    cam = Camera(256, 212, 182.75, 182.75, 127.5, 105.5)
    sk = Skeleton.default()
    g = torch.Generator().manual_seed(2)
    n = 12
    q = sk.a_pose().expand(n, -1).clone().double()
    q[:, 6:] += 0.2 * torch.randn(n, 32, generator=g, dtype=torch.float64)
    bones = sk.default_bones().expand(n, -1).clone()
    h = torch.zeros(n, dtype=torch.float64)
    body = BodyModel(sk)
    qp = place(q, h, bones, body, cam, g).float()
    person, labels = render(qp, bones, cam)
    depth, labels = add_room(person, labels, room_depth(cam, qp[:, 0:3], floor_heights(qp, h, bones, body), g))
    tp = fp = fn = 0
    for i in range(n):
        d, lab = depth[i].numpy(), labels[i].numpy() > 0
        fg = extract_foreground(d, cam.near, cam.far, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, floor=True)
        tp += int((fg.mask & lab).sum())
        fp += int((fg.mask & ~lab).sum())
        fn += int((~fg.mask & lab).sum())
        # the person alone has no floor
        p = person[i].numpy()
        assert not floor_mask(p, p < 50, cam.fx, cam.fy, cam.cx, cam.cy).any()
    assert tp / (tp + fn) > 0.95 and tp / (tp + fp) > 0.95


def test_hands_reaching_towards_the_camera_stay_in_the_mask():
    # issue 19: the foreground cut lost hands held towards the camera; with Kinect v2 noise
    # their jittered and dropped pixels must come back (80.1 % of hand pixels in the mask
    # before the surface growth, 95.2 % after, tools/eval_foreground_hands.py frames=60)
    import importlib.util
    from pathlib import Path

    from cascade_torch.camera.pinhole import Camera

    path = Path(__file__).resolve().parents[2] / "tools" / "eval_foreground_hands.py"
    spec = importlib.util.spec_from_file_location("eval_foreground_hands", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    cam = Camera(256, 212, 182.75, 182.75, 127.5, 105.5)
    frames = tool.reaching_frames(12, 5, cam)
    plain = tool.measure(frames, cam, "plain", 5)
    noisy = tool.measure(frames, cam, "noise", 5)
    assert plain["hand_pixel_recall"] > 0.99 and plain["person_precision"] > 0.99
    assert noisy["hand_pixel_recall"] > 0.9 and noisy["frames_losing_half_a_hand"] <= 1
    assert noisy["person_precision"] > 0.99
