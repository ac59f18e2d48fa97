# Kinect v1 (Xbox 360 Kinect, PrimeSense PS1080) depth camera: 640 x 480. Intrinsics: the
# widely used depth-camera calibration of Nicolas Burrus ("Kinect calibration",
# nicolas.burrus.name: fx_d 594.21, fy_d 591.04, cx_d 339.31, cy_d 242.74); each device
# differs by a few pixels. Range: 0.8-4.0 m in the default mode (Microsoft's Kinect for
# Windows SDK); far is kept at 4.5 m, where the sensor still reads (noisily), so that the
# same placements as the Kinect v2 datasets render.
_target_: cascade_torch.camera.pinhole.Camera
width: 640
height: 480
fx: 594.21
fy: 591.04
cx: 339.31
cy: 242.74
near: 0.5
far: 4.5
