# All real motion capture in the shared data folder ($CASCADE_MOCAP_DIR or ../shared/data):
# CMU subject 01 (ASF/AMC, 120 fps), CMU subject 131 (BVH, 120 fps), Bandai-Namco
# Research Motiondataset 1 (BVH, 30 fps; CC BY-NC 4.0, credit Bandai Namco Research Inc.).
# About 42 K frames at 30 fps, 26.5 K poses after near-duplicate removal (5 cm), one view
# each: a full build takes a few minutes on 2 cores. Training sets of 200 K frames raise
# data.views_per_pose (each view has its own body shape and placement).
# Every other key (and its default) is in conf/data_common/default.yaml.
defaults:
  - /data_common/default@_here_
  - _self_

name: shared_mocap
source:
  kind: mocap
  root: null                    # null: $CASCADE_MOCAP_DIR, else <repo>/../shared/data
  paths: [cmu, cmu_bvh, bandai1]  # files or folders (recursive) under root
  fps: 30                       # every clip is resampled to this rate
