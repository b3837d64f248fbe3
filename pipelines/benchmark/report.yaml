# The benchmark's report (docs/benchmark.md): every benchmark run scored on bench-holdout/val, scenes no run saw
# in training or model selection, beside the ego-motion baseline.  make benchmark runs everything it needs.
eval:
  data: bench-holdout/val
  subset: all
  runs:
    - pipelines/benchmark/fastflow3d.yaml
    - pipelines/benchmark/fastflow3d-seed1.yaml
    - pipelines/benchmark/fastflow3d-seed2.yaml
    - pipelines/benchmark/fastflow3d-pytorch-init.yaml
    - pipelines/benchmark/fastflow3d-pytorch-init-seed1.yaml
    - pipelines/benchmark/fastflow3d-pytorch-init-seed2.yaml
    - pipelines/benchmark/fastflow3d-clip5.yaml
    - pipelines/benchmark/fastflow3d-invalid-excluded.yaml
    - pipelines/benchmark/deflow.yaml
    - pipelines/benchmark/deflow-seed1.yaml
    - pipelines/benchmark/deflow-seed2.yaml
    - pipelines/benchmark/gru-fastflow3d-loss.yaml
    - pipelines/benchmark/linear-zeroflow-loss.yaml
    - pipelines/benchmark/linear-deflow-loss.yaml
    - pipelines/benchmark/deflow-gru2.yaml
    - pipelines/benchmark/deflow-gru8.yaml
    - pipelines/benchmark/seflow.yaml
    - pipelines/benchmark/deflow-z8.yaml
    - pipelines/benchmark/deflow-z8-seed1.yaml
    - pipelines/benchmark/deflow-z8-seed2.yaml
    - pipelines/benchmark/deltaflow.yaml
    - pipelines/benchmark/deltaflow-seed1.yaml
    - pipelines/benchmark/deltaflow-seed2.yaml
    - pipelines/benchmark/deltaflow-2frames.yaml
    - pipelines/benchmark/deltaflow-2frames-seed1.yaml
    - pipelines/benchmark/deltaflow-2frames-seed2.yaml
    - pipelines/benchmark/deltaflow-0.5m.yaml
    - pipelines/benchmark/deltaflow-authors-init.yaml
    - pipelines/benchmark/deltaflow-authors-init-seed1.yaml
    - pipelines/benchmark/deltaflow-authors-init-seed2.yaml
    - pipelines/benchmark/deltaflow-deflow-loss.yaml
    - pipelines/benchmark/deltaflow-deflow-loss-seed1.yaml
    - pipelines/benchmark/deltaflow-deflow-loss-seed2.yaml
    - pipelines/benchmark/deltaflow-equal-compute.yaml
  bev_pairs: 2
