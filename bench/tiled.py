"""AV2-format logs of any length built from a real log, for tests and benchmarks.

A real AV2 log's annotation file covers many more lidar timestamps than the excerpt ships sweeps for.
:func:`tile_log` writes a log under a new id whose sweeps are the real ones repeated (A, B, A, B, ...) at
the real lidar timestamps of its annotation file (all present in the pose file), so the result is a
well-formed AV2 log with realistic point counts, cuboids and poses. Unchanged files are symlinked.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.feather as feather

from deflow_pipeline.contracts.av2log import ANNOTATIONS_FILE, LIDAR_SUBDIR, MAP_SUBDIR, POSES_FILE


def tile_log(
    source_log_dir: Path,
    dest_split_dir: Path,
    log_id: str,
    num_sweeps: int,
    labelled: bool = True,
    first_sweep: int = 0,
) -> Path:
    """Write ``dest_split_dir/log_id`` with ``num_sweeps`` sweeps; return its folder.

    ``first_sweep`` picks where in the annotated timestamps the log starts. The map folder keeps the
    source's file names (they embed the source log id, which av2's readers accept).
    """
    source_log_dir = Path(source_log_dir)
    annotations = feather.read_table(source_log_dir / ANNOTATIONS_FILE)
    timestamps = np.unique(annotations.column("timestamp_ns").to_numpy())
    if first_sweep + num_sweeps > len(timestamps):
        raise ValueError(f"{source_log_dir}: only {len(timestamps)} annotated timestamps")
    chosen = timestamps[first_sweep : first_sweep + num_sweeps]
    sweeps = sorted((source_log_dir / LIDAR_SUBDIR).glob("*.feather"))

    log_dir = Path(dest_split_dir) / log_id
    lidar_dir = log_dir / LIDAR_SUBDIR
    lidar_dir.mkdir(parents=True, exist_ok=True)
    for k, timestamp in enumerate(chosen):
        _link(sweeps[k % len(sweeps)], lidar_dir / f"{timestamp}.feather")
    _link(source_log_dir / POSES_FILE, log_dir / POSES_FILE)
    if labelled:
        _link(source_log_dir / ANNOTATIONS_FILE, log_dir / ANNOTATIONS_FILE)
    if (source_log_dir / "calibration").is_dir():  # the lidars' poses (the pseudolabel stage casts rays from them)
        (log_dir / "calibration").mkdir(exist_ok=True)
        for path in sorted((source_log_dir / "calibration").iterdir()):
            _link(path, log_dir / "calibration" / path.name)
    (log_dir / MAP_SUBDIR).mkdir(exist_ok=True)
    for path in sorted((source_log_dir / MAP_SUBDIR).iterdir()):
        _link(path, log_dir / MAP_SUBDIR / path.name)
    return log_dir


def materialize(path: Path) -> Path:
    """Replace a symlink by a real copy of its target, so that a test can damage it; return the path."""
    path = Path(path)
    if path.is_symlink():
        target = path.resolve()
        path.unlink()
        shutil.copyfile(target, path)
    return path


def _link(source: Path, dest: Path) -> None:
    if dest.is_symlink() or dest.exists():
        dest.unlink()
    os.symlink(Path(source).resolve(), dest)
