"""Freed heap memory goes back to the system after a training step (glibc), and the peak is reported."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from deflow_pipeline.training.host_memory import _malloc_trim, peak_rss_mib, release_freed_memory


def _rss_mib() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(not sys.platform.startswith("linux") or _malloc_trim() is None, reason="needs glibc's malloc_trim")
def test_freed_fragmented_heap_memory_is_returned_to_the_system() -> None:
    rng = np.random.default_rng(0)
    # Arrays of ever new sizes under the mmap threshold live in the heap; every 16th stays alive and pins the
    # heap's top, as a training step's surviving tensors do, so freeing the rest does not shrink it by itself.
    arrays = [np.ones(int(rng.integers(8_000, 15_000)), dtype=np.float64) for _ in range(6_000)]  # ~470 MiB
    kept = arrays[::16]
    before_free = _rss_mib()
    del arrays
    freed = _rss_mib()
    release_freed_memory()
    after = _rss_mib()
    assert before_free - freed < 0.5 * (before_free - after)  # freeing alone gave little back, trimming most
    assert before_free - after > 300 and len(kept) == 375
    assert peak_rss_mib() >= before_free - 1
