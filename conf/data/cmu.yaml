# The CMU Graphics Lab mocap in the shared data folder: subject 01 (ASF/AMC) and
# subject 131 (BVH). Any other CMU folder works with data.source.root / data.source.paths.
# Every other key (and its default) is in conf/data_common/default.yaml.
defaults:
  - /data_common/default@_here_
  - _self_

name: cmu
source:
  kind: mocap
  root: null                    # null: $CASCADE_MOCAP_DIR, else <repo>/../shared/data
  paths: [cmu, cmu_bvh]  # files or folders (recursive) under root
  fps: 30                       # every clip is resampled to this rate
# Renders of every kept pose, each with its own body shape and placement.
views_per_pose: 4
