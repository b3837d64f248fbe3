# The authors' later recommendation: lr 2e-4, 15 epochs, 16 pairs per GPU (about 6-8 h on 4 A100s).
train:
  train_data: av2/train
  val_data: av2/val
  model: {decoder: gru, gru_iterations: 4, voxel_size_m: 0.2, point_cloud_range_m: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]}
  loss: deflow
  learning_rate: 2.0e-4
  epochs: 15
  effective_batch_size: 64                 # 16 per GPU x 4 GPUs (or 8 per GPU x 4 GPUs x 2 accumulation)
  batch_size_per_device: 16
  grad_clip_norm: 0.3125                      # the authors' 5.0 on the sum of 16 pairs per GPU, in mean-loss units (5.0 / 16)
  checkpoint_every_steps: 500
  log_every_steps: 50
  val_subset: official                     # av2's every-5th val pair, as eval scores it; all: every pair
