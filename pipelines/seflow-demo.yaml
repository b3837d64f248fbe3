# SeFlow on the demo scale: the same small DeFlow as pipelines/demo.yaml, trained without any flow label on
# the synthetic `seflow-demo` dataset (logs of 16 sweeps: DUFOMap needs a log's many sweeps), then scored on
# its labelled val split like any supervised run.
#   make pseudolabel DATASET=seflow-demo SPLIT=train && make train CONFIG=pipelines/seflow-demo.yaml
#   (or: deflow-pipeline pipeline --config pipelines/seflow-demo.yaml, which chains every step)
preprocess:
  dataset: seflow-demo
  split: train
pseudolabel:
  data: seflow-demo/train
train:
  train_data: seflow-demo/train
  val_data: seflow-demo/val                # validation and model selection use labels (as SeFlow's recipe does)
  model:
    decoder: gru
    gru_iterations: 2                      # SeFlow's recipe
    voxel_size_m: 1.0
    point_cloud_range_m: [-32.0, -32.0, -3.0, 32.0, 32.0, 3.0]
  loss: seflow                             # pseudo-labels of train_data with default settings
  learning_rate: 0.0004
  epochs: 5
  effective_batch_size: 4
  batch_size_per_device: 2
  checkpoint_every_steps: 20
  log_every_steps: 5
  val_subset: all
eval:
  data: seflow-demo/val
  runs: [pipelines/seflow-demo.yaml]
  subset: all
  bev_pairs: 2
