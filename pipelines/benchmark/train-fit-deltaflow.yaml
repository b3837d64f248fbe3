# How well DeltaFlow and DeFlow (the same z range) fit the scenes they trained on (docs/benchmark.md), as train-fit.yaml.
eval:
  data: bench/train
  subset: all
  runs:
    - pipelines/benchmark/deflow-z8.yaml
    - pipelines/benchmark/deltaflow.yaml
  bev_pairs: 1
