# DeltaFlow as the authors trained their AV2 leaderboard model (0.113 mean dynamic normalized EPE on the 2024
# test board; OpenSceneFlow's README.md at commit 848bf86): 10 GPUs × 2 windows of 5 frames, 20 epochs, Adam 2e-4
# (their command gives the rate twice; Hydra keeps the last; its max_lr is never read), WarmupCosLR (2 warm-up
# epochs, then cosine to a tenth), their three augmentations, clipping at 5.0 on each GPU's window sum, their
# xavier initialisation, the head's BatchNorm per sample, SyncBatchNorm under DDP. On one GPU: effective_batch_size
# 20 with accumulation (the clip follows the 2 windows per device: 2.5 on the mean loss either way).
preprocess:
  dataset: av2
  split: train
train:
  train_data: av2/train
  val_data: av2/val
  model:
    name: deltaflow
    num_frames: 5
    decay_factor: 0.4
    voxel_size_m: 0.15                     # 512 x 512 x 40 voxels
    point_cloud_range_m: [-38.4, -38.4, -3.0, 38.4, 38.4, 3.0]
    backbone: minkunet18
    decoder: point
    head_norm: per_sample                  # their head loops over the batch: BatchNorm statistics of one sample
  # Their README's leaderboard command trains with deflowLoss; DeltaFlow's own repository (its demo) with
  # deltaflowLoss, the paper's total loss. The leaderboard's is the default; --set loss=deltaflow is the paper's.
  loss: deflow
  weight_init: xavier_uniform              # their trainer's weights_init, applied to every model it builds
  learning_rate: 2.0e-4
  epochs: 20
  effective_batch_size: 20
  batch_size_per_device: 2
  grad_clip_sum_norm: 5.0                  # Lightning's gradient_clip_val on the sum of each GPU's windows: 2.5 here
  schedule:
    kind: warmup_cosine
    warmup_epochs: 2                       # lr·(e+1)/2 for e < 2: 0.5, 1.0; then cosine to min_ratio
    min_ratio: 0.1
  augment: {height_p: 0.8, height_range_m: [-0.5, 2.0], flip_p: 0.2, jitter_sigma_m: 0.01, jitter_clip_m: 0.05}
  train_windows: whole                     # their loader never trains on a window with repeated history
  seed: 42069
  checkpoint_every_steps: 500
  log_every_steps: 50
  val_every_epochs: 3
  val_subset: official
infer:
  data: av2/val
  checkpoint: pipelines/deltaflow.yaml
  subset: official                         # the pairs the eval below scores (subset: all predicts every val pair)
eval:
  data: av2/val
  runs: [pipelines/deltaflow.yaml]
