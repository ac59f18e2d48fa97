# Synthetic motion that needs no files (cascade_torch.data.procedural): walking, running,
# reaching, waving, boxing, kicking, squatting, bending, turning, jumping, arm poses.
# Every other key (and its default) is in conf/data_common/default.yaml.
defaults:
  - /data_common/default@_here_
  - _self_

name: procedural
source:
  kind: procedural
  n_clips: 160
  frames_per_clip: 300          # 10 s at 30 fps
  seed: null                    # null: the build seed
