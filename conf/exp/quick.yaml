# @package _global_
# The README's main job: embedded procedural motion (no files needed), a small
# dataset at half the Kinect v2 resolution, a short cascade of small forests.
# Builds its data, trains and evaluates in under 3 minutes on 2 CPU cores.
#   python -m cascade_torch.train +exp=quick
defaults:
  - override /data: procedural
  - override /camera: half_res
  - override /learner: forest_small
  - override /model/stages: s5_10_5

data:
  max_frames: 3000
  source:
    n_clips: 48
    frames_per_clip: 150

model:
  cascade:
    n_features: 300
    # 8 trees of depth 5: out-of-bag means of ~3 trees are too noisy (10.3 vs 7.9 cm, seed 3)
    state_update: in_sample

trainer:
  callbacks:
    pose_images:
      every_n_stages: 5
