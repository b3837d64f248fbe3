"""What the store's integrity checks cost; prints one JSON object.

- SHA-256 speed (MiB/s) on a file in the page cache: what `deflow-pipeline verify` and any re-hash cost;
- the cheap check (size and modification time, the check every run and every consumer makes) per file;
- a re-hash after a file's time changed (a copy, a touch, an edit);
- the scan for symbolic links a stage makes of its artifact before it writes, per 1,000 files;
- the check that a pairs file's group reads nothing from another file (every read pays it), against reading a
  pair, on the real excerpt preprocessed into a temporary store.

    python bench/store.py [--mib 256] [--files 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from deflow_pipeline.store import FileEntry, file_sha256
from deflow_pipeline.store.files import symbolic_links


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mib", type=int, default=256, help="size of the hashed file")
    parser.add_argument("--files", type=int, default=2000, help="files for the cheap check")
    args = parser.parse_args()
    results: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        big = root / "big.bin"
        big.write_bytes(os.urandom(args.mib << 20))
        file_sha256(big)  # into the page cache
        started = time.perf_counter()
        digest = file_sha256(big)
        results["sha256_mib_per_s"] = round(args.mib / (time.perf_counter() - started), 1)

        entries = []
        for k in range(args.files):
            path = root / f"f{k}.bin"
            path.write_bytes(b"x" * 1024)
            stat = path.stat()
            entries.append(FileEntry(path.name, stat.st_size, file_sha256(path), stat.st_mtime_ns))
        started = time.perf_counter()
        assert all(entry.problem(root) is None for entry in entries)
        results["cheap_check_us_per_file"] = round((time.perf_counter() - started) / args.files * 1e6, 2)

        stat = big.stat()
        entry = FileEntry(big.name, stat.st_size, digest, stat.st_mtime_ns - 1)  # its time differs: hashed again
        started = time.perf_counter()
        assert entry.problem(root) is None
        results["rehash_on_changed_time_s_per_gib"] = round((time.perf_counter() - started) / args.mib * 1024, 2)

        started = time.perf_counter()
        assert symbolic_links(root) == []
        results["symlink_scan_ms_per_1000_files"] = round((time.perf_counter() - started) / args.files * 1e6, 2)
        results.update(_hdf5_checks(root / "store"))
    print(json.dumps(results, indent=2))


def _hdf5_checks(store: Path, repeats: int = 20) -> dict[str, float]:
    from deflow_pipeline.contracts.logfile import storage_outside
    from deflow_pipeline.contracts.pairs import open_pairs_file, read_pair
    from deflow_pipeline.stages.preprocess import PreprocessConfig, preprocess
    from deflow_pipeline.workspace import Workspace

    manifest = Path(__file__).resolve().parents[1] / "data_manifest.yaml"
    run = preprocess(PreprocessConfig(dataset="av2-sample", split="val"), Workspace.at(store, manifest))
    (path,) = sorted((run.artifact_path / "data").glob("*.h5"))
    with open_pairs_file(path) as handle:
        (first, second) = sorted(handle, key=int)
        read_pair(path, first, handle)
        started = time.perf_counter()
        for _ in range(repeats):
            read_pair(path, first, handle)  # two groups, each checked
        pair_ms = (time.perf_counter() - started) / repeats * 1e3
        started = time.perf_counter()
        for _ in range(repeats):
            assert storage_outside(handle, first) is None and storage_outside(handle, second) is None
        check_ms = (time.perf_counter() - started) / repeats / 2 * 1e3
    return {"read_pair_ms": round(pair_ms, 2), "storage_check_ms_per_group": round(check_ms, 3)}


if __name__ == "__main__":
    main()
