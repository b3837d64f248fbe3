# The FastFlow3D baseline (linear decoder, FastFlow3D loss) at the recommended recipe.
# On the synthetic benchmark (1 m pillars, 300 steps) this recipe's FastFlow3D collapsed to predicting no motion in
# 3 of 3 seeds, and with `weight_init: pytorch` none of 3 did (docs/benchmark.md); not measured at this scale.
train:
  train_data: av2/train
  val_data: av2/val
  model: {decoder: linear, voxel_size_m: 0.2, point_cloud_range_m: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]}
  loss: fastflow3d
  learning_rate: 2.0e-4
  epochs: 15
  effective_batch_size: 64
  batch_size_per_device: 16
  checkpoint_every_steps: 500
  log_every_steps: 50
