# SeFlow (Zhang et al., ECCV 2024) at AV2 scale: DeFlow trained without labels, the leaderboard recipe
# (its `seflow_best`: Adam 2e-4, 9 epochs, 16 pairs per GPU on 4 GPUs, 2 GRU iterations, gradient clip 5).
#   make pseudolabel DATASET=av2 SPLIT=train JOBS=16       (about 1 s a log of DUFOMap per 150 sweeps, CPU only)
#   make train CONFIG=pipelines/seflow.yaml                 (torchrun or BACKEND=slurm for the 4 GPUs)
# Validation and best.pt use av2/val's labels, as the recipe does; the training itself never reads a label.
pseudolabel:
  data: av2/train
train:
  train_data: av2/train
  val_data: av2/val
  model:
    decoder: gru
    gru_iterations: 2
    voxel_size_m: 0.2
    point_cloud_range_m: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]
  loss: seflow
  seflow: {chamfer: 1.0, dynamic_chamfer: 1.0, static: 1.0, cluster: 1.0, truncate_m: 2.0, dynamic_gate_points: 256}
  learning_rate: 0.0002
  weight_decay: 0.0
  epochs: 9
  effective_batch_size: 64
  batch_size_per_device: 16
  grad_clip_norm: 0.3125                      # SeFlow's 5.0 on the sum of 16 pairs per GPU, in mean-loss units (5.0 / 16)
  val_every_epochs: 3
eval:
  data: av2/val
  runs: [pipelines/seflow.yaml]
