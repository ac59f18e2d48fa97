# Kinect v2 depth camera (DESIGN.md): 512 x 424, fx = fy = 365.5, cx = 255.5, cy = 211.5, 0.5-4.5 m.
# Source: the nominal values of DESIGN.md, close to the factory calibration that libfreenect2
# and the Kinect for Windows SDK 2.0 read from devices (fx ~ fy ~ 365, principal point near the
# centre); published specification 70.6 x 60 degrees, 0.5-4.5 m.
_target_: cascade_torch.camera.pinhole.Camera
width: 512
height: 424
fx: 365.5
fy: 365.5
cx: 255.5
cy: 211.5
near: 0.5
far: 4.5
