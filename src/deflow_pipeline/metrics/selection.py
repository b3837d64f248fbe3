"""Which validation holds the best checkpoint: the one rule training keeps best.pt by, shared by every report
that marks it, so that a curve's star and the checkpoint on disk cannot disagree."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from deflow_pipeline.settings.training import LOWER_IS_BETTER


def improves(value: float | None, best: float | None, metric: str) -> bool:
    """Whether a validation scoring ``value`` replaces the best so far (``best`` None: none yet). An undefined value
    (None, NaN) never replaces a defined best, and stands in while none is, so that best.pt always exists."""
    defined = value is not None and not math.isnan(value)
    if best is None:
        return True
    if not defined:
        return False
    assert value is not None
    return value < best if LOWER_IS_BETTER[metric] else value > best


def best_validation(entries: Iterable[dict[str, Any]], metric: str) -> dict[str, Any] | None:
    """The metrics.jsonl validation entry best.pt was saved at (the first best, as training keeps it)."""
    best_entry, best = None, None
    for entry in entries:
        if entry.get("kind") != "val":
            continue
        value = entry.get(metric)
        if improves(value, best, metric):
            best_entry = entry
            best = value if value is not None and not math.isnan(value) else None
    return best_entry


__all__ = ["LOWER_IS_BETTER", "best_validation", "improves"]
