# Azure Kinect DK depth camera, WFOV 2x2 binned mode: 512 x 512, 120 x 120 degrees, 0.25-2.88 m
# (published hardware specification). The lens is a fisheye; this pinhole model is the
# binned version of the typical NFOV factory calibration (the same sensor and lens: the
# 1024 x 1024 unbinned focal length ~ 504 halves to 252), exact near the image centre only.
_target_: cascade_torch.camera.pinhole.Camera
width: 512
height: 512
fx: 252.0
fy: 252.0
cx: 255.5
cy: 255.5
near: 0.25
far: 2.88
