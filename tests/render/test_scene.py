"""render.scene: rooms around the person (floor, walls, boxes), merged by the nearest surface."""

import torch

from cascade_torch import BACKGROUND
from cascade_torch.camera.pinhole import Camera
from cascade_torch.render.scene import add_room, room_depth

CAM = Camera(256, 212, 182.75, 182.75, 127.5, 105.5)


def test_floor_is_the_plane_under_the_camera():
    g = torch.Generator().manual_seed(0)
    root = torch.tensor([[0.0, 0.1, 2.5], [0.3, 0.0, 3.0]])
    floor = torch.tensor([1.0, 0.9], dtype=torch.float64)
    d = room_depth(CAM, root, floor, g)
    assert d.shape == (2, 212, 256) and d.dtype == torch.float32
    # the bottom row's centre pixel sees the floor (boxes stand behind or beside the person)
    v = 211
    want = floor / ((v - CAM.cy) / CAM.fy)
    got = d[:, v, 128].double()
    assert ((got - want).abs() < 1e-4).all() or (got < want).all()
    # the room lies behind the person: nothing nearer than the root at the image centre row
    assert (d[:, 60:100, 100:156] > root[:, 2].view(2, 1, 1) + 0.5).all()
    # beyond far reads as no measurement
    assert bool(((d <= CAM.far) | (d == BACKGROUND)).all())


def test_add_room_takes_the_nearest_surface():
    depth = torch.full((1, 4, 4), BACKGROUND)
    depth[0, 1:3, 1:3] = 2.0
    labels = (depth < 50).to(torch.uint8) * 3
    room = torch.full((1, 4, 4), 3.0)
    room[0, 2, 2] = 1.5  # in front of the person
    d, lab = add_room(depth, labels, room)
    assert d[0, 0, 0] == 3.0 and d[0, 1, 1] == 2.0 and d[0, 2, 2] == 1.5
    assert lab[0, 1, 1] == 3 and lab[0, 2, 2] == 0 and lab[0, 0, 0] == 0
