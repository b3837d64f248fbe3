# Benchmark run (docs/benchmark.md): DeFlow (GRU x4, DeFlow loss) on DeltaFlow's z range, ±8 m, seed 1: the rows the
# DeltaFlow runs are compared with. At deflow.yaml's ±3 m the points above 3 m (all static) are never predicted and
# score exactly 0, which a model with a taller grid must learn; on the same range both models face the same points.
train:
  train_data: bench/train
  val_data: bench/val                      # picks best.pt; the report scores bench-holdout/val
  model: {decoder: gru, gru_iterations: 4, voxel_size_m: 1.0, point_cloud_range_m: [-32.0, -32.0, -8.0, 32.0, 32.0, 8.0]}
  loss: deflow
  seed: 1
  learning_rate: 0.0004
  epochs: 6                                # the budget of this 2-core machine: docs/benchmark.md
  effective_batch_size: 4
  batch_size_per_device: 2
  checkpoint_every_steps: 50
  log_every_steps: 10
  val_subset: all
