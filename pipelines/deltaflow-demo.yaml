# DeltaFlow on the synthetic `demo` dataset, small enough for a laptop CPU (minutes on 2 cores): 5 frames (a demo
# log of 5 sweeps gives one training window: 36), 1 m voxels, the one-layer MinkUNet, 180 steps. The loss is
# DeltaFlow's own (deltaflowLoss, as the DeltaFlow repository's demo; --set loss=deflow is the leaderboard
# command's). Their clipping rule with one forward of 4 windows, as their demo on one GPU; but PyTorch's
# initialisation and the head's BatchNorm over the batch, which train better at this budget than their xavier and
# per-sample head (docs/benchmark.md). pipelines/deltaflow.yaml is the authors' leaderboard run, all theirs.
preprocess:
  dataset: demo
  split: train
train:
  train_data: demo/train
  val_data: demo/val
  model:
    name: deltaflow
    num_frames: 5
    decay_factor: 0.4
    voxel_size_m: 1.0                      # 64 x 64 x 16 voxels
    point_cloud_range_m: [-32.0, -32.0, -8.0, 32.0, 32.0, 8.0]   # 16 voxels in z: four stride-2 levels need them
    backbone: minkunet-1layer
    head_norm: pooled
  loss: deltaflow
  weight_init: pytorch
  learning_rate: 0.0004
  epochs: 20
  effective_batch_size: 4
  batch_size_per_device: 4
  grad_clip_sum_norm: 5.0                  # 1.25 on the mean of 4 windows
  checkpoint_every_steps: 20
  log_every_steps: 5
  val_subset: all
  best_metric: EPE 3-Way Average
infer:
  data: demo/val
  checkpoint: pipelines/deltaflow-demo.yaml
eval:
  data: demo/val
  runs: [pipelines/deltaflow-demo.yaml]
  subset: all
  bev_pairs: 2
