# pipelines/deltaflow.yaml's recipe on one node of 4 GPUs: `deflow-pipeline submit pipeline --config
# pipelines/deltaflow-4gpu.yaml` (or `make pipeline BACKEND=slurm CONFIG=pipelines/deltaflow-4gpu.yaml`). The same
# 20 windows a step as the authors' 10 GPUs x 2: 5 per GPU (a window of 5 frames at 0.15 m fits an 80 GB card
# five times; on smaller cards set batch_size_per_device: 1 and the step accumulates). The clip is the same bound
# on the mean loss; SyncBatchNorm spans the 20 windows either way. A test holds the rest to deltaflow.yaml.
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
  batch_size_per_device: 5                 # 4 GPUs x 5 windows: the authors' 20 a step (10 x 2)
  grad_clip_norm: 2.5                      # their 5.0 on each GPU's sum of 2 windows, on the mean loss: the same bound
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
  checkpoint: pipelines/deltaflow-4gpu.yaml
  subset: official                         # the pairs the eval below scores (subset: all predicts every val pair)
eval:
  data: av2/val
  runs: [pipelines/deltaflow-4gpu.yaml]
slurm:
  setup: []                                # e.g. ["module load cuda/12.4"]
  stage_data_to: $TMPDIR                   # a node-local copy of the pairs (checked for room before the copy)
  defaults:                                # every stage's jobs, unless its own section says otherwise
    partition: null                        # set your site's partition, account and qos here once
    account: null
  preprocess: {shards: 64, array_parallelism: 8, cpus_per_task: 8, mem: 16G, time: "01:00:00"}
  train: {nodes: 1, gpus_per_node: 4, tasks_per_node: 4, cpus_per_task: 8, mem: 200G, time: "48:00:00"}
  infer: {shards: 16, gpus_per_node: 1, cpus_per_task: 8, mem: 32G, time: "02:00:00"}
  eval: {shards: 16, cpus_per_task: 8, mem: 32G, time: "02:00:00"}
