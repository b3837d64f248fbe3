"""A training run's ``metrics.jsonl``: one JSON object per line (start, train step, validation), append-only.

A resumed run first cuts the log back to the checkpoint it resumes from and then rewrites the rest, so the
log of an interrupted and resumed run equals that of an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from deflow_pipeline.store import atomic_write_text, json_text

log = logging.getLogger(__name__)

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

    kept = [json_text(entry, indent=None) for entry in _entries(path) if keep(entry)]
    atomic_write_text(path, "".join(line + "\n" for line in kept))


def rewrite_intact(path: Path) -> int:
    """Rewrite the log from its entries alone (lines that are not entries dropped); return how many were dropped."""
    text = path.read_text(errors="replace")
    kept = [json_text(entry, indent=None) + "\n" for entry in _entries(path)]
    atomic_write_text(path, "".join(kept))
    return sum(1 for line in text.splitlines() if line.strip()) - len(kept)


def read_metrics(artifact_path: Path) -> list[dict[str, Any]]:
    """Every entry of a train artifact's metrics log, in order (none if it has no log)."""
    path = Path(artifact_path) / METRICS_FILE
    return _entries(path) if path.is_file() else []


def _entries(path: Path) -> list[dict[str, Any]]:
    """The log's entries; a line that is not one (torn by a kill mid-write, garbage appended) is left out with a
    warning, never a reason to lose the run: the checkpoints, not the log, hold the training."""
    entries, bad = [], 0
    for line in path.read_text(errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except ValueError:
            entry = None
        if isinstance(entry, dict) and isinstance(entry.get("step"), int) and isinstance(entry.get("kind"), str):
            entries.append(entry)
        else:
            bad += 1
    if bad:
        log.warning("%s: %d line(s) are not log entries (left out)", path, bad)
    return entries


__all__ = ["METRICS_FILE", "append_metrics", "read_metrics", "rewrite_intact", "truncate_metrics"]
