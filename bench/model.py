"""Benchmark the model and its data loader on CPU; prints one JSON object.

- paper configuration (0.2 m, ±51.2 m, 512², 4 GRU steps) on the real AV2 excerpt pair (about 62k points
  per frame in range after ground removal): forward seconds per pair and its parts (voxelization, pillar net,
  scatter, U-Net, gather, decoder); one training step (batch 1) by phase (forward, loss, backward, clipping
  and Adam) in the U-Net layout chosen per pass, and the same step with channels-last everywhere; peak memory;
- the demo configuration (1 m, ±32 m, 64²) on a demo pair (needs `make demo`'s artifacts, else skipped);
- the data loader's pairs/s against the training step rate.

    python bench/model.py [--repeats 3] [--store artifacts]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from deflow_pipeline.batches import PairDataset, collate_pairs
from deflow_pipeline.model import unet
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel
from deflow_pipeline.model.losses import batch_loss, loss_targets
from deflow_pipeline.model.pillars import gather_from_image, scatter_to_image
from deflow_pipeline.model.voxelize import voxelize
from deflow_pipeline.references import find_preprocessed
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
CHOOSE_LAYOUT = unet.use_channels_last


def best_of(repeats: int, function) -> float:
    times = []
    for _ in range(repeats + 1):  # the first run warms up
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return min(times[1:])


def sections(model: SceneFlowModel, batch) -> dict[str, float]:
    """Seconds of each part of one forward pass (no gradients)."""
    grid, out = model.grid, {}
    with torch.no_grad():
        started = time.perf_counter()
        v0, v1 = voxelize(batch.pc0, batch.pc0_batch, grid), voxelize(batch.pc1, batch.pc1_batch, grid)
        image0 = scatter_to_image(model.pillar_net(v0), v0, grid, batch.batch_size)
        image1 = scatter_to_image(model.pillar_net(v1), v1, grid, batch.batch_size)
        out["voxelize_pillars_scatter_s"] = time.perf_counter() - started
        started = time.perf_counter()
        features = model.backbone(image0, image1)
        out["unet_s"] = time.perf_counter() - started
        started = time.perf_counter()
        cells = v0.point_cell
        gathered = torch.cat([gather_from_image(image0, cells), gather_from_image(image1, cells), gather_from_image(features, cells)], 1)
        offset = v0.points - v0.point_centre
        out["gather_s"] = time.perf_counter() - started
        started = time.perf_counter()
        model.decoder(gathered, offset)
        out["decoder_s"] = time.perf_counter() - started
    return out


def measure(config: ModelConfig, batch, repeats: int) -> dict[str, object]:
    torch.manual_seed(0)
    model = SceneFlowModel(config)
    model.eval()
    with torch.no_grad():
        forward_s = best_of(repeats, lambda: model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1))
        in_range = int(model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1).in_range.sum())
    parts = [sections(model, batch) for _ in range(repeats + 1)][1:]
    mean = {key: sum(p[key] for p in parts) / len(parts) for key in parts[0]}
    total = sum(mean.values())
    model.train()

    optimizer = torch.optim.Adam(model.parameters(), lr=2e-4)

    def step() -> dict[str, float]:
        """One optimizer step as the train stage takes it, timed by phase."""
        times, started = {}, time.perf_counter()
        output = model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1)
        times["forward_s"], started = time.perf_counter() - started, time.perf_counter()
        target, use = loss_targets(output.in_range, batch.labels.flow_residual_m, batch.labels.is_valid, "zero_residual")
        loss = batch_loss("deflow", output.flow_residual_m, target, use, batch.labels.category, batch.pc0_batch, 1)
        times["loss_s"], started = time.perf_counter() - started, time.perf_counter()
        loss.backward()
        times["backward_s"], started = time.perf_counter() - started, time.perf_counter()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.3125)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        times["clip_and_adam_s"] = time.perf_counter() - started
        return times

    def best_step(layout: Callable[[torch.Tensor], bool]) -> dict[str, float]:
        unet.use_channels_last = layout  # the U-Net asks this module-level function for its layout
        try:
            runs = [step() for _ in range(repeats + 1)][1:]  # the first warms up
        finally:
            unet.use_channels_last = CHOOSE_LAYOUT
        return min(runs, key=lambda parts: sum(parts.values()))

    torch.use_deterministic_algorithms(True, warn_only=True)  # as the train stage runs on CPU
    chosen = best_step(CHOOSE_LAYOUT)
    channels_last = best_step(lambda image: True)  # the layout every pass used before it was chosen per pass
    torch.use_deterministic_algorithms(False)
    train_s = sum(chosen.values())
    return {
        "points_pc0": len(batch.pc0), "points_pc0_in_range": in_range, "grid": f"{model.grid.width}x{model.grid.height}",
        "forward_s_per_pair": round(forward_s, 3),
        "forward_backward_s_per_pair": round(train_s, 3),
        "train_step_s": {key: round(value, 3) for key, value in chosen.items()},
        "train_step_channels_last_s": round(sum(channels_last.values()), 3),
        "train_step_speedup_over_channels_last": round(sum(channels_last.values()) / train_s, 2),
        "sections_s": {key: round(value, 3) for key, value in mean.items()},
        "non_convolution_share_of_forward": round((total - mean["unet_s"]) / total, 3),
    }


def loader_rate(artifact: Path, workers: int, pairs: int) -> float:
    dataset = PairDataset(artifact)
    order = [i % len(dataset) for i in range(pairs)]  # a one-pair artifact is read again and again
    loader = DataLoader(dataset, batch_size=1, sampler=order, num_workers=workers, collate_fn=collate_pairs)
    started, count = time.perf_counter(), 0
    for _ in loader:
        count += 1
        if count >= pairs:
            break
    return count / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--store", type=Path, default=REPO / "artifacts")
    args = parser.parse_args()
    result: dict[str, object] = {"benchmark": "model", "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), "python": sys.version.split()[0]}}
    with tempfile.TemporaryDirectory() as tmp:
        real = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(Store(tmp), REPO / "data_manifest.yaml"))
        batch = collate_pairs([PairDataset(real.artifact_path)[0]])
        result["loader_pairs_per_s_real_size_pair"] = round(loader_rate(real.artifact_path, 0, 40), 1)
    result["paper_config_real_pair"] = measure(ModelConfig(), batch, args.repeats)
    result["paper_config_linear_decoder"] = {k: v for k, v in measure(ModelConfig(decoder="linear"), batch, args.repeats).items() if k.startswith(("forward", "non"))}
    result["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    try:
        demo = find_preprocessed("demo", "train", Workspace.at(Store(args.store), REPO / "data_manifest.yaml"))
    except Exception as error:  # no demo artifacts: report and go on
        result["demo_config"] = f"skipped: {error}"
    else:
        demo_batch = collate_pairs([PairDataset(demo.path)[0]])
        demo_config = ModelConfig(voxel_size_m=1.0, point_cloud_range_m=(-32.0, -32.0, -3.0, 32.0, 32.0, 3.0))
        result["demo_config"] = measure(demo_config, demo_batch, args.repeats)
        train_pairs_per_s = 1 / result["demo_config"]["forward_backward_s_per_pair"]  # type: ignore[index]
        for workers in (0, 2):
            rate = loader_rate(demo.path, workers, 60)
            result[f"loader_pairs_per_s_workers{workers}"] = round(rate, 1)
        result["loader_over_demo_train_rate"] = round(result["loader_pairs_per_s_workers2"] / train_pairs_per_s, 1)  # type: ignore[operator]
        paper_rate = 1 / result["paper_config_real_pair"]["forward_backward_s_per_pair"]  # type: ignore[index]
        result["real_size_loader_over_paper_train_rate_cpu"] = round(result["loader_pairs_per_s_real_size_pair"] / paper_rate, 1)  # type: ignore[operator]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
