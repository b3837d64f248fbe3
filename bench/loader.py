"""Benchmark the training data loader; prints one JSON object.

1. Throughput: real-size pairs (the AV2 excerpt's sweeps tiled into --logs logs of --sweeps sweeps,
   preprocessed with the default settings) read through ``PairDataset`` + ``collate_pairs`` in a torch
   DataLoader, batches of --batch pairs, with 0 (in the main process), 1, 2 and 4 worker processes; then
   windows of --frames frames (the pair and its history, each frame moved into the ego frame of t1).
2. Memory at AV2 scale: an index of 110,000 pairs (the real pairs repeated under 700 log ids) against one of
   1,000: the dataset object's own size (tracemalloc), and each DataLoader worker's unique memory (USS)
   after it has read pairs, measured with psutil.

    python bench/loader.py [--logs 2] [--sweeps 21] [--batch 4] [--epochs 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import tracemalloc
import warnings
from pathlib import Path

import pandas as pd
import psutil
from tiled import tile_log  # bench/tiled.py, beside this script
from torch.utils.data import DataLoader

from deflow_pipeline.batches import PairDataset, collate_pairs
from deflow_pipeline.contracts.pairs import INDEX_FILE, read_index
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
SOURCE_LOG = REPO / "data/av2-sample/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def build(root: Path, logs: int, sweeps: int, compression: str) -> Path:
    for k in range(logs):
        tile_log(SOURCE_LOG, root / "sensor" / "val", f"bench-log-{k:03d}", sweeps, first_sweep=10 * k)
    manifest = root / "data_manifest.yaml"
    manifest.write_text("schema_version: 1\ndatasets:\n  bench:\n    kind: av2-sensor\n    root: .\n    splits: [val]\n")
    config = PreprocessConfig(dataset="bench", split="val", compression=compression)  # type: ignore[arg-type]
    run = preprocess(config, Workspace.at(Store(root / "store"), manifest))
    assert run.status == "complete", run.failed
    return run.artifact_path


def throughput(dataset: PairDataset, workers: int, batch: int, epochs: int) -> float:
    order = list(range(len(dataset)))
    batches = [order[i : i + batch] for i in range(0, len(order) - batch + 1, batch)]
    loader = DataLoader(dataset, batch_sampler=batches * epochs, collate_fn=collate_pairs, num_workers=workers)
    iterator = iter(loader)
    next(iterator)  # workers started and warm
    started, pairs = time.perf_counter(), 0
    for item in iterator:
        pairs += item.batch_size
    return pairs / (time.perf_counter() - started)


def scaled_copy(artifact: Path, folder: Path, pairs: int) -> Path:
    """An artifact folder whose index lists ``pairs`` pairs: the real ones repeated under 700 log ids."""
    folder.mkdir(parents=True)
    (folder / "data").symlink_to(artifact / "data")
    index = read_index(artifact)
    rows = index.iloc[[k % len(index) for k in range(pairs)]].reset_index(drop=True)
    rows["log_id"] = [f"{k % 700:04d}-{log}" for k, log in enumerate(rows["log_id"])]
    rows["timestamp_ns_0"] = rows["timestamp_ns_0"] + pd.Series(range(pairs))
    rows.to_parquet(folder / INDEX_FILE, index=False)
    return folder


def dataset_bytes(path: Path) -> int:
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    dataset = PairDataset(path)
    size = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    del dataset
    return size


def worker_uss_mib(path: Path, workers: int = 2, batches: int = 8) -> float:
    """Mean unique memory of the DataLoader workers after each has read a few batches."""
    dataset = PairDataset(path)
    loader = DataLoader(dataset, batch_sampler=[[k] for k in range(batches)], collate_fn=collate_pairs,
                        num_workers=workers, persistent_workers=True, prefetch_factor=1)
    iterator = iter(loader)
    for _ in range(batches - workers):
        next(iterator)
    children = psutil.Process().children(recursive=True)
    uss = [child.memory_full_info().uss / 2**20 for child in children]
    del iterator, loader
    return sum(uss) / len(uss)


warnings.filterwarnings("ignore", message="This DataLoader will create")  # 4 workers on 2 cores, on purpose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--logs", type=int, default=2)
    parser.add_argument("--sweeps", type=int, default=21)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--workers", default="0,1,2,4")
    parser.add_argument("--frames", type=int, default=5, help="frames of a window (DeltaFlow and Flow4D read 5)")
    parser.add_argument("--window-workers", default="1,2")
    parser.add_argument("--compression", default=PreprocessConfig.model_fields["compression"].default)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        artifact = build(Path(tmp) / "data", args.logs, args.sweeps, args.compression)
        dataset = PairDataset(artifact)
        rates = {str(w): round(throughput(dataset, int(w), args.batch, args.epochs), 1) for w in args.workers.split(",")}
        windows = PairDataset(artifact, num_frames=args.frames)
        window_rates = {str(w): round(throughput(windows, int(w), args.batch, args.epochs), 1) for w in args.window_workers.split(",")}
        scaled = {n: scaled_copy(artifact, Path(tmp) / f"scaled-{n}", n) for n in (1_000, 110_000)}
        memory = {str(n): {"dataset_kib": round(dataset_bytes(path) / 1024, 1), "worker_uss_mib": round(worker_uss_mib(path), 1)}
                  for n, path in scaled.items()}
        sample = next(iter(PairDataset(artifact)))
        shutil.rmtree(Path(tmp) / "scaled-110000")
    print(json.dumps({
        "benchmark": "loader",
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
        "compression": args.compression, "pairs": len(dataset), "points_pc0": int(len(sample["pair"].pc0_ego1_m)),
        "points_pc1": int(len(sample["pair"].pc1_ego1_m)),
        "batch": args.batch, "pairs_per_s_by_workers": rates, "memory_by_index_size": memory,
        "frames": args.frames, "windows": len(windows), "windows_per_s_by_workers": window_rates,
    }, indent=2))


if __name__ == "__main__":
    main()
