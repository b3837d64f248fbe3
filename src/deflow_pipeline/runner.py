"""Running a stage's items (logs): in this process or in joblib workers, each one guarded.

A failing item records its error in its item record and never stops the others; the stage reports the
failures and exits non-zero at the end.
"""

from __future__ import annotations

import logging
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from joblib import Parallel, delayed
from tqdm import tqdm

from deflow_pipeline.errors import PipelineError
from deflow_pipeline.store import Artifact

log = logging.getLogger(__name__)
Outcome = tuple[str, "str | None"]  # (item, error message or None)


def guarded(artifact: Artifact, item: str, work: Callable[[], tuple[list[Path], dict[str, Any]]]) -> Outcome:
    """Run ``work`` (which returns the item's files and details) and record the outcome. Never raises."""
    try:
        files, details = work()
        artifact.write_item(item, "done", files=files, details=details)
        return item, None
    except PipelineError as error:  # bad input: the message names the file
        message = f"log {item}: {error}"
        artifact.write_item(item, "failed", error=message)
    except Exception as error:  # a bug: record it with its traceback, keep the other items
        message = f"log {item}: unexpected {type(error).__name__}: {error}"
        artifact.write_item(item, "failed", error=message, details={"traceback": traceback.format_exc()})
    return item, message


def run_all(
    function: Callable[..., Outcome], arguments: Sequence[tuple[Any, ...]], jobs: int, progress: bool, desc: str
) -> list[Outcome]:
    """``function(*args)`` for each argument tuple, in ``jobs`` processes, with a progress bar over items."""
    outcomes: list[Outcome] = []
    with tqdm(total=len(arguments), desc=desc, unit="log", disable=not progress) as bar:
        if jobs == 1 or len(arguments) <= 1:
            results: Iterator[Outcome] = (function(*args) for args in arguments)
        else:
            results = Parallel(n_jobs=jobs, return_as="generator_unordered")(delayed(function)(*args) for args in arguments)
        for item, error in results:
            outcomes.append((item, error))
            if error is not None:
                log.warning("%s failed: %s", item, error)
            bar.update(1)
    return outcomes
