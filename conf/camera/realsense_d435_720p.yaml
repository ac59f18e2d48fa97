# Intel RealSense D435 / D435i depth stream at 1280 x 720 (the sensor's full resolution).
# Published depth field of view 87 x 58 degrees (D400 series datasheet); intrinsics:
# commonly reported factory values (rs-enumerate-devices -c) for this mode, fx ~ fy ~ 640
# (1.51 x the 848 x 480 values), principal point near the image centre; each device differs.
_target_: cascade_torch.camera.pinhole.Camera
width: 1280
height: 720
fx: 640.0
fy: 640.0
cx: 639.5
cy: 359.5
near: 0.3
far: 4.5
