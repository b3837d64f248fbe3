"""How long the command line takes to start; prints one JSON object.

Each command runs in a fresh interpreter, ``--repeats`` times (the median is reported, in seconds): the help,
a stage's help, the artifact listing and a train dry run, beside ``import torch`` alone, the cost the
torch-free settings layer keeps out of them. On a loaded machine every number grows; compare them with
each other, in one run.

    python bench/startup.py [--repeats 5] [--store artifacts]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

CLI = [sys.executable, "-m", "deflow_pipeline"]


def _seconds(command: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        subprocess.run(command, capture_output=True, check=False)
        times.append(time.perf_counter() - started)
    return round(statistics.median(times), 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--store", type=Path, default=Path("artifacts"))
    args = parser.parse_args()
    store = ["--store", str(args.store)]
    commands = {
        "python (empty)": [sys.executable, "-c", "pass"],
        "import torch": [sys.executable, "-c", "import torch"],
        "deflow-pipeline --help": [*CLI, "--help"],
        "deflow-pipeline train --help": [*CLI, "train", "--help"],
        "deflow-pipeline artifacts": [*CLI, *store, "artifacts"],
        "deflow-pipeline preprocess --dry-run (av2-sample/val)": [*CLI, *store, "preprocess", "--dataset", "av2-sample", "--split", "val", "--dry-run"],
    }
    print(json.dumps({name: _seconds(command, args.repeats) for name, command in commands.items()}, indent=1))


if __name__ == "__main__":
    main()
