"""The authors' (OpenSceneFlow) per-log HDF5 layout, written from a preprocess artifact alone: what their tools read.

``DIR/<split>/<log_id>.h5``, a group per sweep named by its ``timestamp_ns`` holding the **whole** sweep (their
loader removes ground by ``ground_mask``), av2's float32 labels towards the next sweep, and the index files
``index_total.pkl``, ``index_flow.pkl`` and ``index_eval.pkl``: docs/hdf5-schema.md has every dataset.
``points_frame``: ``up_lidar`` (the default: their releases since mid-2024, sensor-frame points under ego poses)
or ``ego`` (their older releases, this project). The root's attributes say which and who wrote the file, so this
project reads its own exports without a declaration. Instance ids follow theirs: per log, 1 + the order in which
tracks are first annotated, only for cuboids whose track is annotated at the next sweep too.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.contracts.mask_archive import MaskArchive
from deflow_pipeline.contracts.pairs import (
    EGO_SE3_UP_LIDAR_ATTR,
    av2_rigid_flow_m,
    open_pairs_file,
    read_index,
    read_pair,
    read_sweep,
)
from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.geometry import SE3
from deflow_pipeline.labelling.osf_pairs import (
    EGO_FIX,
    EGO_FIX_ROWS,
    POINTS_FRAME_ATTR,
    WRITER,
    WRITER_ATTR,
    OsfPointsFrame,
    lidar_to_ego_m,
)
from deflow_pipeline.metrics.official import EVAL_RANGE_M, official_subset
from deflow_pipeline.store import InputArtifact, atomic_path, remove_stale_temporaries
from deflow_pipeline.version import code_version

UP_LIDAR: OsfPointsFrame = "up_lidar"
INDEX_TOTAL, INDEX_FLOW, INDEX_EVAL = "index_total.pkl", "index_flow.pkl", "index_eval.pkl"


def _frame_change(path: Path, handle: h5py.File, points_frame: OsfPointsFrame) -> SE3 | None:
    """What moves the store's points into ``points_frame`` (None: they are in it already)."""
    stored = str(handle.attrs.get("points_frame", "ego"))
    if stored == points_frame:
        return None
    mounting = handle.attrs.get(EGO_SE3_UP_LIDAR_ATTR)
    if mounting is None:
        raise InputError(path, f"its points are in the {stored} frame and it holds no lidar mounting "
                               f"({EGO_SE3_UP_LIDAR_ATTR}) to write them in the {points_frame} frame: export with "
                               f"--points-frame {stored}")
    ego_SE3_lidar = SE3.from_matrix(np.asarray(mounting, dtype=np.float64))
    return ego_SE3_lidar.inverse() if points_frame == UP_LIDAR else ego_SE3_lidar


def log_groups(path: Path, points_frame: OsfPointsFrame, eval_masks: MaskArchive | None,
               evaluated: set[int]) -> Iterator[tuple[int, dict[str, NDArray[Any]]]]:
    """Every sweep of a log's pairs file as the authors' group ``(timestamp_ns, {dataset: array})``, in time order: its
    finite rows and, towards its successor, av2's full float32 flow and the labels. ``evaluated``: the t0 of pairs av2
    evaluates, whose ``eval_mask`` is the archive's where given, else av2's rule."""
    with open_pairs_file(path) as handle:
        log_id, change = str(handle.attrs["log_id"]), _frame_change(path, handle, points_frame)
        for name in sorted(handle, key=int):
            has_next = "next_timestamp_ns" in handle[name].attrs
            pair = read_pair(path, name, handle, parts={"sweep_truth"}) if has_next else None
            sweep = pair.sweep0 if pair is not None else read_sweep(path, int(name), handle, details=True)[0]
            finite = sweep.finite_rows.row_index
            xyz = sweep.lidar_m[finite].astype(np.float32)
            lidar = xyz if change is None else change.transform_points(xyz).astype(np.float32)
            group: dict[str, NDArray[Any]] = {"lidar": lidar, "ground_mask": sweep.ground_mask[finite],
                                              "pose": sweep.city_SE3_ego.astype(np.float32)}
            if change is not None and sweep.lidar_m.dtype == np.float16:  # what an import cannot bring back bit for bit
                mounting = SE3.from_matrix(np.asarray(handle.attrs[EGO_SE3_UP_LIDAR_ATTR], dtype=np.float64))  # the import's
                back = lidar_to_ego_m(mounting, lidar).astype(np.float16)
                off = np.flatnonzero((back != sweep.lidar_m[finite]).any(axis=1)).astype(np.int32)
                if len(off):
                    group.update({EGO_FIX_ROWS: off, EGO_FIX: sweep.lidar_m[finite][off]})
            if sweep.lidar_id is not None and sweep.lidar_dt_s is not None:
                group.update(lidar_id=sweep.lidar_id[finite], lidar_dt=sweep.lidar_dt_s[finite])
            if pair is not None and pair.sweep_truth is not None:
                truth = pair.sweep_truth
                group.update({
                    "flow": truth.av2_full_flow_m(av2_rigid_flow_m(sweep, pair.ego1_SE3_ego0_av2))[finite],
                    "flow_is_valid": truth.is_valid[finite],
                    "flow_category_indices": truth.category[finite],
                    "flow_instance_id": truth.instance_id[finite],
                    # av2's float32 ego motion, the one its labels' rigid part was made with: flow − (ego_motion·p − p)
                    # is then the residual av2's own files imply, and an import of this file scores as the original.
                    "ego_motion": pair.ego1_SE3_ego0_av2,
                })
            if pair is not None and sweep.timestamp_ns in evaluated:
                if eval_masks is not None:
                    mask = eval_masks.mask(log_id, sweep.timestamp_ns, sweep.num_points_raw)[finite]
                else:
                    kept = ~sweep.ground_mask[finite]
                    mask = kept & np.all(np.abs(xyz[:, :2].astype(np.float64)) <= EVAL_RANGE_M, axis=1)
                group["eval_mask"] = mask.reshape(-1, 1)
            yield sweep.timestamp_ns, group


def write_log_file(path: Path, log_id: str, groups: Iterable[tuple[int, dict[str, NDArray[Any]]]],
                   points_frame: OsfPointsFrame, ego_SE3_up_lidar: NDArray[np.float64] | None = None) -> list[tuple[int, tuple[str, ...]]]:
    """One log's file, atomically (a killed export leaves no file a reader would trust); each group's timestamp
    and dataset names, for the index files. ``ego_SE3_up_lidar``: the lidar's mounting, an attribute their reader
    ignores and ours uses to take the points back into the ego frame exactly."""
    written = []
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as handle:
        handle.attrs[WRITER_ATTR] = WRITER
        handle.attrs[POINTS_FRAME_ATTR] = points_frame
        handle.attrs["log_id"] = log_id
        handle.attrs["code_version"] = str(code_version())
        if ego_SE3_up_lidar is not None:
            handle.attrs[EGO_SE3_UP_LIDAR_ATTR] = np.asarray(ego_SE3_up_lidar, dtype=np.float64)
        for timestamp_ns, datasets in groups:
            group = handle.create_group(str(timestamp_ns))
            for name, values in datasets.items():
                group.create_dataset(name, data=values)
            written.append((timestamp_ns, tuple(datasets)))
    return written


def _write_index(path: Path, entries: list[list[str]]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(pickle.dumps(entries, protocol=4))


@dataclass(frozen=True)
class ExportResult:
    split_dir: Path
    logs: tuple[str, ...]  # exported
    failed: dict[str, str]  # log id -> why
    sweeps: int


def export_osf(data: InputArtifact, out: Path, points_frame: OsfPointsFrame = UP_LIDAR,
               mask_file: Path | None = None) -> ExportResult:
    """Write the authors' layout of preprocess artifact ``data`` into ``out/<split>/``, from its files alone (no raw
    log is read). A log that fails is named in the result and the others are written; the index files list what
    was written."""
    split = (data.manifest.inputs.get("dataset") or {}).get("split")
    if not split:
        raise InputError(data.path, "its manifest names no split: the authors' layout files a log under its split")
    index = read_index(data.path)
    pairs = {str(log_id): sorted(int(t) for t in group["timestamp_ns_0"]) for log_id, group in index.groupby("log_id")}
    files = {str(log_id): str(group["file"].iloc[0]) for log_id, group in index.groupby("log_id")}
    official = MaskArchive(Path(mask_file)) if mask_file is not None else None
    # The pairs av2 evaluates get an eval_mask (val and test, as the authors write them): the archive's, else av2's.
    if official is not None:
        chosen = official.frames
        if not any(t0 in pairs.get(log_id, ()) for log_id, t0 in chosen):
            raise InputError(Path(mask_file), f"covers none of the {sum(map(len, pairs.values()))} pairs of {data.path.name} "  # type: ignore[arg-type]
                                              "(another split's masks?): the export would have nothing to evaluate")
    else:
        chosen = set() if split == "train" else official_subset(list(pairs.items()))
    split_dir = Path(out) / str(split)
    _require_own_folder(split_dir, set(pairs))
    try:
        split_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(split_dir, f"cannot be made ({error.strerror})") from None
    total, flow, evaluation, failed, done, sweeps = [], [], [], {}, [], 0
    for log_id in sorted(pairs):
        try:
            evaluated = {t0 for name, t0 in chosen if name == log_id}
            with open_pairs_file(data.path / files[log_id]) as handle:
                mounting = handle.attrs.get(EGO_SE3_UP_LIDAR_ATTR)
            groups = write_log_file(split_dir / f"{log_id}.h5", log_id, log_groups(data.path / files[log_id], points_frame, official,
                                                                                   evaluated), points_frame, mounting)
        except PipelineError as error:
            failed[log_id] = str(error)
            continue
        done.append(log_id)
        sweeps += len(groups)
        total += [[log_id, str(t)] for t, _ in groups]
        flow += [[log_id, str(t)] for t, names in groups if "flow" in names]
        evaluation += [[log_id, str(t)] for t, names in groups if "eval_mask" in names]
    _write_index(split_dir / INDEX_TOTAL, total)
    _write_index(split_dir / INDEX_FLOW, flow)
    if evaluation:
        _write_index(split_dir / INDEX_EVAL, evaluation)
    else:  # an earlier export's would list pairs this one gave no eval_mask
        (split_dir / INDEX_EVAL).unlink(missing_ok=True)
    return ExportResult(split_dir, tuple(done), failed, sweeps)


def _require_own_folder(split_dir: Path, logs: set[str]) -> None:
    """``split_dir`` is new, or holds only what an export of these logs writes: a file of anyone else's (their
    ``<log>.h5``, index files listing other logs) would be overwritten or dropped from the index without a word."""
    if not split_dir.is_dir():
        return
    remove_stale_temporaries(split_dir)  # what a killed export left (a live writer's are kept, and refused below)
    for entry in sorted(split_dir.iterdir()):
        if entry.name in (INDEX_TOTAL, INDEX_FLOW, INDEX_EVAL):
            continue
        ours = entry.suffix == ".h5" and entry.is_file() and entry.stem in logs and _written_here(entry)
        if not ours:
            raise InputError(entry, "is not what an export of this split writes (another log's file, or one written by "
                                    "other tools): export into an empty folder, or move it away; nothing was written")


def _written_here(path: Path) -> bool:
    try:
        with h5py.File(path, "r") as handle:
            return handle.attrs.get(WRITER_ATTR) == WRITER
    except OSError:
        return False


__all__ = ["INDEX_EVAL", "INDEX_FLOW", "INDEX_TOTAL", "POINTS_FRAME_ATTR", "WRITER", "WRITER_ATTR", "ExportResult",
           "OsfPointsFrame", "export_osf", "log_groups", "write_log_file"]
