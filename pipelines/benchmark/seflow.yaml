# Benchmark run (docs/benchmark.md): SeFlow, the same network as deflow-gru2.yaml trained without a flow label.
# Every benchmark run shares the data, resolution, optimiser and budget of this file; only the named parts differ.
pseudolabel:
  data: bench/train
train:
  train_data: bench/train
  val_data: bench/val                      # validation and model selection use labels, as SeFlow's recipe does
  model: {decoder: gru, gru_iterations: 2, voxel_size_m: 1.0, point_cloud_range_m: [-32.0, -32.0, -3.0, 32.0, 32.0, 3.0]}
  loss: seflow                             # pseudo-labels of train_data with default settings
  seed: 0
  learning_rate: 0.0004
  epochs: 6                                # the budget of this 2-core machine: docs/benchmark.md
  effective_batch_size: 4
  batch_size_per_device: 2
  checkpoint_every_steps: 50
  log_every_steps: 10
  val_subset: all
