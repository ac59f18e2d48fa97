# Azure Kinect DK depth camera, NFOV unbinned mode: 640 x 576, 75 x 65 degrees (published
# hardware specification), 0.5-3.86 m. Intrinsics: typical factory calibration as read from
# the Azure Kinect SDK (k4a_calibration_t, depth camera, NFOV unbinned) and reported in the
# SDK's GitHub issues: fx ~ fy ~ 504, principal point near (320, 330); every device carries
# its own, a few pixels apart (use camera.fx=... with the values of yours). far is 4.5 m so
# that the placements of the Kinect v2 datasets render.
_target_: cascade_torch.camera.pinhole.Camera
width: 640
height: 576
fx: 504.0
fy: 504.0
cx: 320.0
cy: 330.0
near: 0.5
far: 4.5
