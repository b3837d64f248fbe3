"""Benchmark DeltaFlow against DeFlow on CPU, on the real AV2 excerpt pair; prints one JSON object.

At the authors' leaderboard configuration (0.15 m voxels, ±38.4 m, z ±3 m: 512 × 512 × 40, MinkUNet-18, the point
head, 5 frames; the excerpt has one pair, so the window is the log-start one: its history repeats pc0, as
evaluation does there) and DeFlow's paper configuration on the same pair: forward seconds (no gradients), one
training step (forward, loss, backward, Adam), and how much of a forward pass builds rulebooks (the sparse
convolutions' neighbour tables) against the convolutions' products, at 1 and 2 threads; the voxel counts per level;
the loss at initialisation under the authors' xavier and PyTorch's; and what a training step holds in memory per batch size (weights, gradients and Adam's two moments; the tensors
autograd keeps for the backward pass), which estimates a GPU's need where none is lent.

    python bench/deltaflow.py [--repeats 1] [--threads 1,2] [--frames 5] [--batch-sizes 1,2] [--memory-only]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from deflow_pipeline.batches import PairDataset, collate_pairs
from deflow_pipeline.model import sparse
from deflow_pipeline.model.config import DeltaFlowConfig, ModelConfig
from deflow_pipeline.model.losses import batch_loss
from deflow_pipeline.model.registry import build_model
from deflow_pipeline.specs import TrainConfig
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.train import seeded_model
from deflow_pipeline.store import Store
from deflow_pipeline.training.loop import choose_objective
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]


def best_of(repeats: int, function: Callable[[], object]) -> float:
    times = []
    for _ in range(repeats + 1):  # the first run warms up
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return min(times[1:])


def excerpt_batch(root: Path, frames: int, copies: int = 1):  # type: ignore[no-untyped-def]
    """The excerpt's pair (its window of ``frames``), ``copies`` times in one batch."""
    run = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(Store(root), REPO / "data_manifest.yaml"))
    dataset = PairDataset(run.artifact_path, num_frames=frames, whole_windows=False)
    return collate_pairs([dataset[0]] * copies)


def timed_rulebooks() -> tuple[dict[str, float], Callable[[], None]]:
    """Count the seconds spent building the submanifold rulebooks (the neighbour tables, one per level; the strided
    ones are a division and a unique); returns the tally and an undo."""
    tally = {"rulebook_s": 0.0}
    original_subm = sparse.submanifold_rulebook

    def subm(voxels):  # type: ignore[no-untyped-def]
        started = time.perf_counter()
        result = original_subm(voxels)
        tally["rulebook_s"] += time.perf_counter() - started
        return result

    sparse.submanifold_rulebook = subm  # type: ignore[assignment]

    def undo() -> None:
        sparse.submanifold_rulebook = original_subm  # type: ignore[assignment]

    return tally, undo


def measure(model: torch.nn.Module, batch, repeats: int) -> dict[str, float]:  # type: ignore[no-untyped-def]
    model.eval()

    def forward() -> None:
        with torch.no_grad():
            model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1, batch.history)

    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step() -> None:
        model.train()
        output = model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1, batch.history)
        labels = batch.require_labels()
        loss = batch_loss("deflow", output.flow_residual_m, labels.flow_residual_m, output.in_range, labels.category,
                          batch.pc0_batch, 1)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    result = {"forward_s": round(best_of(repeats, forward), 3), "train_step_s": round(best_of(repeats, step), 3)}
    if hasattr(model, "encode"):  # DeltaFlow
        tally, undo = timed_rulebooks()
        started = time.perf_counter()
        forward()
        total = time.perf_counter() - started
        undo()
        result["forward_rulebook_share"] = round(tally["rulebook_s"] / total, 3)
    return result


def step_memory_mib(model: torch.nn.Module, batch) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """A training step's memory in MiB: the weights with their gradients and Adam's moments (4 float32 copies),
    and the tensors saved for backward, each storage counted once. On a GPU add the CUDA context (about 0.5 GiB)
    and the allocator's slack; the forward's transient buffers come and go within that."""
    storages: dict[int, int] = {}
    weights = {p.untyped_storage().data_ptr() for p in model.parameters()}  # saved too, but counted once, above

    def keep(tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in weights:
            storages[storage.data_ptr()] = storage.nbytes()
        return tensor

    model.train()
    with torch.autograd.graph.saved_tensors_hooks(keep, lambda tensor: tensor):
        output = model(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size, batch.history)
    parameters = sum(p.numel() * p.element_size() for p in model.parameters())
    del output
    return {"weights_grads_adam_mib": round(4 * parameters / 2**20, 1), "saved_for_backward_mib": round(sum(storages.values()) / 2**20, 1)}


def level_voxels(model: torch.nn.Module, batch) -> list[int]:  # type: ignore[no-untyped-def]
    counts: list[int] = []
    hooks = [getattr(model.backbone, name).register_forward_hook(lambda m, a, out: counts.append(len(out.coords)))
             for name in ("conv_input", "stage1", "stage2", "stage3", "stage4")]
    with torch.no_grad():
        model.eval()(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, 1, batch.history)
    for hook in hooks:
        hook.remove()
    return counts


def loss_at_init(window, frames: int) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """The training loss of the excerpt's window before any step (each loss a DeltaFlow recipe may take, as the train
    loop computes it) under each initialisation, the model built as the train stage builds it."""
    found: dict[str, float] = {}
    for scheme in ("xavier_uniform", "pytorch"):
        config = TrainConfig(train_data="av2-sample/val", model=DeltaFlowConfig(name="deltaflow", num_frames=frames),
                             weight_init=scheme)  # type: ignore[arg-type]
        model = seeded_model(config).train()
        with torch.no_grad():
            output = model(window.pc0, window.pc0_batch, window.pc1, window.pc1_batch, 1, window.history)
            for loss in ("deflow", "deltaflow"):
                objective = choose_objective(loss, model, config.invalid_points, config.seflow)  # type: ignore[arg-type]
                found[f"{scheme}/{loss}"] = round(float(objective(window, output)), 3)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--batch-sizes", default="1,2", help="batch sizes of the memory estimate (copies of the window)")
    parser.add_argument("--memory-only", dest="timed", action="store_false", help="the memory estimate alone, no timing")
    args = parser.parse_args()
    sizes = [int(b) for b in args.batch_sizes.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        window = excerpt_batch(Path(tmp) / "store", args.frames)
        pair = excerpt_batch(Path(tmp) / "store", 2)
        windows = {b: excerpt_batch(Path(tmp) / "store", args.frames, copies=b) for b in sizes}
        pairs = {b: excerpt_batch(Path(tmp) / "store", 2, copies=b) for b in sizes}
    torch.manual_seed(0)
    deltaflow = build_model(DeltaFlowConfig(name="deltaflow", num_frames=args.frames))
    deflow = build_model(ModelConfig())
    results: dict[str, object] = {}
    for threads in (int(t) for t in args.threads.split(",")) if args.timed else ():
        torch.set_num_threads(threads)
        results[f"{threads}_threads"] = {"deltaflow": measure(deltaflow, window, args.repeats), "deflow": measure(deflow, pair, args.repeats)}
    print(json.dumps({
        "benchmark": "deltaflow",
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0], "torch": torch.__version__},
        "points_pc0": len(window.pc0), "points_pc1": len(window.pc1), "frames": args.frames,
        "voxels_per_level": level_voxels(deltaflow, window),
        "loss_at_init": loss_at_init(window, args.frames),
        "timings": results,
        "step_memory_by_batch_size": {b: {"deltaflow": step_memory_mib(deltaflow, windows[b]), "deflow": step_memory_mib(deflow, pairs[b])}
                                      for b in sizes},
    }, indent=2))


if __name__ == "__main__":
    main()
