# @package _global_
# The paper's setting (§5.1): 200 K frames rendered from the real motion capture in
# ../shared/data (or $CASCADE_MOCAP_DIR), 16 trees of depth 15 per stage, stages
# 5 (root) / 10 (torso) / 5 (per limb), maximum probe offset 100 mm.
#   python -m cascade_torch.train +exp=depth15
#   python -m cascade_torch.train +exp=depth15 data.max_frames=2000      # smoke test
defaults:
  - override /data: shared_mocap
  - override /camera: kinect_v2
  # 16 trees of depth 15 (the forest defaults).
  - override /learner: forest
  - override /model/stages: s5_10_5

# Extremely randomised trees (one random threshold per tried feature instead of the best of
# a sort) on bootstrap samples (the out-of-bag state updates need them), trying 60 % of the
# 400 features per split: measured on a 4,000-frame build of this experiment (2,990
# training frames, 35 stages, tools/profile_stages.py) 52 s of CPU instead of 179 s for
# random forests with max_features 0.3 (tree fitting 29 s instead of 156 s), validation
# error 9.91 cm against 9.73 cm. Extra trees with 0.3: 44 s, 10.14 cm; with 1.0: 73 s,
# 10.57 cm; with 0.3 of 800 features: 63 s, 9.84 cm. At data.max_frames=20000 this setting
# tests at 13.95 cm on held-out clips (random forests: 14.25 cm) after about 450 s of CPU
# (README, "Scaling out").
learner:
  kind: extra
  bootstrap: true
  max_features: 0.6

data:
  max_frames: 200000
  # About 20 K distinct poses survive the 5 cm near-duplicate filter; ten views each
  # (own body shape and placement) give the paper's 200 K frames.
  views_per_pose: 10

model:
  cascade:
    # the package's damped Gauss-Newton target (named pose_gradient, with the package's
    # precondition=gauss_newton, when this experiment's figures were measured); the paper's
    # Eq. 3 gradient is objective=pose_gradient precondition=none target_weight=none
    objective: gauss_newton
    n_features: 400
    probe_radius: 0.1
