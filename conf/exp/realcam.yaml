# @package _global_
# A model meant for real depth cameras: +exp=mocap2v's data and forests, trained on frames
# with Kinect v2 sensor noise (cascade_torch.render.noise.KinectNoise, its default effects:
# axial and lateral noise, flying pixels, dropouts, millimetre steps) and with half of the
# frames cut by an image border (data.truncate, cascade_torch.render.truncate: the lower
# body out of view or a band at one border), as a person at a desk or close to the camera
# shows. Its held-out figures are on noisy, partly truncated frames, so they are not
# comparable with +exp=mocap2v's; what the two settings cost and buy is measured in the
# README ("Other depth cameras") on quick-sized runs. +exp=quick and +exp=mocap2v keep exact
# depth and whole views (other measurements are made against them).
#   python -m cascade_torch.train +exp=realcam
defaults:
  - mocap2v
  - _self_

data:
  noise:
    _target_: cascade_torch.render.noise.KinectNoise
  truncate: 0.5
