# @package _global_
# A seconds-long end-to-end run for tests and CI: a few procedural clips rendered at
# 1/8 of the Kinect v2 resolution (64 x 53, same field of view), one stage per
# group with ridge regression as the learner. Numbers it prints mean nothing.
#   python -m cascade_torch.train +exp=smoke
defaults:
  - override /data: procedural
  - override /learner: linear
  - override /model/stages: s1_1_1

data:
  max_frames: 90
  min_joint_motion: 0.02
  source:
    n_clips: 6
    frames_per_clip: 40
  split: {train: 0.6, val: 0.2, test: 0.2}

camera:
  width: 64
  height: 53
  fx: 45.6875
  fy: 45.6875
  cx: 31.5
  cy: 26.0

model:
  cascade:
    n_features: 24
    init_points: 256
    state_update: in_sample  # ridge regression has no out-of-bag predictions
  eval_batch_size: 64

n_log_images: 2
