# @package _global_
# The cascade issue's judged setting: 25 K frames rendered from all the shared motion
# capture (about 20 K training frames; whole clips held out for val and test), 16 trees
# of depth 12 per stage, stages 5 / 10 / 5 (training poses moved by out-of-bag
# predictions, the model default).
#   python -m cascade_torch.train +exp=mocap20k [model.cascade.objective=euler]
defaults:
  - override /data: shared_mocap
  - override /camera: kinect_v2
  - override /learner: forest
  - override /model/stages: s5_10_5

data:
  max_frames: 25000
  protocol: clip

learner:
  max_depth: 12
