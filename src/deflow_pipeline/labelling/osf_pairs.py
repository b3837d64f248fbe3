"""Reading the authors' (OpenSceneFlow) per-log HDF5 files: a log's sweeps as this project's frame pairs.

Their layout is docs/hdf5-schema.md's (``export-osf`` writes it too): a group per sweep, the whole sweep with its
``ground_mask`` and ``pose``, and for a labelled sweep with a successor its **total** flow, validity, categories,
instances and ``ego_motion``. What the files lack is made from what they hold and said so (:data:`IMPORT_NOTE`):
raw rows are ``lidar`` rows; ``ego_motion`` is av2's float32 ego motion and, as float64, the exact one; the residual
label is the total flow minus that rigid flow; av2's truth is the flow as float16 with av2's dynamic test; the 2024
point set is the file's ground mask. An empty group (their writer's, after a sweep of < 256 points) is skipped.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.av2_rigid import is_dynamic_float32
from deflow_pipeline.contracts.checkpoint_header import UP_LIDAR_IN_EGO_M
from deflow_pipeline.contracts.logfile import storage_outside
from deflow_pipeline.contracts.pairs import (
    EGO_SE3_UP_LIDAR_ATTR,
    FramePair,
    SweepGaps,
    SweepRecord,
    SweepTruth,
    av2_rigid_flow_m,
    whole_sweep,
)
from deflow_pipeline.errors import InputError
from deflow_pipeline.geometry import SE3
from deflow_pipeline.labelling.labels import DYNAMIC_THRESHOLD_M
from deflow_pipeline.settings.metric_names import CATEGORY_INDEX

OsfPointsFrame = Literal["ego", "up_lidar"]
#: The root attributes of a file this project wrote: its writer, and the frame of its points.
WRITER_ATTR, POINTS_FRAME_ATTR = "written_by", "points_frame"
WRITER = "deflow-pipeline export-osf"
#: What an imported artifact says of its labels (its files' attributes, the preprocess record, the report).
IMPORT_NOTE = ("labels: the file's, not re-derived (residual = its total flow minus its ego motion's rigid flow; "
               "av2's truth = its flow as float16); raw rows: rows of its lidar arrays; 2024 point set: its ground mask")
#: How far (metres) a point moved into the ego frame may lie from a float16 value and still be taken as that value: the
#: float32 rounding of an ego → lidar → ego trip is far below it, and float16's spacing beyond 1 m far above it.
FLOAT16_SNAP_M = 1e-4
#: An export's datasets for the points whose ego → lidar → ego trip lands a float16 step off (coordinates under float16's
#: normal range, ~6e-5 m): their rows and float16 ego-frame values, which their reader ignores.
EGO_FIX_ROWS, EGO_FIX = "lidar_ego_rows", "lidar_ego"
_REQUIRED = ("lidar", "ground_mask", "pose")
_LABELS = ("flow", "flow_is_valid", "flow_category_indices", "ego_motion")
#: A member of more values than this is no AV2 sweep's (~100,000 points of 3 coordinates): refused from its declared
#: shape, before a byte is read (a few-kB file may declare gigabytes).
MAX_MEMBER_VALUES = 10_000_000
#: What each member must hold: f floats, b/u/i booleans or integers (a mask: 0 and 1 only; categories: av2's).
_KINDS = {"lidar": "f", "pose": "f", "flow": "f", "ego_motion": "f", "lidar_dt": "f", EGO_FIX: "f", "ground_mask": "bui",
          "flow_is_valid": "bui", "flow_category_indices": "ui", "flow_instance_id": "ui", "lidar_id": "ui", EGO_FIX_ROWS: "ui"}
_MASKS = ("ground_mask", "flow_is_valid")
#: How far (metres) a file's ego_motion may be from the one its float32 poses compose (their rounding at city scale).
MOTION_TOLERANCE_M = 0.05
#: A timestamp group's name: ASCII digits as str(int) writes them (not '١١١', '1²' nor '0315'), within int64.
_TIMESTAMP = re.compile(r"0|[1-9][0-9]{0,18}")


@dataclass
class ImportCounts:
    empty_groups_skipped: int = 0
    nonfinite_points_dropped: int = 0
    sweep_gaps: SweepGaps = field(default_factory=SweepGaps)
    #: Files in the lidar frame without its mounting (the authors'): their labels' pose convention. Ego poses applied to
    #: lidar-frame points are off by ‖(R − I)·t‖ for the lever arm t (the nominal AV2 one) at every point of a pair:
    #: summed over the labelled pairs' non-ground points, those points counted, and the ones of pairs where it passes
    #: av2's dynamic threshold (their static points count as dynamic there) apart.
    pose_convention_m_points: float = 0.0
    pose_convention_points: int = 0
    pose_convention_past_m_points: float = 0.0
    pose_convention_past_points: int = 0


def pose_convention_note(records: Iterable[Mapping[str, Any]]) -> str | None:
    """One line on the labels' pose convention over the logs' records (preprocess details), or None when no log is
    in the lidar frame without its mounting."""
    counted = [record for record in records if record.get("pose_convention_points")]
    total, points, past_m, past = (sum(record.get(key, 0) for record in counted) for key in (
        "pose_convention_m_points", "pose_convention_points", "pose_convention_past_m_points", "pose_convention_past_points"))
    if not points:
        return None
    below_mm = (total - past_m) / max(points - past, 1) * 1000
    return (f"labels carry the files' pose convention (ego poses applied to lidar-frame points): static points' rigid flow "
            f"is off by {total / points * 1000:.1f} mm on average over {points:,} points ({past / points:.0%} of them in pairs "
            f"where that passes av2's dynamic threshold, so that static background counts as dynamic), and the ego-motion "
            f"baseline's static EPE takes on about {below_mm:.1f} mm; give the lidar's mounting (av2_root in the data "
            "manifest) to import them in the ego frame")


def file_mounting(path: Path) -> SE3 | None:
    """The upper lidar's mounting ``ego_SE3_up_lidar`` a file holds (files ``export-osf`` wrote), or None."""
    try:
        with h5py.File(path, "r") as handle:
            value = handle.attrs.get(EGO_SE3_UP_LIDAR_ATTR)
    except OSError as error:
        raise InputError(path, f"not a readable HDF5 file ({error})") from None
    if value is None:
        return None
    matrix = np.asarray(value)
    rigid = (matrix.shape == (4, 4) and matrix.dtype.kind == "f" and bool(np.isfinite(matrix).all())
             and np.allclose(matrix[:3, :3] @ matrix[:3, :3].T, np.eye(3), atol=1e-6)
             and np.array_equal(matrix[3], [0, 0, 0, 1]) and float(np.abs(matrix[:3, 3]).max()) <= 10)
    if not rigid:
        raise InputError(path, f"attribute {EGO_SE3_UP_LIDAR_ATTR} is not a lidar's mounting (a rigid 4×4 within 10 m of the "
                               "ego origin)")
    return SE3.from_matrix(matrix.astype(np.float64))


def file_points_frame(path: Path, declared: OsfPointsFrame | None) -> OsfPointsFrame:
    """The frame of a file's points: what its root says (files ``export-osf`` wrote), else the manifest's
    ``points_frame``; neither is an error naming the file."""
    try:
        with h5py.File(path, "r") as handle:
            written = handle.attrs.get(POINTS_FRAME_ATTR)
    except OSError as error:
        raise InputError(path, f"not a readable HDF5 file ({error})") from None
    if written is not None:
        frame = written.decode("utf-8", "replace") if isinstance(written, bytes) else str(written)  # C tools write bytes
        if frame not in ("ego", "up_lidar"):
            raise InputError(path, f"points_frame {frame!r}: expected 'ego' or 'up_lidar'")
        if declared is not None and declared != frame:
            raise InputError(path, f"says its points are in the {frame} frame, the data manifest declares {declared}")
        return frame  # type: ignore[return-value]
    if declared is None:
        raise InputError(path, "does not say the frame of its points: declare `points_frame: up_lidar` (the authors' "
                               "released data since mid-2024) or `ego` for the dataset in the data manifest")
    return declared


def iter_osf_pairs(path: Path, log_id: str, labelled: bool, counts: ImportCounts, nonfinite: str = "drop",
                   ego_SE3_lidar: SE3 | None = None, lidar_frame: bool = False) -> Iterator[FramePair]:
    """The log's consecutive pairs from one of their files, in time order (pairs never span an empty group, nor sweeps
    not ``PAIR_INTERVAL_S`` apart; a file without any pair is an :class:`InputError`).
    ``ego_SE3_lidar``: the points are in the lidar's frame, moved into the ego frame by it; ``lidar_frame`` without
    it: they stay in the lidar's frame, and ``counts`` sums their labels' pose convention."""
    try:
        handle = h5py.File(path, "r")
    except OSError as error:
        raise InputError(path, f"not a readable HDF5 file ({error})") from None
    with handle:
        for name in handle:  # before any member is opened: opening follows a link into another file
            if (problem := storage_outside(handle, name)) is not None:
                raise InputError(path, problem)
        names = [name for name in handle if isinstance(handle[name], h5py.Group)]
        if bad := sorted(name for name in names if not _TIMESTAMP.fullmatch(name) or int(name) >= 2**63):
            raise InputError(path, f"group(s) {bad[:3]} are not timestamps (nanoseconds as decimal ASCII digits, no leading "
                                   "zero, within int64)")
        previous: tuple[h5py.Group, SweepRecord] | None = None
        gaps, sweeps = SweepGaps(), 0
        for name in sorted(names, key=int):
            group = handle[name]
            if len(group) == 0:
                counts.empty_groups_skipped += 1
                previous = None
                continue
            sweep = _sweep(path, group, counts, nonfinite, ego_SE3_lidar)
            sweeps += 1
            if previous is not None and gaps.split(previous[1].timestamp_ns, sweep.timestamp_ns):
                previous = None
            if previous is not None:
                pair = _pair(path, log_id, previous[0], previous[1], sweep, labelled)
                if lidar_frame and ego_SE3_lidar is None and pair.sweep_truth is not None:
                    rotation = pair.ego1_SE3_ego0[:3, :3]
                    offset_m = float(np.linalg.norm((rotation - np.eye(3)) @ np.array(UP_LIDAR_IN_EGO_M)))
                    counts.pose_convention_m_points += offset_m * len(pair.sweep0.row_index)
                    counts.pose_convention_points += len(pair.sweep0.row_index)
                    if offset_m >= DYNAMIC_THRESHOLD_M:
                        counts.pose_convention_past_m_points += offset_m * len(pair.sweep0.row_index)
                        counts.pose_convention_past_points += len(pair.sweep0.row_index)
                yield pair
                gaps.pairs += 1
            previous = (group, sweep)
        counts.sweep_gaps = gaps
        if not gaps.pairs:
            raise InputError(path, gaps.no_pair(f"holds {sweeps} sweep(s) with points ({counts.empty_groups_skipped} empty "
                                                "group(s) skipped)"))


def declared_bytes(path: Path) -> int:
    """The bytes a file's sweeps declare, uncompressed, from their shapes alone (nothing is read): what an import writes
    is about as much, however small a compressed file is. A member past :data:`MAX_MEMBER_VALUES` counts as that many
    (the reader refuses it); links are not followed; a file h5py cannot open counts 0 (the reader says why)."""
    try:
        handle = h5py.File(path, "r")
    except OSError:
        return 0
    total = 0
    with handle:
        for name in handle:
            if not isinstance(handle.get(name, getlink=True), h5py.HardLink) or not isinstance(group := handle[name], h5py.Group):
                continue
            for key in group:
                if isinstance(group.get(key, getlink=True), h5py.HardLink) and isinstance(member := group[key], h5py.Dataset):
                    total += min(member.size, MAX_MEMBER_VALUES) * member.dtype.itemsize
    return total


def _array(path: Path, group: h5py.Group, key: str) -> NDArray[Any]:
    """Member ``key`` of a sweep's group, checked before it is read (an array, of a sane size and of its kind) and
    after (a mask of 0 and 1, categories av2 has, instance ids of int16)."""
    where = f"sweep {group.name.lstrip('/')}"
    if key not in group:
        raise InputError(path, f"{where} has no {key!r}")
    member = group[key]
    if not isinstance(member, h5py.Dataset):
        raise InputError(path, f"{where}: {key!r} is a {type(member).__name__.lower()}, not an array")
    if member.size > MAX_MEMBER_VALUES:
        raise InputError(path, f"{where}: {key!r} declares shape {member.shape} ({member.size:,} values), more than a sweep "
                               f"holds (at most {MAX_MEMBER_VALUES:,}): refused before reading it")
    kinds = _KINDS.get(key, "fbui")
    if member.dtype.kind not in kinds:
        expected = "floating-point numbers" if kinds == "f" else "integers or booleans"
        raise InputError(path, f"{where}: {key!r} holds {member.dtype} values, expected {expected}")
    try:
        values = np.asarray(member[()])
    except (OSError, ValueError) as error:
        raise InputError(path, f"{where}: {key!r} cannot be read ({error})") from None
    if key in _MASKS and values.size and not np.isin(values, (0, 1)).all():
        raise InputError(path, f"{where}: {key!r} holds values other than 0 and 1 ({np.unique(values)[:5].tolist()}...)")
    if key == "flow_category_indices" and values.size and int(values.max()) >= len(CATEGORY_INDEX):
        raise InputError(path, f"{where}: {key!r} holds category {int(values.max())}; av2 has {len(CATEGORY_INDEX)} (0 to "
                               f"{len(CATEGORY_INDEX) - 1})")
    if key == "flow_instance_id" and values.size and int(values.max()) > np.iinfo(np.int16).max:
        raise InputError(path, f"{where}: {key!r} holds instance id {int(values.max())}, past int16's {np.iinfo(np.int16).max}")
    return values


def _sweep(path: Path, group: h5py.Group, counts: ImportCounts, nonfinite: str, ego_SE3_lidar: SE3 | None) -> SweepRecord:
    name = group.name.lstrip("/")
    lidar, ground, pose = (_array(path, group, key) for key in _REQUIRED)
    if lidar.ndim != 2 or lidar.shape[1] < 3 or ground.reshape(-1).shape != (len(lidar),) or pose.shape != (4, 4):
        raise InputError(path, f"sweep {name}: lidar {lidar.shape}, ground_mask {ground.shape}, pose {pose.shape}: expected "
                               "(N, 3), (N,) and (4, 4)")
    if len(lidar) == 0:
        raise InputError(path, f"sweep {name} has no point (their writer leaves such a sweep's group empty)")
    if not _is_rigid(pose):
        raise InputError(path, f"sweep {name}: pose is no rigid transform (finite, a rotation, a last row of 0 0 0 1)")
    xyz = lidar[:, :3].astype(np.float32)
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all() and nonfinite == "error":
        raise InputError(path, f"sweep {name}: {int((~finite).sum())} points with NaN/inf coordinates")
    counts.nonfinite_points_dropped += int((~finite).sum())
    points = xyz if ego_SE3_lidar is None else _into_ego_frame(ego_SE3_lidar, xyz, group, path)
    rows = np.flatnonzero(finite)
    details = {key: _array(path, group, key).reshape(-1) if key in group else None for key in ("lidar_id", "lidar_dt")}
    for key, values in details.items():
        if values is not None and len(values) != len(xyz):
            raise InputError(path, f"sweep {name}: {key} has {len(values)} values for {len(xyz)} points")
    lidar_id, lidar_dt = details["lidar_id"], details["lidar_dt"]
    return whole_sweep(int(name), len(xyz), rows, points[rows], ground.reshape(-1).astype(bool)[rows], pose.astype(np.float64),
                       None if lidar_id is None else lidar_id.astype(np.uint8), None if lidar_dt is None else lidar_dt.astype(np.float32))


def lidar_to_ego_m(ego_SE3_lidar: SE3, xyz_lidar_m: NDArray[np.floating]) -> NDArray[np.float64]:
    """Lidar-frame points in the ego frame, float64, element by element (``x·r₀ + y·r₁ + z·r₂ + t``): the same on every
    CPU, so the export can tell which points an import will not bring back."""
    matrix, points = ego_SE3_lidar.as_matrix(), np.asarray(xyz_lidar_m, dtype=np.float64)
    return points[:, 0:1] * matrix[:3, 0] + points[:, 1:2] * matrix[:3, 1] + points[:, 2:3] * matrix[:3, 2] + matrix[:3, 3]


def _into_ego_frame(ego_SE3_lidar: SE3, xyz_lidar_m: NDArray[np.float32], group: h5py.Group, path: Path) -> NDArray[np.float64]:
    """Lidar-frame points moved into the ego frame, as float16 values where every point lies within
    :data:`FLOAT16_SNAP_M` of them: AV2's float16 values that a writer moved into the lidar's frame in float32 come back
    bit for bit, but for coordinates below float16's normal range, which an export lists (:data:`EGO_FIX`)."""
    moved = lidar_to_ego_m(ego_SE3_lidar, xyz_lidar_m)
    half = moved.astype(np.float16).astype(np.float64)
    finite = np.isfinite(moved).all(axis=1)
    out = half if np.all(np.abs(half - moved)[finite] <= FLOAT16_SNAP_M) else moved
    if EGO_FIX_ROWS in group:
        rows, values = _array(path, group, EGO_FIX_ROWS).reshape(-1), _array(path, group, EGO_FIX)
        if rows.dtype.kind not in "iu" or values.shape != (len(rows), 3) or len(rows) and not 0 <= rows.min() <= rows.max() < len(out):
            raise InputError(path, f"sweep {group.name.lstrip('/')}: {EGO_FIX_ROWS} and {EGO_FIX} do not fit its lidar rows")
        out[rows] = values
    return out


def _is_rigid(matrix: NDArray[Any]) -> bool:
    """A (4, 4) SE(3) matrix within float32's rounding: finite, an orthonormal rotation of determinant 1, 0 0 0 1."""
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all() or np.abs(matrix[:3, 3]).max() > 1e7:
        return False
    rotation = matrix[:3, :3].astype(np.float64)
    return bool(np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) and abs(np.linalg.det(rotation) - 1) < 1e-4
                and np.allclose(matrix[3], (0, 0, 0, 1)))


def _pair(path: Path, log_id: str, group0: h5py.Group, sweep0: SweepRecord, sweep1: SweepRecord, labelled: bool) -> FramePair:
    name = group0.name.lstrip("/")
    composed = SE3.from_matrix(sweep1.city_SE3_ego).inverse().compose(SE3.from_matrix(sweep0.city_SE3_ego)).as_matrix()
    if "ego_motion" in group0:
        motion_av2 = _array(path, group0, "ego_motion").astype(np.float32)
    else:  # an unlabelled sweep: the poses' composition
        motion_av2 = composed.astype(np.float32)
    motion = motion_av2.astype(np.float64)
    if not _is_rigid(motion) or not (np.allclose(motion[:3, :3], composed[:3, :3], atol=1e-3)
                                     and np.allclose(motion[:3, 3], composed[:3, 3], atol=MOTION_TOLERANCE_M)):
        raise InputError(path, f"sweep {name}: ego_motion is no rigid transform, or not the one its poses make "
                               f"(inverse(pose of the next sweep) · pose, within {MOTION_TOLERANCE_M} m)")
    if not labelled:
        return FramePair(log_id, sweep0, sweep1, motion, motion_av2)
    missing = [key for key in _LABELS if key not in group0]
    if missing:
        raise InputError(path, f"sweep {name} of a labelled split has no {', '.join(missing)}")
    count, finite = sweep0.num_points_raw, sweep0.finite_rows
    flow = _array(path, group0, "flow")
    if flow.shape != (count, 3) or not np.isfinite(flow).all():
        raise InputError(path, f"sweep {name}: flow is {flow.shape}{'' if np.isfinite(flow).all() else ' with NaN/inf'}: "
                               f"expected ({count}, 3) finite values, a row per point")
    flow = flow.astype(np.float32)
    valid = _array(path, group0, "flow_is_valid").reshape(-1).astype(bool)
    category = _array(path, group0, "flow_category_indices").reshape(-1).astype(np.uint8)
    instance = (_array(path, group0, "flow_instance_id").reshape(-1).astype(np.int16) if "flow_instance_id" in group0
                else np.zeros(count, np.int16))
    if not (len(flow) == len(valid) == len(category) == len(instance) == count):
        raise InputError(path, f"sweep {name}: flow, flow_is_valid, flow_category_indices, flow_instance_id have "
                               f"{len(flow)}, {len(valid)}, {len(category)}, {len(instance)} rows for {count} points")
    residual = np.zeros((count, 3), np.float32)
    for rows in (sweep0.row_index, np.setdiff1d(finite.row_index, sweep0.row_index)):  # pc0's rows as pc0 alone
        points = sweep0.lidar_m[rows].astype(np.float64)
        residual[rows] = (flow[rows].astype(np.float64) - (points @ motion[:3, :3].T + motion[:3, 3] - points)).astype(np.float32)
    rigid_av2 = av2_rigid_flow_m(sweep0, motion_av2)
    moved = np.flatnonzero(sweep0.is_finite & np.any(flow != rigid_av2, axis=1)).astype(np.int32)
    dynamic = np.zeros(count, bool)
    dynamic[finite.row_index] = is_dynamic_float32(flow[finite.row_index], rigid_av2[finite.row_index], DYNAMIC_THRESHOLD_M, finite)
    # Their ground mask is the 2024 point set's ground: its own rule and the extra points it keeps need the map.
    truth = SweepTruth(residual, valid, category, instance, sweep0.ground_mask.copy(), moved, flow[moved], dynamic)
    return FramePair(log_id, sweep0, sweep1, motion, motion_av2, labels=truth.labels(sweep0),
                     av2_truth=truth.av2_truth(sweep0, motion_av2), challenge2024=truth.challenge2024(sweep0), sweep_truth=truth)


__all__ = ["EGO_FIX", "EGO_FIX_ROWS", "FLOAT16_SNAP_M", "IMPORT_NOTE", "POINTS_FRAME_ATTR", "WRITER", "WRITER_ATTR", "ImportCounts", "OsfPointsFrame",
           "declared_bytes", "file_mounting", "file_points_frame", "iter_osf_pairs", "lidar_to_ego_m", "pose_convention_note"]
