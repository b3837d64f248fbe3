"""The authors' (OpenSceneFlow) per-log HDF5 layout, written from a preprocessed split: what their tools read.

Their layout (OpenSceneFlow's ``dataprocess/extract_av2.py``; docs/hdf5-schema.md): ``DIR/<split>/<log_id>.h5``, one top-level group
per sweep of the log in time order, named by its ``timestamp_ns``; ``index_total.pkl`` (every group),
``index_flow.pkl`` (the groups with a ``flow``) and, for val/test, ``index_eval.pkl`` (those with an
``eval_mask``) beside the files, each a list of ``[log_id, timestamp]``. A group holds the **whole** sweep
(their loader removes ground itself, by ``ground_mask``):

======================== ============ ======================================================================
``lidar``                float32 N×3  the sweep's finite points, in ``points_frame`` (below)
``ground_mask``          bool N       av2's ground rule, as the preprocess artifact applied it
``pose``                 float32 4×4  ``city_SE3_ego`` of the sweep (an ego pose, whatever ``points_frame``)
``lidar_id``, ``lidar_dt`` uint8, float32 N  1 for the upper lidar (laser < 32), else 2; offset_ns / 1e9 s
``flow``                 float32 N×3  labelled sweeps with a successor: **total** flow to the next sweep, av2's
                                      own float32 labels (what its annotation files hold), ego frame t0 → t1
``flow_is_valid``, ``flow_category_indices``, ``flow_instance_id``  bool, uint8, int16 N (0: no object)
``ego_motion``           float32 4×4  ``ego1_SE3_ego0`` as av2 composes it (float32 poses), which its labels use
``eval_mask``            bool N×1     val/test pairs av2 evaluates: the official mask archive's, or av2's rule
======================== ============ ======================================================================

``points_frame``: ``up_lidar`` (the default) stores points in the upper lidar's frame with ego poses, as the
authors' released data and weights do since mid-2024 (their §1.4 quirk: the poses are applied to sensor-frame
points unconjugated); ``ego`` stores the ego frame, as their older releases and this project do. The root's
attributes say which, and who wrote the file, so this project's reader needs no declaration for its own exports.
Instance ids follow theirs: a per-log integer, 1 + the order in which the log's tracks are first annotated,
given only to points of a cuboid whose track is annotated at the next sweep too.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pandas as pd
from numpy.typing import NDArray

from deflow_pipeline.contracts.av2log import AV2Log, ego_SE3_sensor, read_lidar_details
from deflow_pipeline.contracts.mask_archive import check_mask_file
from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.labelling.av2_rigid import ego1_SE3_ego0_float32, rigid_flow_float32
from deflow_pipeline.labelling.frame_pairs import InstanceIds, PairRecipe, PreparedSweep, prepare_sweep
from deflow_pipeline.labelling.labels import scene_flow_labels
from deflow_pipeline.labelling.osf_pairs import POINTS_FRAME_ATTR, WRITER, WRITER_ATTR, OsfPointsFrame
from deflow_pipeline.metrics.official import EVAL_RANGE_M, official_subset
from deflow_pipeline.store import InputArtifact, atomic_path
from deflow_pipeline.version import code_version
from deflow_pipeline.workspace import Workspace

UP_LIDAR: OsfPointsFrame = "up_lidar"
INDEX_TOTAL, INDEX_FLOW, INDEX_EVAL = "index_total.pkl", "index_flow.pkl", "index_eval.pkl"


def _points_in_frame(prepared: PreparedSweep, ego_SE3_lidar: Any | None) -> NDArray[np.float32]:
    xyz = prepared.sweep.xyz_ego_m
    if ego_SE3_lidar is None:
        return xyz.astype(np.float32)
    return ego_SE3_lidar.inverse().transform_points(xyz).astype(np.float32)


def log_groups(log: AV2Log, recipe: PairRecipe, points_frame: OsfPointsFrame, eval_masks: dict[int, NDArray[np.bool_]] | None,
               evaluated: set[int]) -> Iterator[tuple[int, dict[str, NDArray[Any]]]]:
    """Every sweep of a log as the authors' group, ``(timestamp_ns, {dataset: array})``, one at a time in time order.

    ``evaluated``: the t0 of the log's pairs av2 evaluates (val/test); their ``eval_mask`` is ``eval_masks[t0]``
    (over the sweep file's rows) where given, else av2's rule (non-ground within ±50 m in x and y).
    """
    ego_SE3_lidar = ego_SE3_sensor(log.log_dir, UP_LIDAR, "the up_lidar points frame") if points_frame == UP_LIDAR else None
    timestamps = [int(t) for t in log.sweep_timestamps_ns]
    instances = InstanceIds()
    current = prepare_sweep(log, timestamps[0], recipe)
    for k, t0 in enumerate(timestamps):
        following = prepare_sweep(log, timestamps[k + 1], recipe) if k + 1 < len(timestamps) else None
        sweep = current.sweep
        laser, offset_ns = read_lidar_details(log.sweep_path(t0), sweep.row_index)
        group: dict[str, NDArray[Any]] = {
            "lidar": _points_in_frame(current, ego_SE3_lidar),
            "ground_mask": ~current.keep,
            "pose": current.city_SE3_ego.as_matrix().astype(np.float32),
            "lidar_id": np.where(laser < 32, 1, 2).astype(np.uint8),
            "lidar_dt": (offset_ns / 1e9).astype(np.float32),
        }
        if log.is_labelled:
            instances.see(log.cuboids(t0).track_uuid)
        if following is not None and log.is_labelled:
            ego1_SE3_ego0 = following.city_SE3_ego.inverse().compose(current.city_SE3_ego)
            ego1_SE3_ego0_av2 = ego1_SE3_ego0_float32(current.city_SE3_ego_av2, following.city_SE3_ego_av2)
            rigid_av2 = rigid_flow_float32(ego1_SE3_ego0_av2, sweep.xyz_ego_m, current.rows)
            labels = scene_flow_labels(sweep.xyz_ego_m.astype(np.float64), log.cuboids(t0), log.cuboids(timestamps[k + 1]),
                                       ego1_SE3_ego0, recipe.cuboid_expansion_m, rigid_av2, current.rows)
            assert labels.flow_av2_m is not None and labels.track_index is not None
            group.update({
                "flow": labels.flow_av2_m.astype(np.float32),
                "flow_is_valid": labels.is_valid,
                "flow_category_indices": labels.category_index,
                "flow_instance_id": instances.of(labels.track_index, labels.tracks),
                # av2's float32 ego motion, the one its labels' rigid part was made with: flow − (ego_motion·p − p)
                # is then the residual av2's own files imply, and an import of this file scores as the original.
                "ego_motion": ego1_SE3_ego0_av2,
            })
        if following is not None and t0 in evaluated:
            if eval_masks is not None:
                mask = eval_masks[t0][sweep.row_index]
            else:
                mask = current.keep & np.all(np.abs(sweep.xyz_ego_m[:, :2].astype(np.float64)) <= EVAL_RANGE_M, axis=1)
            group["eval_mask"] = mask.reshape(-1, 1)
        yield t0, group
        if following is not None:
            current = following


def write_log_file(path: Path, log_id: str, groups: Iterable[tuple[int, dict[str, NDArray[Any]]]],
                   points_frame: OsfPointsFrame) -> list[tuple[int, tuple[str, ...]]]:
    """One log's file, atomically (a killed export leaves no file a reader would trust); each group's timestamp
    and dataset names, for the index files."""
    written = []
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as handle:
        handle.attrs[WRITER_ATTR] = WRITER
        handle.attrs[POINTS_FRAME_ATTR] = points_frame
        handle.attrs["log_id"] = log_id
        handle.attrs["code_version"] = str(code_version())
        for timestamp_ns, datasets in groups:
            group = handle.create_group(str(timestamp_ns))
            for name, values in datasets.items():
                group.create_dataset(name, data=values)
            written.append((timestamp_ns, tuple(datasets)))
    return written


def _write_index(path: Path, entries: list[list[str]]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(pickle.dumps(entries, protocol=4))


def _official_masks(mask_file: Path | None) -> dict[tuple[str, int], NDArray[np.bool_]] | None:
    if mask_file is None:
        return None
    import zipfile

    check_mask_file(mask_file)
    masks: dict[tuple[str, int], NDArray[np.bool_]] = {}
    with zipfile.ZipFile(mask_file) as archive:
        for name in archive.namelist():
            if not name.endswith(".feather"):
                continue
            log_id, stem = name[: -len(".feather")].split("/")[-2:]
            masks[(log_id, int(stem))] = pd.read_feather(archive.open(name)).to_numpy().astype(bool).ravel()
    return masks


@dataclass(frozen=True)
class ExportResult:
    split_dir: Path
    logs: tuple[str, ...]  # exported
    failed: dict[str, str]  # log id -> why
    sweeps: int


def export_osf(data: InputArtifact, workspace: Workspace, out: Path, points_frame: OsfPointsFrame = UP_LIDAR,
               mask_file: Path | None = None) -> ExportResult:
    """Write the authors' layout of the split that preprocess artifact ``data`` was made from, into
    ``out/<split>/``: its logs, read again from the raw data with that artifact's settings. A log that fails is
    named in the result and the others are written; the index files list what was written."""
    from deflow_pipeline.contracts.pairs import read_index
    from deflow_pipeline.specs import PreprocessConfig

    source = data.manifest.inputs.get("dataset") or {}
    dataset_name, split = source.get("name"), source.get("split")
    if not dataset_name or not split:
        raise InputError(data.path, "its manifest names no dataset and split: the raw logs cannot be found")
    recipe = PreprocessConfig.model_validate(dict(data.manifest.config))
    dataset = workspace.dataset(str(dataset_name))
    raw = {entry.log_id: entry for entry in dataset.list_logs(str(split))}
    index = read_index(data.path)
    pairs = {str(log_id): sorted(int(t) for t in group["timestamp_ns_0"]) for log_id, group in index.groupby("log_id")}
    labelled = dataset.is_labelled(str(split))
    official = _official_masks(mask_file)
    # The pairs av2 evaluates get an eval_mask (val and test, as the authors write them): the archive's, else av2's.
    if official is not None:
        chosen = set(official)
    else:
        chosen = set() if split == "train" else official_subset(list(pairs.items()))
    split_dir = Path(out) / str(split)
    try:
        split_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(split_dir, f"cannot be made ({error.strerror})") from None
    total, flow, evaluation, failed, done, sweeps = [], [], [], {}, [], 0
    for log_id in sorted(pairs):
        try:
            if log_id not in raw:
                raise InputError(dataset.split_dir(str(split)) / log_id, "no such raw log: it is needed for the whole sweeps")
            log = AV2Log.open(raw[log_id].log_dir, labelled=labelled)
            evaluated = {t0 for name, t0 in chosen if name == log_id}
            masks = {t0: mask for (name, t0), mask in official.items() if name == log_id} if official is not None else None
            groups = write_log_file(split_dir / f"{log_id}.h5", log_id, log_groups(log, recipe, points_frame, masks, evaluated),
                                    points_frame)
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
    return ExportResult(split_dir, tuple(done), failed, sweeps)


__all__ = ["INDEX_EVAL", "INDEX_FLOW", "INDEX_TOTAL", "POINTS_FRAME_ATTR", "WRITER", "WRITER_ATTR", "ExportResult", "InstanceIds",
           "OsfPointsFrame", "export_osf", "log_groups", "write_log_file"]
