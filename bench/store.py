"""What the store's integrity checks cost; prints one JSON object.

- SHA-256 speed (MiB/s) on a file in the page cache: what `deflow-pipeline verify` and any re-hash cost;
- the cheap check (size and modification time, the check every run and every consumer makes) per file;
- a re-hash after a file's time changed (a copy, a touch, an edit).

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
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
