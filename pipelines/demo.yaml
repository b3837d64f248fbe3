# The demo pipeline: the synthetic `demo` dataset, a small DeFlow that trains in minutes on a laptop CPU.
preprocess:
  dataset: demo
  split: train
train:
  train_data: demo/train
  val_data: demo/val
  model:
    decoder: gru
    gru_iterations: 4
    voxel_size_m: 1.0                      # 64 x 64 pillars over +-32 m: coarse, the GRU recovers point detail
    point_cloud_range_m: [-32.0, -32.0, -3.0, 32.0, 32.0, 3.0]
  loss: deflow
  learning_rate: 0.0004
  # 144 steps of 2 pairs (288 pairs seen): a few minutes on a laptop, and CI runs it whole (docs/decisions.md, Training)
  epochs: 2
  effective_batch_size: 2
  batch_size_per_device: 2
  checkpoint_every_steps: 20
  log_every_steps: 5
  val_subset: all                          # the demo split is small: validate on every pair
  # The authors' recipe otherwise, but best.pt by the 2023 metric the demo's table leads with: on 24 val pairs the
  # 2024 metric (the default choice) swings by 0.17 between validations and picked a step 14 % worse on EPE 3-way.
  best_metric: EPE 3-Way Average
infer:
  data: demo/val
  checkpoint: pipelines/demo.yaml          # the model this file's train section makes
eval:
  data: demo/val
  runs: [pipelines/demo.yaml]              # the ego-motion baseline is always evaluated beside it
  subset: all                              # the demo split is small: every pair, not av2's every 5th
  bev_pairs: 2
