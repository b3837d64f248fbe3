"""The official av2 scene-flow mask archive (test split): ``<log_id>/<timestamp_ns>.feather`` members in a zip."""

from __future__ import annotations

import zipfile
from pathlib import Path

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


__all__ = ["check_mask_file"]
