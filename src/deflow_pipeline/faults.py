"""Deterministic faults, for the tests of what a killed run leaves behind (a power cut, an OOM kill, ``scancel``).

``DEFLOW_FAULT=<point>:<n>`` makes the process SIGKILL itself the n-th time it passes ``<point>``: ``group-written``
(a group written into a per-log file's temporary) or ``checkpoint-saved`` (a training's ``last.pt``). Unset, as
always outside those tests, :func:`fault_point` returns at once.
"""

from __future__ import annotations

import os
import signal
from collections import Counter

FAULT_VARIABLE = "DEFLOW_FAULT"
FAULT_POINTS = ("group-written", "checkpoint-saved")
_passed: Counter[str] = Counter()


def fault_point(point: str) -> None:
    """Die here if ``DEFLOW_FAULT`` names this point and this is the n-th pass."""
    spec = os.environ.get(FAULT_VARIABLE)
    if not spec:
        return
    name, _, count = spec.partition(":")
    if name not in FAULT_POINTS:
        raise ValueError(f"{FAULT_VARIABLE}={spec!r}: the fault points are {', '.join(FAULT_POINTS)}")
    if name != point:
        return
    _passed[point] += 1
    if _passed[point] == int(count or 1):
        os.kill(os.getpid(), signal.SIGKILL)


__all__ = ["FAULT_POINTS", "FAULT_VARIABLE", "fault_point"]
