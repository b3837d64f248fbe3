"""The optional parts of an install (pyproject's extras) and the settings that need them, checked before a run
starts. A setting whose package is missing fails at once, at a dry run, a submission or the start of a
pipeline, naming the extra and how to install it, instead of on a cluster node after queueing, and leaves no
artifact folder behind (nothing has been opened yet). Whether a package is there is asked without importing it.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterable
from dataclasses import dataclass

from deflow_pipeline.errors import ConfigError


@dataclass(frozen=True)
class Needs:
    """A setting that needs a package of an extra."""

    setting: str  # as a user wrote it, e.g. "tracking.wandb: true"
    extra: str  # pyproject's extra that installs it: tracking, seflow, viewer
    module: str  # the name it is imported by


def installed(module: str) -> bool:
    """Whether ``module`` can be imported here (found, not imported)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(what: str, needs: Iterable[Needs]) -> None:
    """Refuse ``what`` (a stage run, a pipeline step) when a package its settings need is not installed: every
    missing one at once, and the one command that installs them."""
    missing = [need for need in needs if not installed(need.module)]
    if not missing:
        return
    extras = ",".join(sorted({need.extra for need in missing}))
    found = "; ".join(f"{need.setting} needs the {need.module} package" for need in missing)
    raise ConfigError(f"{what}: {found} (the '{extras}' extra), which is not installed here: run "
                      f"`make extras EXTRAS={extras}` in this checkout (or pip install -e '.[{extras}]'), then again")


__all__ = ["Needs", "installed", "require"]
