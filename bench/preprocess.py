"""Benchmark the preprocess stage on realistic logs; prints one JSON object.

Logs are copies of the real AV2 excerpt under new ids, its two sweeps (99k points each) repeated to
--sweeps sweeps at real lidar timestamps of its pose and annotation files. Measures seconds per pair in
one process (best of --repeats), wall time with --jobs workers, and peak resident memory.

    python bench/preprocess.py [--logs 4] [--sweeps 30] [--jobs 2] [--repeats 3]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tiled import tile_log  # bench/tiled.py, beside this script

from deflow_pipeline.datasets import Shard
from deflow_pipeline.kernel import RunOptions
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]
SOURCE_LOG = REPO / "data/av2-sample/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def build(root: Path, num_logs: int, num_sweeps: int) -> Path:
    for k in range(num_logs):
        tile_log(SOURCE_LOG, root / "sensor" / "val", f"bench-log-{k:03d}", num_sweeps, first_sweep=10 * k)
    manifest = root / "data_manifest.yaml"
    manifest.write_text(
        "schema_version: 1\ndatasets:\n  bench:\n    kind: av2-sensor\n    root: .\n    splits: [val]\n"
    )
    return manifest


def peak_rss_mib(manifest: Path, store: Path, shard: str) -> float:
    """Peak resident memory of a fresh process that preprocesses one shard of the logs serially."""
    code = (
        "import resource, sys\n"
        "from pathlib import Path\n"
        "from deflow_pipeline.datasets import Shard\n"
        "from deflow_pipeline.kernel import RunOptions\n"
        "from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess\n"
        "from deflow_pipeline.workspace import Workspace\n"
        "preprocess(PreprocessConfig(dataset='bench', split='val'), Workspace.at(sys.argv[2], sys.argv[1]), "
        " RunOptions(shard=Shard.parse(sys.argv[3])))\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
    )
    output = subprocess.run(
        [sys.executable, "-c", code, str(manifest), str(store), shard], check=True, capture_output=True, text=True
    )
    return float(output.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, default=4)
    parser.add_argument("--sweeps", type=int, default=30)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile", action="store_true", help="print the top functions of one log to stderr")
    parser.add_argument("--compression", default=PreprocessConfig.model_fields["compression"].default)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        manifest = build(root / "data", args.logs, args.sweeps)
        config = PreprocessConfig(dataset="bench", split="val", compression=args.compression)
        pairs_per_log = args.sweeps - 1

        # One process, one log: seconds per pair (the first run warms imports and caches).
        one_log = Shard(0, args.logs)
        times = []
        for _ in range(args.repeats + 1):
            started = time.perf_counter()
            preprocess(config, Workspace.at(Store(root / "store1"), manifest), RunOptions(shard=one_log, jobs=1, force=True))
            times.append(time.perf_counter() - started)
        seconds_per_pair = min(times[1:]) / pairs_per_log
        rss_one_process_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

        if args.profile:
            profiler = cProfile.Profile()
            profiler.enable()
            preprocess(config, Workspace.at(Store(root / "store1"), manifest), RunOptions(shard=one_log, jobs=1, force=True))
            profiler.disable()
            pstats.Stats(profiler, stream=sys.stderr).sort_stats("cumulative").print_stats(25)

        # All logs in one process, then with --jobs workers: scaling across cores.
        started = time.perf_counter()
        preprocess(config, Workspace.at(Store(root / "store2"), manifest), RunOptions(jobs=1))
        serial_s = time.perf_counter() - started
        started = time.perf_counter()
        result = preprocess(config, Workspace.at(Store(root / "store3"), manifest), RunOptions(jobs=args.jobs))
        parallel_s = time.perf_counter() - started
        assert result.status == "complete", result.failed
        rss_workers_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        output_mib = result.manifest.size_bytes / 2**20
        # Memory is bounded by one log: a process doing all logs peaks where one doing a single log does.
        rss_one_log_mib = peak_rss_mib(manifest, root / "store4", f"0/{args.logs}")
        rss_all_logs_mib = peak_rss_mib(manifest, root / "store5", "0/1")

    total_pairs = args.logs * pairs_per_log
    print(
        json.dumps(
            {
                "benchmark": "preprocess",
                "compression": args.compression,
                "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
                "logs": args.logs,
                "sweeps_per_log": args.sweeps,
                "points_per_sweep": 99229,
                "seconds_per_pair_one_process": round(seconds_per_pair, 4),
                "pairs_per_second_one_process": round(1 / seconds_per_pair, 2),
                "all_logs_serial_s": round(serial_s, 2),
                f"all_logs_jobs{args.jobs}_s": round(parallel_s, 2),
                "speedup_with_jobs": round(serial_s / parallel_s, 2),
                "pairs_per_second_with_jobs": round(total_pairs / parallel_s, 2),
                "peak_rss_benchmark_process_mib": round(rss_one_process_mib, 1),
                "peak_rss_largest_worker_mib": round(rss_workers_mib, 1),
                "peak_rss_process_one_log_mib": round(rss_one_log_mib, 1),
                f"peak_rss_process_{args.logs}_logs_mib": round(rss_all_logs_mib, 1),
                "output_mib": round(output_mib, 1),
                "output_mib_per_pair": round(output_mib / total_pairs, 2),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
