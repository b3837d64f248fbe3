"""Host memory of a training process: freed heap memory handed back to the system, and the peak so far. Ragged point
sets make every step's allocation sizes new, so glibc's heaps grow for the whole run; ``malloc_trim(0)`` after each
step returns the free pages (docs/decisions.md, Training). Elsewhere (not glibc) it does nothing.
"""

from __future__ import annotations

import ctypes
import functools
import resource
import sys
from typing import Any


@functools.cache
def _malloc_trim() -> Any:
    """glibc's ``malloc_trim``, or None where the C library has none (musl, macOS, Windows)."""
    if not sys.platform.startswith("linux"):
        return None
    return getattr(ctypes.CDLL(None), "malloc_trim", None)  # the process's own symbols include its C library


def release_freed_memory() -> None:
    """Give the heap's free pages back to the system (cheap: a few ms on a multi-GiB heap)."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


def peak_rss_mib() -> float:
    """The most resident memory this process has had so far, MiB (Linux reports KiB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


__all__ = ["peak_rss_mib", "release_freed_memory"]
