# DeltaFlow as the authors trained their AV2 leaderboard model (0.113 mean dynamic normalized EPE on the 2024
# test board; OpenSceneFlow's README.md at commit 848bf86): 10 GPUs × 2 windows of 5 frames, 20 epochs, Adam 2e-4
# (their command gives the rate twice; Hydra keeps the last), 2 warm-up epochs then cosine to a tenth, their three
# augmentations, clipping, SyncBatchNorm under DDP. On one GPU: effective_batch_size 20 with accumulation.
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
  # OSF's README trains the leaderboard model with deflowLoss, DeltaFlow's README with deltaflowLoss (the paper's
  # total loss); this recipe takes the paper's. `loss: deflow` is the other reading.
  loss: deltaflow
  learning_rate: 2.0e-4
  epochs: 20
  effective_batch_size: 20
  batch_size_per_device: 2
  grad_clip_norm: 2.5                      # their 5.0 on the sum of 2 windows per GPU, in mean-loss units (5.0 / 2)
  schedule:
    kind: warmup_cosine
    warmup_epochs: 2                       # theirs: lr·(e+1)/2 for e < 2, i.e. 0.5, 1.0; here 0.5, 0.75, then 1.0
    warmup_start_ratio: 0.5
    min_ratio: 0.1
  augment: {height_p: 0.8, flip_p: 0.2, jitter_sigma_m: 0.01}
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
