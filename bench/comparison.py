"""Comparing trained runs fairly: a model's seeds as a mean and a spread, verdicts read against that spread, and
how much a run's validation still swings from one epoch to the next.

A difference between two models means something only when it is larger than what changing the seed alone
does to one of them; these are the small pure functions the benchmark's report reads its verdicts from.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

Verdict = Literal["holds beyond the spread", "same direction within it", "does not hold"]


@dataclass(frozen=True)
class SeedSummary:
    """One metric of one model over its seeds (values in the metric's unit, metres for an EPE)."""

    values: tuple[float, ...]  # one per seed, in seed order

    @property
    def mean(self) -> float:
        return statistics.fmean(self.values)

    @property
    def std(self) -> float:
        """The sample standard deviation (n - 1): an estimate of the seed-to-seed scatter, 0 for one seed."""
        return statistics.stdev(self.values) if len(self.values) > 1 else 0.0

    @property
    def spread(self) -> float:
        """The largest difference between two seeds (max - min)."""
        return max(self.values) - min(self.values)


def seed_spread(summaries: Iterable[SeedSummary]) -> float:
    """The largest seed spread among the models that have at least two seeds (0 when none has)."""
    return max((s.spread for s in summaries if len(s.values) > 1), default=0.0)


def better_verdict(mine: float, others: Sequence[float], spread: float) -> Verdict:
    """Whether a lower-is-better score beats every other one: beyond the seed spread, within it, or not at all."""
    margin = min(others) - mine
    if margin > spread:
        return "holds beyond the spread"
    return "same direction within it" if margin > 0 else "does not hold"


#: The parts of av2's 2023 metric a "why" names, each with its short name and whether higher is better.
COMPONENTS = (("EPE/Foreground/Dynamic", "EPE FD", False), ("EPE/Foreground/Static", "EPE FS", False),
              ("EPE/Background/Static", "EPE BS", False), ("Dynamic IoU", "Dynamic IoU", True))


def worse_components(mine: Mapping[str, float], other: Mapping[str, float], relative: float = 0.1) -> list[str]:
    """Where a model that was claimed better is worse than the other, component by component: a "why" for a claim
    that does not hold. A component counts when it is worse by more than ``relative`` of the other's value."""
    found = []
    for metric, short, higher_is_better in COMPONENTS:
        a, b = float(mine[metric]), float(other[metric])
        worse = a < b * (1 - relative) if higher_is_better else a > b * (1 + relative)
        if worse:
            found.append(f"{short} {a:.3f} against {b:.3f}")
    return found


def near_verdict(mine: float, others: Sequence[float], spread: float) -> Literal["yes", "no"]:
    """Whether a score comes within the seed spread of the best of the others."""
    return "yes" if abs(min(others) - mine) <= spread else "no"


def validation_curve(entries: Iterable[dict[str, Any]], metric: str) -> list[float]:
    """A run's metrics.jsonl validations after training steps, in order (a fine-tuning run's step-0 one left out);
    an undefined value is NaN."""
    curve = []
    for entry in entries:
        if entry.get("kind") != "val" or entry.get("step", 0) == 0:
            continue
        value = entry.get(metric)
        curve.append(math.nan if value is None else float(value))
    return curve


def largest_swing(curve: Sequence[float], after: int) -> float:
    """The largest change between consecutive validations from validation ``after`` on (1-based: ``after=2``
    takes the changes 2→3, 3→4, ...): how far a run still moves once past its first validations. NaN if
    there are none to compare or a value is undefined."""
    changes = [abs(b - a) for a, b in zip(curve[after - 1:], curve[after:])]
    return max(changes) if changes and not any(math.isnan(c) for c in changes) else math.nan


__all__ = ["COMPONENTS", "SeedSummary", "Verdict", "better_verdict", "worse_components", "largest_swing", "near_verdict", "seed_spread", "validation_curve"]
