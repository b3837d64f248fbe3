# Benchmark run (docs/benchmark.md): seed 1 of FastFlow3D with one element of the authors' recipe changed: PyTorch's initialisation instead of the authors' xavier-uniform.
# Every benchmark run shares the data, resolution, optimiser and budget of this file; only the named parts differ.
train:
  train_data: bench/train
  val_data: bench/val                      # picks best.pt; the report scores bench-holdout/val
  model: {decoder: linear, voxel_size_m: 1.0, point_cloud_range_m: [-32.0, -32.0, -3.0, 32.0, 32.0, 3.0]}
  loss: fastflow3d
  seed: 1
  learning_rate: 0.0004
  epochs: 6                                # the budget of this 2-core machine: docs/benchmark.md
  effective_batch_size: 4
  batch_size_per_device: 2
  checkpoint_every_steps: 50
  log_every_steps: 10
  val_subset: all
  weight_init: pytorch
