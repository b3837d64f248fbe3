"""A run's log: rows of metrics.jsonl, each saying when it was written, and the tracker's curves beside them."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from deflow_pipeline.contracts.metrics_log import append_metrics
from deflow_pipeline.store import utc_now
from deflow_pipeline.training.tracking import Tracker


class RunLog:
    """Written by rank 0 only (the others hold none)."""

    def __init__(self, metrics_path: Path, tracker: Tracker | None) -> None:
        self.metrics_path, self.tracker = metrics_path, tracker
        self.started = time.monotonic()

    def row(self, entry: dict[str, Any]) -> None:
        """One metrics.jsonl row, stamped with the wall time and the seconds since this process began."""
        append_metrics(self.metrics_path, {**entry, "wall_time": utc_now(), "elapsed_s": round(time.monotonic() - self.started, 3)})

    def curves(self, prefix: str, values: dict[str, float], step: int) -> None:
        if self.tracker is not None:
            self.tracker.log({f"{prefix}/{name}": value for name, value in values.items()}, step)

    def close(self) -> None:
        if self.tracker is not None:
            self.tracker.close()


__all__ = ["RunLog"]
