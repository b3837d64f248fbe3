# The whole AV2 pipeline on a SLURM cluster: `deflow-pipeline submit STAGE --config pipelines/cluster.yaml`.
# Stage sections are as elsewhere (they decide the artifact ids); the slurm section only says how to run them.
# Nothing site-specific is built in: set partition/account/qos (and setup) for your cluster.
# Its training writes TensorBoard and W&B curves: `make extras EXTRAS=tracking` first (a submission checks it).
preprocess:
  dataset: av2
  split: train                             # --split val / test on the command line for the others
train:
  train_data: av2/train
  val_data: av2/val
  model: {decoder: gru, gru_iterations: 4, voxel_size_m: 0.2, point_cloud_range_m: [-51.2, -51.2, -3.0, 51.2, 51.2, 3.0]}
  loss: deflow
  learning_rate: 2.0e-4
  epochs: 15
  effective_batch_size: 64                 # 16 per GPU x 4 GPUs (4 SLURM tasks = 4 DDP ranks)
  batch_size_per_device: 16
  checkpoint_every_steps: 500
  log_every_steps: 50
  bf16: true
  val_subset: official                     # av2's every-5th pair (~4.7k of ~23.5k), spread over all 4 ranks
  val_batch_size: 8
  tracking: {tensorboard: true, wandb: true}   # W&B offline: `wandb sync <artifact>/wandb/offline-run-*` later
eval:
  data: av2/val
  runs: [pipelines/cluster.yaml]           # the model the train section above makes; the baseline is added
slurm:
  setup: []                                # e.g. ["module load cuda/12.4"]; jobs run the submitting interpreter
  stage_data_to: $TMPDIR                   # train reads a node-local copy of the pairs (expanded on the node)
  signal_seconds: 300                      # USR1 5 min before the time limit: checkpoint, requeue, resume
  # Every job needs a time limit (a submission without one is refused): the partition's default is no plan.
  preprocess:                              # one 64-core node: 8 tasks x 8 cores at a time, 64 shards of ~11 logs
    partition: null
    shards: 64
    array_parallelism: 8
    cpus_per_task: 8
    mem: 16G
    time: "01:00:00"
  pseudolabel:                             # SeFlow's pseudo-labels (make pseudolabel BACKEND=slurm)
    shards: 16
    cpus_per_task: 2
    mem: 8G
    time: "04:00:00"
  synth:                                   # synthetic logs (demo-sized datasets)
    shards: 4
    cpus_per_task: 4
    mem: 8G
    time: "01:00:00"
  train:                                   # one node with 4 GPUs
    nodes: 1
    gpus_per_node: 4
    tasks_per_node: 4
    cpus_per_task: 8
    mem: 200G
    time: "24:00:00"
  infer:
    shards: 16
    gpus_per_node: 1
    cpus_per_task: 8
    mem: 32G
    time: "02:00:00"
  eval:
    shards: 16
    gpus_per_node: 0                       # reads the infer steps' predictions (a lone `submit eval` makes missing ones here)
    cpus_per_task: 8
    mem: 32G
    time: "02:00:00"
