# The supervised twin of pipelines/seflow-demo.yaml: the same network, data and steps, trained on the
# labels SeFlow never reads, for the comparison in docs/manual.md (Self-supervised training).
train:
  train_data: seflow-demo/train
  val_data: seflow-demo/val
  model:
    decoder: gru
    gru_iterations: 2
    voxel_size_m: 1.0
    point_cloud_range_m: [-32.0, -32.0, -3.0, 32.0, 32.0, 3.0]
  loss: deflow
  learning_rate: 0.0004
  epochs: 5
  effective_batch_size: 4
  batch_size_per_device: 2
  checkpoint_every_steps: 20
  log_every_steps: 5
  val_subset: all
