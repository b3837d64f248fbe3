"""A training run's ``metrics.jsonl``: one JSON object per line (start, train step, validation), append-only.

A resumed run first cuts the log back to the checkpoint it resumes from and then rewrites the rest, so the
log of an interrupted and resumed run equals that of an uninterrupted one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from deflow_pipeline.store import atomic_write_text, json_text

METRICS_FILE = "metrics.jsonl"


def append_metrics(path: Path, entry: dict[str, Any]) -> None:
    """One line of strict JSON (a NaN loss is written as null)."""
    with open(path, "a") as handle:
        handle.write(json_text(entry, indent=None) + "\n")


def truncate_metrics(path: Path, step: int) -> None:
    """Keep only what was logged up to the checkpoint we resume from (a start entry at that very step
    belongs to an attempt that died before its next checkpoint): the resumed run rewrites the rest."""
    if not path.is_file():
        return

    def keep(entry: dict[str, Any]) -> bool:
        return entry["step"] < step or (entry["step"] == step and entry["kind"] != "start")

    kept = [line for line in path.read_text().splitlines() if line.strip() and keep(json.loads(line))]
    atomic_write_text(path, "".join(line + "\n" for line in kept))


def read_metrics(artifact_path: Path) -> list[dict[str, Any]]:
    """Every entry of a train artifact's metrics log, in order (none if it has no log)."""
    path = Path(artifact_path) / METRICS_FILE
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


__all__ = ["METRICS_FILE", "append_metrics", "read_metrics", "truncate_metrics"]
