# Benchmark run (docs/benchmark.md): DeFlow, third seed (three seeds give the spread of the headline runs).
# Every benchmark run shares the data, resolution, optimiser and budget of this file; only the named parts differ.
train:
  train_data: bench/train
  val_data: bench/val                      # picks best.pt; the report scores bench-holdout/val
  model: {decoder: gru, gru_iterations: 4, voxel_size_m: 1.0, point_cloud_range_m: [-32.0, -32.0, -3.0, 32.0, 32.0, 3.0]}
  loss: deflow
  seed: 2
  learning_rate: 0.0004
  epochs: 6                                # the budget of this 2-core machine: docs/benchmark.md
  effective_batch_size: 4
  batch_size_per_device: 2
  checkpoint_every_steps: 50
  log_every_steps: 10
  val_subset: all
