"""Benchmark the HDF5 codecs for pair files side by side on the real excerpt pair; prints one JSON object.

The excerpt's labelled val pair (99k-point sweeps, ~78k non-ground points each) is preprocessed once, then
written --pairs times into one file per codec with the pair files' own writer, and read back with the
loader's reader. Per codec: write ms/pair, read pairs/s (one process, warm page cache), MiB per pair.

    python bench/codecs.py [--pairs 40] [--repeats 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import h5py

from deflow_pipeline.contracts.logfile import COMPRESSIONS, dataset_options
from deflow_pipeline.contracts.pairs import KNOWN_PARTS, iter_pairs, read_pair, write_log_pairs
from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
from deflow_pipeline.store import Store
from deflow_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]


def excerpt_pair(root: Path):  # type: ignore[no-untyped-def]
    run = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(Store(root / "store"), REPO / "data_manifest.yaml"))
    (path,) = sorted((run.artifact_path / "data").glob("*.h5"))
    return next(iter_pairs(path, parts=KNOWN_PARTS))  # every row's labels too: what the writer writes


def measure(pair, compression: str, folder: Path, pairs: int, repeats: int) -> dict[str, float]:  # type: ignore[no-untyped-def]
    step = pair.sweep1.timestamp_ns - pair.sweep0.timestamp_ns  # copies that chain: copy k's t1 is copy k+1's t0

    def at(sweep, k):  # type: ignore[no-untyped-def]
        return dataclasses.replace(sweep, timestamp_ns=pair.sweep0.timestamp_ns + k * step)

    copies = [dataclasses.replace(pair, sweep0=at(pair.sweep0, k), sweep1=at(pair.sweep1, k + 1)) for k in range(pairs)]
    path = folder / f"{compression}.h5"
    write_s, read_s = [], []
    for _ in range(repeats):
        path.unlink(missing_ok=True)
        started = time.perf_counter()
        rows = write_log_pairs(path, {"schema_version": 1, "log_id": pair.log_id}, copies, compression)  # type: ignore[arg-type]
        write_s.append(time.perf_counter() - started)
        with h5py.File(path, "r") as handle:
            started = time.perf_counter()
            for row in rows:
                read_pair(path, str(row["timestamp_ns_0"]), handle)
            read_s.append(time.perf_counter() - started)
    return {"write_ms_per_pair": round(1000 * min(write_s) / pairs, 2), "read_pairs_per_s": round(pairs / min(read_s), 1),
            "mib_per_pair": round(path.stat().st_size / pairs / 2**20, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        pair = excerpt_pair(Path(folder))
        results = {}
        for compression in COMPRESSIONS:
            try:
                dataset_options(compression)  # type: ignore[arg-type]
            except Exception as error:  # noqa: BLE001 - a codec whose plugin is absent is reported, not fatal
                results[compression] = {"unavailable": str(error)}
                continue
            results[compression] = measure(pair, compression, Path(folder), args.pairs, args.repeats)
    print(json.dumps({"points_pc0": int(len(pair.pc0_ego1_m)), "points_pc1": int(len(pair.pc1_ego1_m)),
                      "pairs": args.pairs, "codecs": results}, indent=2))


if __name__ == "__main__":
    main()
