# The paper's recipe (DeFlow, ICRA 2024): Adam, lr 2e-6, 50 epochs, total batch 80 (8 GPUs x 10).
train:
  train_data: av2/train
  val_data: av2/val
  model: {decoder: gru, gru_iterations: 4, voxel_size_m: 0.2, point_cloud_range_m: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]}
  loss: deflow
  learning_rate: 2.0e-6
  epochs: 50
  effective_batch_size: 80
  batch_size_per_device: 10
  grad_clip_norm: 0.5                      # the paper's 5.0 on the sum of 10 pairs per GPU, in mean-loss units (5.0 / 10)
  checkpoint_every_steps: 500
  log_every_steps: 50
  val_subset: official                     # av2's every-5th val pair, as eval scores it; all: every pair
