# Benchmark run (docs/benchmark.md): DeltaFlow, 5 frames, seed 1. DeFlow's data, x-y grid, optimiser and
# 300 steps; z ±8 m (16 voxels: four stride-2 levels need them) and the one-layer MinkUNet for the CPU budget.
# 80 windows (a 6-sweep log holds 2 with 3 sweeps before t0: the authors' rule), 20 steps an epoch: as many steps as deflow.yaml.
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
  loss: deltaflow
  seed: 1
  learning_rate: 0.0004
  epochs: 15
  effective_batch_size: 4
  batch_size_per_device: 2
  checkpoint_every_steps: 50
  log_every_steps: 10
  val_every_steps: 50                      # as deflow.yaml's epochs: the curves line up
  val_subset: all
