"""One check of a machine's GPU throughput for this project; prints one JSON object (also written to --out).

1. The paper configuration (0.2 m pillars, ±51.2 m, 4 GRU iterations) on the real AV2 excerpt pair:
   inference pairs/s at batch 1 (the paper's FPS) and training pairs/s (forward, backward, Adam step) at
   --batch pairs, each with its peak GPU memory, in fp32 and bf16 autocast, with torch.compile off and on.
2. Two time-limited trainings with the train stage itself (the recommended recipe's settings, no validation):
   on the excerpt pair and on the demo dataset's train split; each is stopped after --train-seconds by the
   preemption signal (SIGUSR1), as a cluster would, and reports its steps, pairs/s and loss.

What needs CUDA (bf16, compile, GPU memory) is reported as skipped on a machine without it, so the same
command runs, shorter, on a laptop: ``bench/gpu_check.sh --quick``; ``--model-from pipelines/demo.yaml`` takes a
pipeline file's (smaller) model instead of the paper's, which is how the test suite runs the check's logic in
seconds. Paper (RTX 3090, 0.2 m): 20.49 FPS, 2,878 MiB.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import torch

from deflow_pipeline.batches import PairDataset, collate_pairs
from deflow_pipeline.contracts.metrics_log import read_metrics
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.model.config import DeltaFlowConfig, ModelConfig
from deflow_pipeline.model.losses import batch_loss
from deflow_pipeline.model.registry import build_model
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.stages.synth import synth
from deflow_pipeline.stages.train import TrainConfig, train
from deflow_pipeline.store import Store
from deflow_pipeline.version import code_version
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
PAPER = {"gpu": "RTX 3090", "voxel_size_m": 0.2, "fps": 20.49, "memory_mib": 2878}
SKIPPED = "skipped: needs CUDA"


def timed(device: torch.device, function: Any, warmup: int, iterations: int) -> tuple[float, float | None]:
    """Seconds per call (mean after ``warmup`` calls) and peak GPU memory (MiB) over the timed calls."""
    for _ in range(warmup):
        function()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    started = time.perf_counter()
    for _ in range(iterations):
        function()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = (time.perf_counter() - started) / iterations
    return seconds, (torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None)


def throughput(pair: dict[str, Any], model_config: ModelConfig | DeltaFlowConfig, device: torch.device, bf16: bool, compiled: bool,
               batch: int, warmup: int, iterations: int) -> dict[str, Any]:
    torch.manual_seed(0)
    model = build_model(model_config).to(device)
    network = torch.compile(model) if compiled else model
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-4)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
    # A multi-frame model: the window at a log's start (the excerpt has one pair), its history pc0 repeated.
    pair = {**pair, "history": [pair["pair"].pc0_ego1_m] * (model_config.num_frames - 2)}
    one, many = collate_pairs([pair]).to(device), collate_pairs([pair] * batch).to(device)

    def infer() -> None:
        with torch.no_grad(), autocast:
            network(one.pc0, one.pc0_batch, one.pc1, one.pc1_batch, 1, one.history)

    def step() -> None:
        with autocast:
            output = network(many.pc0, many.pc0_batch, many.pc1, many.pc1_batch, batch, many.history)
            loss = batch_loss("deflow", output.flow_residual_m.float(), many.labels.flow_residual_m, output.in_range & many.labels.is_valid,
                              many.labels.category, many.pc0_batch, batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    model.eval()
    infer_s, infer_mib = timed(device, infer, warmup, iterations)
    model.train()
    step_s, step_mib = timed(device, step, warmup, iterations)
    return {"inference_pairs_per_s": round(1 / infer_s, 2), "inference_peak_mib": _round(infer_mib),
            "train_pairs_per_s": round(batch / step_s, 2), "train_peak_mib": _round(step_mib), "train_batch": batch}


class _Preemption:
    """SIGUSR1 to this process ``seconds`` after the start, then every half second until the training returns: the
    stage takes the signal only once its loop runs (its setup can outlast ``seconds`` on a loaded machine), and a
    signal that comes before is ignored here instead of ending the process (Python's default for SIGUSR1)."""

    def __init__(self, seconds: float) -> None:
        self.seconds, self.done = seconds, threading.Event()

    def _send(self) -> None:
        if not self.done.wait(self.seconds):
            while not self.done.is_set():
                os.kill(os.getpid(), signal.SIGUSR1)
                self.done.wait(0.5)

    def __enter__(self) -> _Preemption:
        self.previous = signal.signal(signal.SIGUSR1, signal.SIG_IGN)
        self.thread = threading.Thread(target=self._send, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.done.set()
        self.thread.join()
        signal.signal(signal.SIGUSR1, self.previous)


def timed_training(name: str, data: str, workspace: Workspace, device: str, seconds: float, batch: int,
                   model_config: ModelConfig | DeltaFlowConfig) -> dict[str, Any]:
    """The train stage on ``data`` (recommended recipe, no validation), stopped by SIGUSR1 after ``seconds``."""
    recipe = TrainConfig.load(REPO / "pipelines" / "recommended.yaml")
    config = TrainConfig.model_validate({**recipe.to_dict(), "train_data": data, "val_data": None, "epochs": 1000,
                                         "model": model_config.model_dump(mode="json"),
                                         "effective_batch_size": batch, "batch_size_per_device": batch, "log_every_steps": 1})
    started = time.perf_counter()
    with _Preemption(seconds):
        run = train(config, workspace, RunOptions(device=device, workers=None if device != "cpu" else 0))
    wall_s = time.perf_counter() - started
    rows = [row for row in read_metrics(run.artifact_path) if row["kind"] == "train"]
    steps = rows[-1]["step"] if rows else 0
    return {"data": name, "stopped_by_signal": run.interrupted, "wall_s": round(wall_s, 1), "steps": steps,
            "pairs": steps * batch, "pairs_per_s": round(steps * batch / wall_s, 2),
            "loss_first": rows[0]["loss"] if rows else None, "loss_last": rows[-1]["loss"] if rows else None,
            "gpu_memory_peak_mib": max((row.get("gpu_memory_peak_mib", 0) for row in rows), default=None) if device != "cpu" else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda")
    parser.add_argument("--quick", action="store_true", help="few iterations, short trainings (the CPU test)")
    parser.add_argument("--batch", type=int, default=None, help="training pairs per step [16 on CUDA, 2 on CPU]")
    parser.add_argument("--train-seconds", type=float, default=None, help="each timed training [120; 5 with --quick]")
    parser.add_argument("--data-manifest", type=Path, default=REPO / "data_manifest.yaml")
    parser.add_argument("--demo-dataset", default="demo", help="the synthetic dataset of the second training")
    parser.add_argument("--store", type=Path, default=None, help="where the data is made [a temporary folder]")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument("--model-from", type=Path, default=None,
                        help="a pipeline file whose train section's model is measured [the paper's model]")
    args = parser.parse_args()
    model_config = TrainConfig.load(args.model_from).model if args.model_from else ModelConfig()
    cuda = torch.cuda.is_available() and args.device != "cpu"
    device = torch.device("cuda" if cuda else "cpu")
    batch = args.batch or (16 if cuda else 2)
    warmup, iterations = (1, 2) if args.quick else ((5, 20) if cuda else (1, 3))
    train_seconds = args.train_seconds or (5.0 if args.quick else 120.0)
    result: dict[str, Any] = {
        "check": "gpu", "device": torch.cuda.get_device_name(device) if cuda else "cpu", "torch": torch.__version__,
        "cuda": torch.version.cuda, "cpus": os.cpu_count(), "code_version": code_version(), "paper": PAPER,
        "model": model_config.model_dump(mode="json")}
    with tempfile.TemporaryDirectory() as tmp:
        store = Store(args.store or Path(tmp) / "store")
        excerpt = Workspace.at(store, REPO / "data_manifest.yaml")
        pair = PairDataset(preprocess(PreprocessConfig(dataset="av2-sample", split="val"), excerpt).artifact_path)[0]
        result["points_pc0"], result["points_pc1"] = int(len(pair["pair"].pc0_ego1_m)), int(len(pair["pair"].pc1_ego1_m))
        for precision in ("fp32", "bf16"):
            for compiled in (False, True):
                key = f"{precision}_compile_{'on' if compiled else 'off'}"
                if (precision == "bf16" or compiled) and not cuda:
                    result[key] = SKIPPED
                    continue
                started = time.perf_counter()
                result[key] = throughput(pair, model_config, device, precision == "bf16", compiled, batch, warmup, iterations)
                result[key]["seconds"] = round(time.perf_counter() - started, 1)
        demo = Workspace.at(store, args.data_manifest)
        synth(args.demo_dataset, demo, RunOptions(jobs=min(8, os.cpu_count() or 1)))
        preprocess(PreprocessConfig(dataset=args.demo_dataset, split="train"), demo, RunOptions(jobs=min(8, os.cpu_count() or 1)))
        # The excerpt's one pair is no training window of a multi-frame model: it trains on the demo logs only.
        result["training"] = ([timed_training("av2-sample/val", "av2-sample/val", excerpt, device.type, train_seconds, 1, model_config)]
                              if model_config.num_frames == 2 else []) + [
            timed_training(f"{args.demo_dataset}/train", f"{args.demo_dataset}/train", demo, device.type, train_seconds, batch,
                           model_config)]
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 1)


if __name__ == "__main__":
    sys.exit(main())
