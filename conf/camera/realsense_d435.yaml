# Intel RealSense D435 / D435i depth stream at 848 x 480 (Intel's recommended depth
# resolution). Published depth field of view 87 x 58 degrees (D400 series datasheet);
# intrinsics: commonly reported factory values (rs-enumerate-devices -c) for this mode,
# fx ~ fy ~ 426, principal point near the image centre; each device differs.
# Ideal range 0.3-3 m (datasheet); far 4.5 m as for the other cameras.
_target_: cascade_torch.camera.pinhole.Camera
width: 848
height: 480
fx: 426.0
fy: 426.0
cx: 423.5
cy: 239.5
near: 0.3
far: 4.5
