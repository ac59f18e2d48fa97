# Kinect v2 depth camera (DESIGN.md): 512 x 424, fx = fy = 365.5, cx = 255.5, cy = 211.5, 0.5-4.5 m.
_target_: cascade_torch.camera.pinhole.Camera
width: 512
height: 424
fx: 365.5
fy: 365.5
cx: 255.5
cy: 211.5
near: 0.5
far: 4.5
