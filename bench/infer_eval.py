"""Benchmark the infer and eval stages on CPU; prints one JSON object.

Data: logs tiled from the real AV2 excerpt (99k-point sweeps, about 62k non-ground points per pair), as in
bench/preprocess.py. Models are untrained (speed does not depend on the weights) at the demo configuration
(pipelines/demo.yaml: 1 m pillars, ±32 m) and the paper configuration (0.2 m, ±51.2 m, 512²).

- infer pairs/s: the whole stage (read pairs, forward pass, full flow of every raw point from the whole sweep,
  HDF5 writes, submission files, av2's submission check), and the forward pass alone;
- eval pairs/s: the eval stage's per-log work on existing predictions (read, av2's metric functions, bucketed
  and distance sums, per-log tables) for the ego-motion baseline with and without one model; the summary,
  report and figures once at the end, in seconds.

    python bench/infer_eval.py [--logs 2] [--sweeps 11]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
import yaml
from tiled import tile_log  # bench/tiled.py, beside this script

from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.model.checkpoints import make_checkpoint, save_checkpoint
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.stages import evaluate
from deflow_pipeline.stages.eval import EvalConfig
from deflow_pipeline.stages.infer import InferConfig, infer
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
SOURCE_LOG = REPO / "data/av2-sample/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
CONFIGS = {
    "demo": ModelConfig.model_validate(yaml.safe_load((REPO / "pipelines/demo.yaml").read_text())["train"]["model"]),
    "paper": ModelConfig(),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, default=2)
    parser.add_argument("--sweeps", type=int, default=11)
    args = parser.parse_args()
    results: dict[str, object] = {"torch_threads": torch.get_num_threads()}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        for k in range(args.logs):
            tile_log(SOURCE_LOG, root / "data" / "sensor" / "val", f"bench-log-{k:03d}", args.sweeps, first_sweep=10 * k)
        manifest = root / "data" / "data_manifest.yaml"
        manifest.write_text("schema_version: 1\ndatasets:\n  bench:\n    kind: av2-sensor\n    root: .\n    splits: [val]\n")
        store = Store(root / "store")
        workspace = Workspace.at(store, manifest)
        data = preprocess(PreprocessConfig(dataset="bench", split="val"), workspace, RunOptions(jobs=2))
        num_pairs = args.logs * (args.sweeps - 1)
        results["pairs"] = num_pairs
        options = RunOptions(device="cpu")
        for name, config in {"ego-motion": None, **CONFIGS}.items():
            reference = "ego-motion"
            if config is not None:
                torch.manual_seed(0)
                model = SceneFlowModel(config)
                reference = str(root / f"{name}.pt")
                save_checkpoint(Path(reference), make_checkpoint(model))
            result = infer(InferConfig(data=data.artifact_id, checkpoint=reference), workspace, options)
            entry = {"infer_pairs_per_s": round(num_pairs / result.seconds_items, 3),
                     "infer_s_per_pair": round(result.seconds_items / num_pairs, 3)}
            if config is not None:
                entry["forward_s_per_pair"] = round(_forward_seconds(model, data.artifact_path), 3)
                eval_result = evaluate(EvalConfig(data=data.artifact_id, runs=[reference], subset="all"), workspace, options)
                entry["eval_pairs_per_s_two_runs"] = round(num_pairs / eval_result.seconds_items, 3)
                entry["eval_summary_report_figures_s"] = round(eval_result.seconds_finalize, 3)
            results[name] = entry
        # The eval of the baseline alone: the cost of the metrics without a second run.
        alone = evaluate(EvalConfig(data=data.artifact_id, subset="all", bev_pairs=0), workspace, options)
        results["eval_pairs_per_s_baseline_only"] = round(num_pairs / alone.seconds_items, 3)
        results["eval_summary_report_figures_s_baseline_only_no_bev"] = round(alone.seconds_finalize, 3)
    print(json.dumps(results, indent=2))


@torch.no_grad()
def _forward_seconds(model: SceneFlowModel, artifact: Path) -> float:
    from deflow_pipeline.batches import PairDataset, collate_pairs

    dataset = PairDataset(artifact)
    batch = collate_pairs([dataset[0]])
    model.eval()
    model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1)  # warm-up
    started = time.perf_counter()
    for _ in range(3):
        model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1)
    return (time.perf_counter() - started) / 3


if __name__ == "__main__":
    main()
