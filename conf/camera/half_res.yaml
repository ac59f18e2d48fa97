# The Kinect v2 intrinsics at half resolution (256 x 212): 4x fewer pixels to render,
# for quick experiments and smoke tests. Depth features probe in metres, so the
# cascade itself does not change.
_target_: cascade_torch.camera.pinhole.Camera
width: 256
height: 212
fx: 182.75
fy: 182.75
cx: 127.5
cy: 105.5
near: 0.5
far: 4.5
