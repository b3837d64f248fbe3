"""The official av2 scene-flow mask archive (test split): ``<log_id>/<timestamp_ns>.feather`` members in a zip, each
one boolean column over the rows of sweep file t0. Read here only (infer's submission, export-osf's eval masks)."""

from __future__ import annotations

import functools
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.errors import InputError


def check_mask_file(path: Path) -> Path:
    """The official av2 mask archive, or a clear error if it is not one."""
    if not path.is_file():
        raise InputError(path, "mask_file not found (the official av2 scene-flow mask archive, a .zip)")
    if not zipfile.is_zipfile(path):
        raise InputError(path, "mask_file is not a zip archive")
    with zipfile.ZipFile(path) as masks:
        if not any(name.endswith(".feather") for name in masks.namelist()):
            raise InputError(path, "holds no masks (<log_id>/<timestamp_ns>.feather): a submission would be empty")
    return path


@dataclass(frozen=True)
class MaskArchive:
    """The archive at ``path``: which pairs it evaluates, and each one's mask."""

    path: Path

    def __post_init__(self) -> None:
        check_mask_file(self.path)

    @functools.cached_property
    def frames(self) -> set[tuple[str, int]]:
        """``(log_id, t0)`` of every mask."""
        with zipfile.ZipFile(self.path) as masks:
            names = [name for name in masks.namelist() if name.endswith(".feather")]
        wanted = set()
        for name in names:
            log_id, _, stem = name.rpartition("/")
            if not stem[: -len(".feather")].isdigit():
                raise InputError(self.path, f"member {name!r} is not <log_id>/<timestamp_ns>.feather")
            wanted.add((log_id.rpartition("/")[2], int(stem[: -len(".feather")])))
        return wanted

    def mask(self, log_id: str, timestamp_ns: int, num_rows: int) -> NDArray[np.bool_]:
        """The mask of pair ``log_id``/``timestamp_ns`` over the ``num_rows`` rows of its sweep file."""
        import pandas as pd  # a stage's library: the references that check an archive load no table reader
        with zipfile.ZipFile(self.path) as masks:
            name = next((n for n in masks.namelist() if n == f"{log_id}/{timestamp_ns}.feather"
                         or n.endswith(f"/{log_id}/{timestamp_ns}.feather")), None)
            if name is None:
                raise InputError(self.path, f"has no mask of {log_id}/{timestamp_ns}")
            mask = pd.read_feather(masks.open(name)).to_numpy().astype(bool).ravel()
        if len(mask) != num_rows:
            raise InputError(self.path, f"mask of {log_id}/{timestamp_ns} has {len(mask)} rows, the sweep {num_rows}")
        return mask


__all__ = ["MaskArchive", "check_mask_file"]
