# @package _global_
# The cascade issue's setting within its 20-minute training budget: all shared motion
# capture rendered twice (each view its own body and placement: about 42 K training
# frames, whole clips held out for val and test), 16 extremely randomised trees
# (scikit-learn's ExtraTreesRegressor, about 5x faster to fit than a random forest
# here) of depth 12 per stage on bootstraps of 80 % of the frames, stages 5 / 10 / 5,
# 1,600 features sampled per stage, Euler residual with two whole-body stages (37 stages),
# then all stages' leaves back-fitted on the final joint loss. About 19 minutes of stages
# and 9 of back-fitting on 2 cores shared with one other job, after a first run has built
# the two-view dataset (7 minutes).
#   python -m cascade_torch.train +exp=mocap2v [model.cascade.objective=joint_position]
defaults:
  - override /data: shared_mocap
  - override /camera: kinect_v2
  - override /learner: forest
  - override /model/stages: s5_10_5

data:
  views_per_pose: 2
  protocol: clip

learner:
  kind: extra
  # bootstrap samples: the out-of-bag state updates need them
  bootstrap: true
  max_samples: 0.8
  max_depth: 12
  max_features: 0.15

model:
  cascade:
    n_features: 1600
    # Measured on a 1-view, 2/3/2-stage version of this experiment (held-out clips):
    # gauss_newton 9.36 cm, + 2 whole-body stages 8.56 cm, euler + 2 whole-body stages
    # 7.49 cm (joint_position 6.80 cm; with the angle objectives' hierarchy, 8.42 cm).
    objective: euler
    body_stages: 2

# Measured at full size (held-out clips, estimated bones): 5.63 cm without back-fitting,
# 4.79 cm with it (joint_position: 4.90 cm without, 4.49 cm with). Off in the package's
# defaults.
trainer:
  callbacks:
    backfit:
      enabled: true
