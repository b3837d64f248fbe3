"""The code version recorded in every artifact: package version plus git commit when run from a checkout."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

#: The package version; pyproject.toml holds the same (a test checks they agree).
__version__ = "0.7.0"


@functools.lru_cache(maxsize=1)
def code_version() -> dict[str, str | bool | None]:
    """``{"package", "git_commit", "git_dirty"}``: the commit of the git checkout this module lives in (None for a wheel)."""
    here = Path(__file__).resolve().parent
    commit: str | None = None
    dirty: bool | None = None
    try:
        commit = _git(here, "rev-parse", "HEAD")
        if commit is not None:
            status = _git(here, "status", "--porcelain", "--untracked-files=no")
            dirty = bool(status)
    except OSError:  # git itself is not installed: the version is still known from the package
        commit = None
    return {"package": __version__, "git_commit": commit, "git_dirty": dirty}


def _git(cwd: Path, *args: str) -> str | None:
    result = subprocess.run(
        ["git", "-C", str(cwd), *args], capture_output=True, text=True, timeout=10, check=False
    )
    return result.stdout.strip() if result.returncode == 0 else None


def library_versions() -> dict[str, str]:
    """Versions of the libraries whose behaviour defines artifact content (labels, ground, file format)."""
    names = ("av2", "numpy", "h5py", "torch")
    versions = {}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def package_version(name: str) -> str:
    """An installed distribution's version, or "absent"."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "absent"
