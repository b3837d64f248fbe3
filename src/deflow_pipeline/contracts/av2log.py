"""One raw AV2 sensor log, read once: sweep list, poses, cuboids and ground-height raster (:meth:`AV2Log.open`); each
sweep file when asked (:meth:`AV2Log.read_sweep`). Every problem with the files is an
:class:`~deflow_pipeline.errors.InputError` naming the file. Sweeps are in the ego frame; the calibration is read
only for a sensor's pose (:func:`ego_SE3_sensor`).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
from av2.evaluation.scene_flow.constants import CATEGORY_TO_INDEX
from av2.geometry.sim2 import Sim2
from av2.map.map_api import GroundHeightLayer
from numpy.typing import NDArray

from deflow_pipeline.errors import InputError
from deflow_pipeline.geometry import SE3, quaternions_to_rotations

LIDAR_SUBDIR = Path("sensors") / "lidar"
POSES_FILE = "city_SE3_egovehicle.feather"
ANNOTATIONS_FILE = "annotations.feather"
MAP_SUBDIR = "map"
GROUND_RASTER_GLOB = "*_ground_height_surface____*.npy"
SIM2_GLOB = "*___img_Sim2_city.json"

POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
LIDAR_XYZ_COLUMNS = ("x", "y", "z")
ANNOTATION_COLUMNS = (
    "timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
    "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m", "num_interior_pts",
)  # fmt: skip

NonFinitePolicy = Literal["drop", "error"]
#: A unit quaternion's norm may differ from 1 by this much (file rounding); more is not a rotation.
QUATERNION_NORM_TOLERANCE = 1e-3
#: No coordinate of an AV2 file (points in the ego frame, poses in the city frame) is farther than this.
MAX_COORDINATE_M = 1e7
#: A ground raster must give a height for at least this share of a sweep's points.
MIN_GROUND_COVERAGE = 0.5


def read_feather(path: Path, columns: tuple[str, ...], optional: tuple[str, ...] = ()) -> pa.Table:
    """Read the named columns of a feather file (and those of ``optional`` it has); a missing, truncated or foreign
    file is an InputError."""
    if not path.is_file():
        raise InputError(path, "missing")
    try:
        table = feather.read_table(path, memory_map=False)
    except (pa.ArrowException, OSError, ValueError) as error:
        raise InputError(path, f"unreadable feather file ({type(error).__name__}: {error})") from None
    missing = [name for name in columns if name not in table.column_names]
    if missing:
        raise InputError(path, f"lacks column(s) {', '.join(missing)} (has {', '.join(table.column_names)})")
    return table.select([*columns, *(name for name in optional if name in table.column_names)])


@dataclass(frozen=True)
class Cuboids:
    """The annotated cuboids of one sweep, in file order; poses in that sweep's ego frame (metres)."""

    track_uuid: tuple[str, ...]
    category: tuple[str, ...]
    category_index: NDArray[np.uint8]  # (K,) av2's scene-flow index, 1..30 (0 is background)
    size_lwh_m: NDArray[np.float64]  # (K, 3) length (x), width (y), height (z)
    ego_SE3_object_rotation: NDArray[np.float64]  # (K, 3, 3)
    ego_SE3_object_translation: NDArray[np.float64]  # (K, 3)
    num_interior_pts: NDArray[np.int64]  # (K,)

    def __len__(self) -> int:
        return len(self.track_uuid)

    def ego_SE3_object(self, k: int) -> SE3:
        return SE3(self.ego_SE3_object_rotation[k], self.ego_SE3_object_translation[k])

    def select(self, mask: NDArray[np.bool_]) -> Cuboids:
        keep = np.flatnonzero(mask)
        return Cuboids(
            track_uuid=tuple(self.track_uuid[k] for k in keep),
            category=tuple(self.category[k] for k in keep),
            category_index=self.category_index[keep],
            size_lwh_m=self.size_lwh_m[keep],
            ego_SE3_object_rotation=self.ego_SE3_object_rotation[keep],
            ego_SE3_object_translation=self.ego_SE3_object_translation[keep],
            num_interior_pts=self.num_interior_pts[keep],
        )

    @classmethod
    def empty(cls) -> Cuboids:
        return cls((), (), np.zeros(0, np.uint8), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, np.int64))


@dataclass(frozen=True)
class LidarSweep:
    """The finite points of one sweep file, in the ego frame at the sweep time (metres)."""

    timestamp_ns: int
    xyz_ego_m: NDArray[np.float32]  # (N, 3) AV2's float16 values, exact in float32
    row_index: NDArray[np.int32]  # (N,) row of each point in the sweep file
    num_points_raw: int  # rows in the file
    num_points_nonfinite: int  # rows dropped for NaN/inf coordinates
    laser_number: NDArray[np.uint8] | None = None  # (R,) every row of the file: which laser (< 32: the upper lidar)
    offset_ns: NDArray[np.int64] | None = None  # (R,) every row: the point's time in the sweep


@dataclass(frozen=True, eq=False)  # arrays: compared by identity
class AV2Log:
    """A log folder ``<split>/<log_id>/`` of the AV2 sensor dataset, loaded once for all its pairs (:meth:`open`)."""

    log_dir: Path
    city: str
    sweep_timestamps_ns: NDArray[np.int64]
    pose_timestamps_ns: NDArray[np.int64]  # sorted, unique
    pose_rotations: NDArray[np.float64]  # (P, 3, 3) city_SE3_ego
    pose_translations_m: NDArray[np.float64]  # (P, 3)
    pose_quaternions_wxyz: NDArray[np.float64]  # (P, 4) the pose file's own values
    ground: GroundHeightLayer
    raster_path: Path
    cuboids_by_timestamp: dict[int, Cuboids] | None  # None: opened unlabelled

    @property
    def log_id(self) -> str:
        return self.log_dir.name

    @property
    def is_labelled(self) -> bool:
        return self.cuboids_by_timestamp is not None

    @property
    def lidar_dir(self) -> Path:
        return self.log_dir / LIDAR_SUBDIR

    def sweep_path(self, timestamp_ns: int) -> Path:
        return self.lidar_dir / f"{timestamp_ns}.feather"

    def input_files(self) -> list[Path]:
        """The files of the log its pairs are made from: the sweeps, the poses, the annotations (labelled), the
        ground raster and its transform. Not the cameras, which take gigabytes and are never read."""
        map_dir = self.raster_path.parent
        files = [self.sweep_path(int(t)) for t in self.sweep_timestamps_ns] + [self.log_dir / POSES_FILE]
        files += [self.log_dir / ANNOTATIONS_FILE] if self.is_labelled else []
        files += [self.log_dir / CALIBRATION_FILE] if (self.log_dir / CALIBRATION_FILE).is_file() else []
        return files + [self.raster_path, *sorted(map_dir.glob(SIM2_GLOB))]

    def ego_SE3_up_lidar(self) -> SE3 | None:
        """The upper lidar's mounting, from the log's calibration (None for a log without that file)."""
        if not (self.log_dir / CALIBRATION_FILE).is_file():
            return None
        return ego_SE3_sensor(self.log_dir, "up_lidar", "the store (it keeps the lidar's mounting)")

    # -- loading -----------------------------------------------------------------------------------------

    @classmethod
    def open(cls, log_dir: Path, labelled: bool) -> AV2Log:
        """Load poses, cuboids (if ``labelled``) and the ground raster; check every sweep has a pose."""
        log_dir = Path(log_dir)
        if not log_dir.is_dir():
            raise InputError(log_dir, "log folder does not exist")
        lidar_dir = log_dir / LIDAR_SUBDIR
        if not lidar_dir.is_dir():
            raise InputError(log_dir, f"not an AV2 log: no {LIDAR_SUBDIR.as_posix()}/ folder")
        sweep_timestamps_ns = _sweep_timestamps(lidar_dir)
        if len(sweep_timestamps_ns) < 2:
            raise InputError(
                lidar_dir, f"holds {len(sweep_timestamps_ns)} sweep(s); a frame pair needs at least 2"
            )
        pose_timestamps_ns, quaternions, translations_m = _read_poses(log_dir / POSES_FILE)
        present = np.isin(sweep_timestamps_ns, pose_timestamps_ns)
        if not present.all():
            missing = sweep_timestamps_ns[~present]
            raise InputError(
                log_dir / POSES_FILE,
                f"no pose for {len(missing)} lidar timestamp(s), first {missing[0]} "
                f"({(LIDAR_SUBDIR / f'{missing[0]}.feather').as_posix()})",
            )
        ground, city, raster_path = _read_ground_raster(log_dir / MAP_SUBDIR)
        cuboids = _read_annotations(log_dir / ANNOTATIONS_FILE) if labelled else None
        return cls(log_dir, city, sweep_timestamps_ns, pose_timestamps_ns, quaternions_to_rotations(quaternions), translations_m,
                   quaternions, ground, raster_path, cuboids)

    # -- per-sweep access --------------------------------------------------------------------------------

    def _pose_row(self, timestamp_ns: int) -> int:
        k = int(np.searchsorted(self.pose_timestamps_ns, timestamp_ns))
        if k == len(self.pose_timestamps_ns) or self.pose_timestamps_ns[k] != timestamp_ns:
            raise InputError(self.log_dir / POSES_FILE, f"no pose for timestamp {timestamp_ns}")
        return k

    def city_SE3_ego(self, timestamp_ns: int) -> SE3:
        k = self._pose_row(timestamp_ns)
        return SE3(self.pose_rotations[k], self.pose_translations_m[k])

    def city_pose_wxyz(self, timestamp_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The pose file's own values at a timestamp: quaternion (w, x, y, z) and translation (m, city frame)."""
        k = self._pose_row(timestamp_ns)
        return self.pose_quaternions_wxyz[k], self.pose_translations_m[k]

    def cuboids(self, timestamp_ns: int) -> Cuboids:
        """The sweep's cuboids (none annotated: empty). Only for labelled logs."""
        if self.cuboids_by_timestamp is None:
            raise ValueError(f"log {self.log_id} was opened without annotations")
        return self.cuboids_by_timestamp.get(int(timestamp_ns), Cuboids.empty())

    def read_sweep(self, timestamp_ns: int, nonfinite: NonFinitePolicy = "drop") -> LidarSweep:
        return read_lidar_sweep(self.sweep_path(timestamp_ns), timestamp_ns, nonfinite)

    def is_ground(
        self, points_city_m: NDArray[np.floating], threshold_m: float, cell: Literal["truncate", "nearest"] = "truncate"
    ) -> NDArray[np.bool_]:
        """The ground rule on city-frame points: ``|z - h(x, y)| <= threshold`` or ``z < h``; NaN h: not ground.

        With ``truncate`` and av2's float32 city points this is av2's ``get_ground_points_boolean`` (its lookup, the same
        comparisons on the same dtypes); ``nearest`` rounds to the raster cell as the 2024 challenge's loader does. A raster
        with no height under most points is not this log's map (it would remove no ground, silently): an error."""
        if cell == "truncate":
            height_m = self.ground.get_ground_height_at_xy(points_city_m)
        else:
            layer = self.ground
            raster_xy = np.round(layer.array_Sim2_city.transform_point_cloud(points_city_m[:, :2])).astype(np.int64)
            inside = (raster_xy[:, 0] >= 0) & (raster_xy[:, 0] < layer.array.shape[1]) & (raster_xy[:, 1] >= 0) & (
                raster_xy[:, 1] < layer.array.shape[0])
            height_m = np.full(len(points_city_m), np.nan)
            height_m[inside] = layer.array[raster_xy[inside, 1], raster_xy[inside, 0]]
        covered = float(np.isfinite(height_m).mean()) if len(height_m) else 1.0
        if covered < MIN_GROUND_COVERAGE:
            raise InputError(self.raster_path, f"gives a ground height for only {covered:.0%} of a sweep's points "
                                                f"(raster {self.ground.array.shape[0]}×{self.ground.array.shape[1]} cells): "
                                                "not the map of this log")
        z_m = points_city_m[:, 2]
        with np.errstate(invalid="ignore"):  # NaN heights compare False: not ground, as in av2
            return (np.abs(z_m - height_m) <= threshold_m) | (z_m < height_m)


CALIBRATION_FILE = Path("calibration") / "egovehicle_SE3_sensor.feather"


def ego_SE3_sensor(log_dir: Path, sensor: str, why: str) -> SE3:
    """A sensor's pose in the ego frame (``up_lidar``: the upper lidar) from the log's calibration file; ``why``
    says in the error what needs it."""
    path = log_dir / CALIBRATION_FILE
    if not path.is_file():
        raise InputError(path, f"missing: {why} needs the pose of the sensor {sensor}, which it gives")
    try:
        table = feather.read_table(path).to_pandas()
        row = table[table["sensor_name"] == sensor].iloc[0]
        values = [float(row[name]) for name in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")]
    except (OSError, ValueError, KeyError, IndexError, pa.ArrowException) as error:
        raise InputError(path, f"has no {sensor} row with qw..qz, tx_m..tz_m ({type(error).__name__}: {error})") from None
    return SE3.from_quaternion(*values)


def _lidar_details(path: Path, table: pa.Table) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """``laser_number`` and ``offset_ns`` of every row of a sweep file (the points' lidar and time offset)."""
    try:
        laser = table.column("laser_number").to_numpy().astype(np.uint8)
        offset = table.column("offset_ns").to_numpy().astype(np.int64)
    except (pa.ArrowException, ValueError) as error:
        raise InputError(path, f"laser_number, offset_ns are not plain integers ({error})") from None
    return laser, offset


def read_lidar_sweep(path: Path, timestamp_ns: int, nonfinite: NonFinitePolicy = "drop") -> LidarSweep:
    """The finite points of a sweep file ``<timestamp_ns>.feather`` (NaN/inf rows dropped, or an error), and every
    row's laser and time offset; the file is read once."""
    table = read_feather(path, LIDAR_XYZ_COLUMNS, optional=("laser_number", "offset_ns"))
    try:
        xyz = np.stack([table.column(name).to_numpy() for name in LIDAR_XYZ_COLUMNS], axis=1)
    except (pa.ArrowException, ValueError) as error:
        raise InputError(path, f"x, y, z columns are not plain numbers ({error})") from None
    if not np.issubdtype(xyz.dtype, np.floating):
        raise InputError(path, f"x, y, z must be floating point, not {xyz.dtype}")
    num_raw = len(xyz)
    if num_raw == 0:
        raise InputError(path, "holds no points")
    with np.errstate(invalid="ignore"):
        # Coordinates a float32 cannot hold (1e300 is finite in float64) count as non-finite too.
        finite = (np.abs(xyz.astype(np.float64)) <= MAX_COORDINATE_M).all(axis=1)  # NaN compares False
    num_nonfinite = int(num_raw - finite.sum())
    if num_nonfinite and nonfinite == "error":
        raise InputError(path, f"{num_nonfinite} point(s) with NaN/inf coordinates (or beyond {MAX_COORDINATE_M:.0e} m)")
    if num_nonfinite == num_raw:
        raise InputError(path, "holds no points with finite coordinates")
    laser, offset = _lidar_details(path, table) if "offset_ns" in table.column_names and "laser_number" in table.column_names else (None, None)
    return LidarSweep(
        timestamp_ns=int(timestamp_ns),
        xyz_ego_m=xyz[finite].astype(np.float32),
        row_index=np.flatnonzero(finite).astype(np.int32),
        num_points_raw=num_raw,
        num_points_nonfinite=num_nonfinite,
        laser_number=laser,
        offset_ns=offset,
    )


def _sweep_timestamps(lidar_dir: Path) -> NDArray[np.int64]:
    by_timestamp: dict[int, Path] = {}
    for path in sorted(lidar_dir.glob("*.feather")):
        if not re.fullmatch(r"\d+", path.stem):
            raise InputError(path, "sweep files must be named <timestamp_ns>.feather")
        timestamp = int(path.stem)
        if timestamp in by_timestamp:
            raise InputError(path, f"the same timestamp as {by_timestamp[timestamp].name}: two sweeps cannot share a time")
        by_timestamp[timestamp] = path
    return np.array(sorted(by_timestamp), dtype=np.int64)


def _check_rigid(path: Path, what: str, quaternions: NDArray[np.float64], translations_m: NDArray[np.float64],
                 labels: NDArray[Any]) -> None:
    """Poses must be finite rotations (unit quaternions) and translations a float32 can hold (frames far
    from any city are a broken file, and would turn to inf where points are float32)."""
    if not (np.isfinite(quaternions).all() and np.isfinite(translations_m).all()):
        raise InputError(path, f"holds NaN/inf {what} values")
    norms = np.linalg.norm(quaternions, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUATERNION_NORM_TOLERANCE)
    if len(bad):
        raise InputError(path, f"{len(bad)} {what} quaternion(s) are not unit rotations, first at {labels[bad[0]]} "
                               f"(qw, qx, qy, qz norm {norms[bad[0]]:.3g})")
    far = (np.flatnonzero(np.abs(translations_m).max(axis=1) > MAX_COORDINATE_M) if len(translations_m)
           else np.zeros(0, dtype=np.intp))
    if len(far):
        raise InputError(path, f"{len(far)} {what} translation(s) beyond {MAX_COORDINATE_M:.0e} m, first at {labels[far[0]]}")


def _read_poses(path: Path) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    table = read_feather(path, POSE_COLUMNS)
    columns = {name: table.column(name).to_numpy() for name in POSE_COLUMNS}
    timestamps = columns["timestamp_ns"].astype(np.int64)
    quaternions = np.stack([columns[name] for name in ("qw", "qx", "qy", "qz")], axis=1).astype(np.float64)
    translations = np.stack([columns[name] for name in ("tx_m", "ty_m", "tz_m")], axis=1).astype(np.float64)
    _check_rigid(path, "pose", quaternions, translations, timestamps)
    order = np.argsort(timestamps, kind="stable")
    timestamps, quaternions, translations = timestamps[order], quaternions[order], translations[order]
    repeated = np.flatnonzero(np.diff(timestamps) == 0) + 1
    if len(repeated):
        same = np.isclose(quaternions[repeated], quaternions[repeated - 1], atol=1e-9).all(axis=1) & np.isclose(
            translations[repeated], translations[repeated - 1], atol=1e-6, rtol=0).all(axis=1)
        if not same.all():
            first = int(timestamps[repeated[~same][0]])
            raise InputError(path, f"two different poses for timestamp {first}: which one is right cannot be known")
        keep = np.ones(len(timestamps), dtype=bool)
        keep[repeated] = False  # identical repeats: one is enough
        timestamps, quaternions, translations = timestamps[keep], quaternions[keep], translations[keep]
    return timestamps, quaternions, translations


def _read_ground_raster(map_dir: Path) -> tuple[GroundHeightLayer, str, Path]:
    rasters = sorted(map_dir.glob(GROUND_RASTER_GLOB)) if map_dir.is_dir() else []
    if len(rasters) != 1:
        found = "none" if not rasters else ", ".join(path.name for path in rasters)
        raise InputError(map_dir, f"needs exactly one ground-height raster {GROUND_RASTER_GLOB} (found {found})")
    sim2_files = sorted(map_dir.glob(SIM2_GLOB))
    if len(sim2_files) != 1:
        raise InputError(map_dir, f"needs exactly one raster transform {SIM2_GLOB} (found {len(sim2_files)})")
    try:
        scale = json.loads(sim2_files[0].read_text()).get("s")
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not math.isfinite(scale) or scale <= 0:
            # av2 divides by it (a ZeroDivisionError that names no file)
            raise InputError(sim2_files[0], f"not a Sim(2) transform (its scale s must be a finite number > 0, not {scale!r})")
        Sim2.from_json(sim2_files[0])
    except (OSError, ValueError, KeyError, TypeError, AttributeError, ArithmeticError) as error:
        raise InputError(sim2_files[0], f"not a Sim(2) transform (JSON with R, t, s: {type(error).__name__}: {error})") from None
    try:
        ground = GroundHeightLayer.from_file(map_dir)
    except (OSError, ValueError, KeyError, EOFError) as error:
        raise InputError(rasters[0], f"unreadable ground-height raster ({type(error).__name__}: {error})") from None
    if ground.array.ndim != 2:
        raise InputError(rasters[0], f"ground-height raster must be 2-D, not shape {ground.array.shape}")
    city = rasters[0].stem.rsplit("____", 1)[-1]
    return ground, city, rasters[0]


def _read_annotations(path: Path) -> dict[int, Cuboids]:
    table = read_feather(path, ANNOTATION_COLUMNS)
    frame = table.to_pandas()
    numeric = ["length_m", "width_m", "height_m", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"]
    values = frame[numeric].to_numpy(dtype=np.float64)
    if not np.isfinite(values).all():
        raise InputError(path, "holds NaN/inf cuboid values")
    timestamps = frame["timestamp_ns"].to_numpy(np.int64)
    small = np.flatnonzero((values[:, 0:3] <= 0).any(axis=1))
    if len(small):
        raise InputError(path, f"{len(small)} cuboid(s) with a size <= 0, first at timestamp {timestamps[small[0]]} "
                               f"(length, width, height {values[small[0], 0:3].tolist()} m)")
    _check_rigid(path, "cuboid", values[:, 3:7], values[:, 7:10], timestamps)
    rotations = quaternions_to_rotations(values[:, 3:7])
    tracks = frame["track_uuid"].astype(str).to_numpy()
    categories = frame["category"].astype(str).to_numpy()
    interior = frame["num_interior_pts"].to_numpy(np.int64)
    unknown = sorted(set(categories) - (set(CATEGORY_TO_INDEX) - {"NONE"}))
    if unknown:
        raise InputError(path, f"unknown cuboid categor(ies) {', '.join(unknown[:5])}")
    category_index = np.array([CATEGORY_TO_INDEX[name] for name in categories], dtype=np.uint8)
    by_timestamp: dict[int, Cuboids] = {}
    order = np.argsort(timestamps, kind="stable")  # stable: file order is kept within a sweep
    boundaries = np.flatnonzero(np.diff(timestamps[order])) + 1
    for rows in np.split(order, boundaries):
        if len(rows) == 0:
            continue
        by_timestamp[int(timestamps[rows[0]])] = Cuboids(
            track_uuid=tuple(tracks[rows]),
            category=tuple(categories[rows]),
            category_index=category_index[rows],
            size_lwh_m=values[rows, 0:3],
            ego_SE3_object_rotation=rotations[rows],
            ego_SE3_object_translation=values[rows, 7:10],
            num_interior_pts=interior[rows],
        )
    return by_timestamp
