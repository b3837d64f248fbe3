"""Progress of a long stage: a bar on a terminal; in a log file (a SLURM job), where ``\\r`` updates are unreadable, a
line every ``interval_s`` seconds and at the end, with the rate, the ETA and the stage's own figures:

    [train] 120/180 steps (66.7 %), 2.31 steps/s, elapsed 0:00:52, ETA 0:00:26, loss 0.4123, lr 0.0004
"""

from __future__ import annotations

import datetime as dt
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, TextIO

from tqdm import tqdm

ProgressMode = Literal["bar", "lines", "off"]
#: Seconds between two progress lines in a log, by default.
DEFAULT_INTERVAL_S = 30.0


def progress_mode(requested: bool | None, stream: TextIO | None = None) -> ProgressMode:
    """--progress/--no-progress, else a bar on a terminal and lines elsewhere."""
    stream = stream or sys.stderr
    if requested is False:
        return "off"
    return "bar" if stream.isatty() else "lines"


@dataclass
class Progress:
    """Counts ``total`` units of work; see the module docstring. Use as a context manager."""

    total: int
    desc: str
    unit: str
    mode: ProgressMode = "off"
    interval_s: float = DEFAULT_INTERVAL_S
    initial: int = 0
    stream: TextIO | None = None
    clock: Callable[[], float] = time.monotonic  # seconds; a test gives its own

    def __post_init__(self) -> None:
        self.done = self._printed = self.initial
        self.started = self._last_line = self.clock()
        self.figures: dict[str, Any] = {}
        self._bar = tqdm(total=self.total, initial=self.initial, desc=self.desc, unit=self.unit, file=self.stream,
                         disable=self.mode != "bar")

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def update(self, count: int = 1, **figures: Any) -> None:
        """``count`` more units done; ``figures`` (loss=..., lr=...) shown beside the counts."""
        self.done += count
        self.figures.update(figures)
        self._bar.update(count)
        if figures:
            self._bar.set_postfix({key: _short(value) for key, value in figures.items()}, refresh=False)
        if self.mode == "lines" and self.clock() - self._last_line >= self.interval_s:
            self._line()

    def close(self) -> None:
        if self.mode == "lines" and self.done != self._printed:
            self._line()  # the final count, unless the last line said it already
        self._bar.close()

    def line(self) -> str:
        """The progress line as it would be written now."""
        elapsed = self.clock() - self.started
        rate = (self.done - self.initial) / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else None
        share = f" ({100 * self.done / self.total:.1f} %)" if self.total else ""
        parts = [f"[{self.desc}] {self.done}/{self.total} {self.unit}s{share}", f"{rate:.3g} {self.unit}s/s",
                 f"elapsed {_clock(elapsed)}", f"ETA {_clock(left) if left is not None else '?'}"]
        parts += [f"{key} {_short(value)}" for key, value in self.figures.items()]
        return ", ".join(parts)

    def _line(self) -> None:
        print(self.line(), file=self.stream or sys.stderr, flush=True)
        self._last_line, self._printed = self.clock(), self.done


def _clock(seconds: float) -> str:
    return str(dt.timedelta(seconds=round(seconds)))


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


__all__ = ["DEFAULT_INTERVAL_S", "Progress", "ProgressMode", "progress_mode"]
