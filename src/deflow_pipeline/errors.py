"""Errors a user can act on.

The CLI prints the message of a :class:`PipelineError` alone, without a traceback: every such error must
say which file (or config key) is wrong and what is wrong with it. Anything else that escapes is a bug.
"""

from __future__ import annotations

import reprlib
from pathlib import Path


class PipelineError(Exception):
    """An error caused by the user's input or environment, with a message that says how."""


class ConfigError(PipelineError):
    """A config file, a data manifest or a command-line option is invalid."""


class NotMadeYet(ConfigError):
    """An input a config names is an artifact not made yet (a split not preprocessed): a dry run can still show the
    config, and a chain makes it first."""


class InputError(PipelineError):
    """An input file or folder (``path``) is missing, unreadable or does not hold what it should (``problem``, a sentence
    fragment: "missing", "has NaN coordinates")."""

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def brief(value: object, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: an error names a bad value, never prints a huge one whole (a
    YAML alias bomb, a crafted checkpoint)."""
    shortener = reprlib.Repr()  # keyword arguments only from Python 3.12
    shortener.maxlevel, shortener.maxdict, shortener.maxlist, shortener.maxtuple, shortener.maxset = 3, 6, 6, 6, 6
    shortener.maxstring = shortener.maxother = limit
    text = shortener.repr(value)  # never the whole repr first: that alone may take gigabytes
    return text if len(text) <= limit else f"{text[:limit]}…"
