# Entry config of `python -m cascade_torch.evaluate checkpoint=PATH [data overrides]`.
#
# Data, camera, body and seed default to those of the run that wrote the checkpoint
# (<run>/.hydra/config.yaml, found next to or above the checkpoint, or the config
# stored in a trainer checkpoint), so a trained model is evaluated on its own
# dataset's test split; `data.KEY=VALUE` overrides change that run config, and
# `data=NAME` (or `camera=NAME`, `body=NAME`) replaces it by a group option.
# Without a run config, the groups below are used.
#   python -m cascade_torch.evaluate checkpoint=outputs/train/runs/X/model.safetensors
#   python -m cascade_torch.evaluate checkpoint=... data=shared_mocap data.max_frames=5000 save_images=true
defaults:
  - _self_
  - data: procedural
  - camera: kinect_v2
  - body: default
  - hydra: default

task_name: evaluate
# A model file (model.safetensors) or a trainer checkpoint (checkpoints/last.ckpt).
checkpoint: ???
seed: 0
# Which split to evaluate: test (default), val, train, or all (every frame of the dataset).
split: test
# clip or random_frame; null: the run's data.protocol (clip if none).
protocol: null
# Frames per forward pass; null: the run's model.eval_batch_size (256 without a run config),
# so that the run's own test figures come out again to the bit.
batch_size: null
# torch threads, as train's `threads` (null: torch's default, one per core). One is much
# faster on a busy shared machine (OpenMP threads spin-wait for each other).
threads: 1
# Also write overlay pictures (depth with predicted and true skeletons) of n_images frames.
save_images: false
n_images: 16
# Where the per-joint table, evaluation.json and pictures go; null: the Hydra run dir.
out_dir: null
# Thresholds D (cm) of the accuracy curve.
accuracy_thresholds_cm: {start: 0.0, stop: 15.0, step: 0.25}

data:
  path: null
  protocol: clip

paths:
  root_dir: ${hydra:runtime.cwd}
  output_dir: ${hydra:runtime.output_dir}
  dataset_cache: ${paths.root_dir}/outputs/datasets
