"""Write a synthetic scene as one AV2 sensor log, in the files and dtypes of the AV2 sensor dataset:

    <log_id>/sensors/lidar/<timestamp_ns>.feather    x, y, z float16 (ego frame), intensity, laser_number, offset_ns
    <log_id>/city_SE3_egovehicle.feather             poses at 100 Hz plus every lidar timestamp
    <log_id>/annotations.feather                     labelled splits: cuboids in each sweep's ego frame
    <log_id>/calibration/, map/                      the sensors' poses and intrinsics; ground raster, Sim(2), vector map
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.feather as feather
from numpy.typing import NDArray

from deflow_pipeline.geometry import SE3
from deflow_pipeline.synth.config import SynthConfig
from deflow_pipeline.synth.lidar import DOWN_LIDAR_XYZ_M, UP_LIDAR_XYZ_M, RayPattern, RenderedSweep, render_sweep
from deflow_pipeline.synth.scene import Scene

RASTER_CELL_M = 0.3  # AV2's ground-height raster resolution
RASTER_NAN_MARGIN_M = 10.0  # the raster extends this far beyond the mapped area, with NaN heights


def rotation_to_quaternion(rotation: NDArray[np.float64]) -> NDArray[np.float64]:
    """3×3 rotation → unit quaternion (qw, qx, qy, qz) with qw >= 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def _pose_row(pose: SE3) -> dict[str, float]:
    qw, qx, qy, qz = rotation_to_quaternion(pose.rotation)
    tx, ty, tz = pose.translation
    return {"qw": qw, "qx": qx, "qy": qy, "qz": qz, "tx_m": tx, "ty_m": ty, "tz_m": tz}


@dataclass(frozen=True)
class WrittenLog:
    log_dir: Path
    sweeps: tuple[RenderedSweep, ...]
    num_annotations: int


def write_log(scene: Scene, config: SynthConfig, log_dir: Path, labelled: bool, keep_sweeps: bool = False) -> WrittenLog:
    """Render and write every sweep of ``scene`` into ``log_dir`` (which must not exist yet)."""
    log_dir.mkdir(parents=True)
    lidar_dir = log_dir / "sensors" / "lidar"
    lidar_dir.mkdir(parents=True)
    pattern = RayPattern.build(config.lidar)
    noise_streams = np.random.SeedSequence([config.seed, int(scene.start_ns % 2**32), 11]).spawn(
        len(scene.lidar_timestamps_ns)
    )
    annotation_rows: list[dict[str, object]] = []
    kept: list[RenderedSweep] = []
    for timestamp, stream in zip(scene.lidar_timestamps_ns, noise_streams):
        sweep = render_sweep(scene, pattern, config.lidar, int(timestamp), np.random.default_rng(stream))
        _write_sweep(sweep, lidar_dir / f"{int(timestamp)}.feather")
        if labelled:
            annotation_rows += _annotations(scene, sweep, config.lidar.max_range_m)
        if keep_sweeps:
            kept.append(sweep)
    _write_poses(scene, log_dir / "city_SE3_egovehicle.feather")
    if labelled:
        _write_annotations(annotation_rows, log_dir / "annotations.feather")
    _write_calibration(log_dir / "calibration")
    _write_map(scene, log_dir / "map")
    return WrittenLog(log_dir, tuple(kept), len(annotation_rows))


def _write_sweep(sweep: RenderedSweep, path: Path) -> None:
    xyz = sweep.xyz_ego_m.astype(np.float16)
    table = pa.table(
        {
            "x": xyz[:, 0],
            "y": xyz[:, 1],
            "z": xyz[:, 2],
            "intensity": sweep.intensity,
            "laser_number": sweep.laser_number,
            "offset_ns": sweep.offset_ns,
        }
    )
    feather.write_feather(table, path, compression="lz4")


def _write_poses(scene: Scene, path: Path) -> None:
    rows = [{"timestamp_ns": int(t), **_pose_row(scene.city_SE3_ego(int(t)))} for t in scene.pose_timestamps_ns]
    frame = pd.DataFrame(rows).astype({"timestamp_ns": np.int64})
    feather.write_feather(frame, path, compression="lz4")


def _annotations(scene: Scene, sweep: RenderedSweep, max_range_m: float) -> list[dict[str, object]]:
    """One row per annotated object within range of the ego, with its ray-cast hit count."""
    ego_SE3_city = scene.city_SE3_ego(sweep.timestamp_ns).inverse()
    hits = np.bincount(sweep.hit_object[sweep.hit_object >= 0], minlength=len(scene.objects))
    rows = []
    for k, obj in enumerate(scene.objects):
        if not obj.annotated:
            continue
        ego_SE3_object = ego_SE3_city.compose(scene.city_SE3_object(k, sweep.timestamp_ns))
        if np.linalg.norm(ego_SE3_object.translation[:2]) > max_range_m:
            continue
        length, width, height = obj.size_lwh_m
        rows.append(
            {
                "timestamp_ns": sweep.timestamp_ns,
                "track_uuid": obj.track_uuid,
                "category": obj.category,
                "length_m": float(length),
                "width_m": float(width),
                "height_m": float(height),
                **_pose_row(ego_SE3_object),
                "num_interior_pts": int(hits[k]),
            }
        )
    return rows


def _write_annotations(rows: list[dict[str, object]], path: Path) -> None:
    columns = [
        "timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
        "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m", "num_interior_pts",
    ]  # fmt: skip
    frame = pd.DataFrame(rows, columns=columns).astype(
        {"timestamp_ns": np.int64, "num_interior_pts": np.int64, "track_uuid": object, "category": object}
    )
    feather.write_feather(frame, path, compression="lz4")


def _write_calibration(calibration_dir: Path) -> None:
    calibration_dir.mkdir()
    identity = SE3(np.eye(3), np.zeros(3))
    rows = [
        {"sensor_name": name, **_pose_row(SE3(identity.rotation, position))}
        for name, position in (("up_lidar", UP_LIDAR_XYZ_M), ("down_lidar", DOWN_LIDAR_XYZ_M))
    ]
    feather.write_feather(pd.DataFrame(rows), calibration_dir / "egovehicle_SE3_sensor.feather", compression="lz4")
    intrinsics = pd.DataFrame(
        {
            "sensor_name": pd.Series([], dtype=object),
            **{name: pd.Series([], dtype=np.float64) for name in ("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "k3")},
            "height_px": pd.Series([], dtype=np.uint16),
            "width_px": pd.Series([], dtype=np.uint16),
        }
    )  # no cameras: the generator renders lidar only
    feather.write_feather(intrinsics, calibration_dir / "intrinsics.feather", compression="lz4")


def _write_map(scene: Scene, map_dir: Path) -> None:
    """Ground-height raster (float16, NaN outside the mapped area), its Sim(2), and a minimal vector map."""
    map_dir.mkdir()
    origin = np.floor((scene.map_min_xy_m - RASTER_NAN_MARGIN_M) / RASTER_CELL_M) * RASTER_CELL_M
    far = scene.map_max_xy_m + RASTER_NAN_MARGIN_M
    width, height = (np.ceil((far - origin) / RASTER_CELL_M)).astype(int)
    # av2 reads cell (row, col) = (int(y_img), int(x_img)) with img = (city - origin) / cell: sample centres.
    cols = origin[0] + (np.arange(width) + 0.5) * RASTER_CELL_M
    rows = origin[1] + (np.arange(height) + 0.5) * RASTER_CELL_M
    grid = np.stack(np.meshgrid(cols, rows), axis=-1)  # (H, W, 2)
    heights = scene.terrain.height_m(grid.reshape(-1, 2)).reshape(height, width)
    inside = np.all((grid >= scene.map_min_xy_m) & (grid <= scene.map_max_xy_m), axis=-1)
    heights[~inside] = np.nan
    np.save(map_dir / f"{scene.log_id}_ground_height_surface____{scene.city}.npy", heights.astype(np.float16))
    sim2 = {"R": [1.0, 0.0, 0.0, 1.0], "t": [float(-origin[0]), float(-origin[1])], "s": 1.0 / RASTER_CELL_M}
    (map_dir / f"{scene.log_id}___img_Sim2_city.json").write_text(json.dumps(sim2))
    (map_dir / f"log_map_archive_{scene.log_id}____{scene.city}_city_1.json").write_text(json.dumps(_vector_map(scene)))


def _vector_map(scene: Scene) -> dict[str, object]:
    """One drivable area (the road corridor) and the ego's lane as one lane segment."""
    times = np.linspace(scene.ego.times_s[0], scene.ego.times_s[-1], 12)
    xy, yaw = scene.ego.at(times)
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    z = scene.terrain.height_m(xy)

    def polyline(offset_m: float) -> list[dict[str, float]]:
        points = xy + offset_m * normal
        return [{"x": float(p[0]), "y": float(p[1]), "z": float(h)} for p, h in zip(points, z)]

    right, left = polyline(-5.5), polyline(12.25)
    return {
        "pedestrian_crossings": {},
        "lane_segments": {
            "1": {
                "id": 1, "is_intersection": False, "lane_type": "VEHICLE",
                "left_lane_boundary": polyline(1.75), "right_lane_boundary": polyline(-1.75),
                "left_lane_mark_type": "DASHED_WHITE", "right_lane_mark_type": "SOLID_WHITE",
                "successors": [], "predecessors": [], "right_neighbor_id": None, "left_neighbor_id": None,
            }  # fmt: skip
        },
        "drivable_areas": {"2": {"id": 2, "area_boundary": right + left[::-1]}},
    }
