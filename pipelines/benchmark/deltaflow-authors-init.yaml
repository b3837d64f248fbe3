# Benchmark run (docs/benchmark.md): DeltaFlow, 5 frames, the authors' xavier initialisation and per-sample head BatchNorm, seed 0.
# DeltaFlow's benchmark recipe: DeFlow's data, x-y grid, optimiser and 300 steps (deflow-z8.yaml: the same z range,
# ±8 m: 16 voxels, four stride-2 levels need them); the one-layer MinkUNet for the CPU budget; every pair an epoch,
# history repeated at a log's start as evaluation does (24 of the 40 scored pairs have such history); PyTorch's
# initialisation and the head's BatchNorm over the micro-batch, which train better at this budget than the authors'
# (the -authors-init runs are theirs); the authors' clipping rule.
train:
  train_data: bench/train
  val_data: bench/val                      # picks best.pt; the report scores bench-holdout/val
  model:
    name: deltaflow
    num_frames: 5
    decay_factor: 0.4
    voxel_size_m: 1.0
    point_cloud_range_m: [-32.0, -32.0, -8.0, 32.0, 32.0, 8.0]
    backbone: minkunet-1layer
    head_norm: per_sample
  loss: deltaflow
  weight_init: xavier_uniform
  grad_clip_sum_norm: 5.0                  # the authors' bound on the sum of each device's windows: 2.5 on the mean of 2
  train_windows: padded
  seed: 0
  learning_rate: 0.0004
  epochs: 6
  effective_batch_size: 4
  batch_size_per_device: 2
  checkpoint_every_steps: 50
  log_every_steps: 10
  val_subset: all
