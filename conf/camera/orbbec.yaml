# Orbbec Astra / Astra Pro depth camera: 640 x 480, 60 x 49.5 degrees, 0.6-8 m (published
# specification). Intrinsics: the commonly used default camera_info of the Orbbec ROS
# driver (ros_astra_camera) for 640 x 480 depth, fx = fy = 570.34, principal point at the
# image centre; each device differs. far 4.5 m as for the other cameras.
_target_: cascade_torch.camera.pinhole.Camera
width: 640
height: 480
fx: 570.34
fy: 570.34
cx: 319.5
cy: 239.5
near: 0.6
far: 4.5
