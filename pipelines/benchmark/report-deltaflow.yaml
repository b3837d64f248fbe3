# DeltaFlow beside DeFlow (docs/benchmark.md): the DeltaFlow runs and DeFlow on the same z range (deflow-z8), scored
# as report.yaml scores every run (bench-holdout/val, every pair). docs/benchmark-deltaflow-results.md is written from it:
#   python bench/benchmark_report.py --report pipelines/benchmark/report-deltaflow.yaml \
#       --fit pipelines/benchmark/train-fit-deltaflow.yaml --out docs/benchmark-deltaflow-results.md
eval:
  data: bench-holdout/val
  subset: all
  runs:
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
