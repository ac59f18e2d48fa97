# The stage-wise trainer (cascade_torch.training.trainer.Trainer) and its callbacks.
# Events, checkpoints and the final model all go into the Hydra run dir.
_target_: cascade_torch.training.trainer.Trainer
default_root_dir: ${paths.output_dir}
# Stop after this many stages in total (null: all); the run can be resumed later.
max_stages: null
enable_progress_bar: true
enable_checkpointing: true
# Where the dataset is rendered and the forests' trees are fitted: local (this process,
# scikit-learn's joblib threads) or dask (cascade_torch.cluster.backend; needs
# `pip install -e '.[cluster]'`). Same bytes either way.
backend: local
# A running Dask scheduler (tcp://HOST:8786); null: a LocalCluster of n_workers
# single-threaded worker processes, started and closed by the run.
scheduler: null
n_workers: 2

callbacks:
  model_checkpoint:
    _target_: cascade_torch.training.callbacks.ModelCheckpoint
    dirpath: ${paths.output_dir}/checkpoints
    filename: last.ckpt
    # The final model as the cascade's save() writes it; sorts after checkpoints/.
    final_name: model.safetensors
    every_n_stages: 1
  progress_bar:
    _target_: cascade_torch.training.callbacks.ProgressBar
    leave: true
    mininterval: 1.0
  pose_images:
    _target_: cascade_torch.training.callbacks.PoseImageLogger
    n_images: ${n_log_images}
    every_n_stages: 5
  # Stop a stage group early when its validation error stops improving.
  early_stopping:
    enabled: false
    _target_: cascade_torch.training.callbacks.EarlyStopping
    monitor: val_group_error_cm
    patience: 2
    min_delta: 0.0
  # Back-fitting (off by default): after the last stage, fine-tune every stage's leaf values
  # jointly on the final joint loss of the training frames, each frame's routing through the
  # trees held where the fitted cascade sends it (cascade_torch/model/backfit.py). Adam on
  # minibatches; every epoch is judged on the validation frames with the features recomputed,
  # and the best epoch (the fitted cascade, epoch 0, included) is kept. Forest and soft-tree
  # learners only. A finished run gets it afterwards by resume=true with enabled=true.
  backfit:
    enabled: false
    _target_: cascade_torch.training.callbacks.Backfit
    # passes over the training frames (0: the model stays as fitted)
    epochs: 10
    # Adam's step on the leaf values in the DOF's units (radians, metres), before beta / n_trees
    lr: 1.0e-3
    batch_size: 256
    # epochs without a lower validation error before stopping
    patience: 3
    # 0: every frame's routing through the trees stays where the fitted cascade sends it
    # (the approximation: earlier stages' new leaves would move later stages' probes);
    # k: route the frames again with the current leaves (features recomputed) every k epochs
    reroute_every: 0

logger:
  _target_: cascade_torch.training.loggers.TensorBoardLogger
  save_dir: ${paths.output_dir}
  name: tensorboard
  flush_secs: 10
