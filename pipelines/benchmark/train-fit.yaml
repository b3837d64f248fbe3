# How well the headline runs fit the scenes they trained on (docs/benchmark.md): the same models scored on
# bench/train. Against their scores on bench-holdout (report.yaml), the gap says whether more steps or more
# scenes would help: a model that fits its training scenes far better than new ones is short of scenes.
eval:
  data: bench/train
  subset: all
  runs:
    - pipelines/benchmark/deflow.yaml
    - pipelines/benchmark/fastflow3d.yaml
    - pipelines/benchmark/deltaflow.yaml
    - pipelines/benchmark/deltaflow-2frames.yaml
  bev_pairs: 1
