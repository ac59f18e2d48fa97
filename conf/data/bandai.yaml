# Bandai-Namco-Research-Motiondataset-1 in the shared data folder (BVH, 30 fps, 174 clips:
# walk, run, dash, bow, wave, punch, kick, dance... in many styles). CC BY-NC 4.0:
# credit "Bandai Namco Research Inc.", non-commercial use only.
# Every other key (and its default) is in conf/data_common/default.yaml.
defaults:
  - /data_common/default@_here_
  - _self_

name: bandai
source:
  kind: mocap
  root: null                    # null: $CASCADE_MOCAP_DIR, else <repo>/../shared/data
  paths: [bandai1]  # files or folders (recursive) under root
  fps: 30                       # every clip is resampled to this rate
