"""SeFlow's pseudo-labels of a log: DUFOMap's dynamic/static label per point, HDBSCAN's cluster of the dynamic ones.

DUFOMap builds one map per log from every whole sweep, ray-cast from the upper lidar's origin (its mounting from
the store) in the log's first ego frame (city coordinates would overflow its float32), cropped to
``min_range_m < ‖p‖ < max_range_m``; a point is dynamic when its voxel was seen empty. As the SeFlow reference:
dynamic only off the ground and inside the range; then per sweep HDBSCAN on the dynamic points (``min_cluster_size``
20, ``cluster_selection_epsilon`` 0.7 m), clusters from 1, noise 0. Deterministic for the same input.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.contracts.pairs import SweepRecord
from deflow_pipeline.errors import InputError
from deflow_pipeline.geometry import SE3
from deflow_pipeline.settings.pseudolabels import ClusterSettings, DufomapSettings

RAY_ORIGIN_SENSOR = "up_lidar"


@dataclass(frozen=True)
class SweepLabels:
    """One sweep's pseudo-labels, over the rows of its sweep file."""

    timestamp_ns: int
    dynamic: NDArray[np.uint8]  # (R,) 1: DUFOMap dynamic (off the ground, in range), else 0
    cluster: NDArray[np.int16]  # (R,) 0: static, noise or no clustering; k >= 1: a dynamic cluster


@dataclass(frozen=True)
class LogLabelTiming:
    dufomap_s: float
    cluster_s: float


def _dufomap_class() -> type:
    """DUFOMap's mapper, its native logging quiet. glog writes a log file per process into the temporary folder
    (``/tmp/dufomap_cpp.*.INFO.*``) and DUFOMap logs its settings at INFO for every map: glog reads these variables
    when the library loads, so they are set before its first import, and only errors reach stderr, never a file."""
    os.environ.setdefault("GLOG_minloglevel", "2")
    os.environ.setdefault("GLOG_logtostderr", "1")
    from dufomap import dufomap  # the optional 'seflow' extra

    return dufomap


def label_log(
    where: Path, sweeps: Sequence[SweepRecord], ego_SE3_sensor: SE3, dufomap: DufomapSettings, cluster: ClusterSettings,
    min_sweeps: int, threads: int = 1,
) -> tuple[list[SweepLabels], LogLabelTiming]:
    """Pseudo-labels of every sweep of a log (``sweeps`` in time order, as the store holds them: every finite point
    goes into the map, the kept ones are labelled); ``ego_SE3_sensor``: the ray origin; ``where`` names the log."""
    Dufomap = _dufomap_class()

    if len(sweeps) < min_sweeps:
        raise InputError(where, f"has {len(sweeps)} sweep(s); a DUFOMap map needs at least min_sweeps = "
                                f"{min_sweeps} to tell moving from static")
    world_SE3_city = SE3.from_matrix(sweeps[0].city_SE3_ego).inverse()
    started = time.perf_counter()
    mapper = Dufomap(dufomap.resolution_m, dufomap.inflate_hits_m, dufomap.inflate_unknown_voxels, num_threads=threads)
    mapper.setCluster(dufomap.cluster_depth, dufomap.cluster_min_voxels, dufomap.cluster_max_distance_m)
    prepared = []
    for sweep in sweeps:
        finite = sweep.finite_rows.row_index
        world_SE3_sensor = world_SE3_city.compose(SE3.from_matrix(sweep.city_SE3_ego)).compose(ego_SE3_sensor)
        points_sensor = ego_SE3_sensor.inverse().transform_points(sweep.lidar_m[finite].astype(np.float64))
        distance = np.linalg.norm(points_sensor, axis=1)
        integrated = (distance > dufomap.min_range_m) & (distance < dufomap.max_range_m)
        mapper.run(points_sensor[integrated], world_SE3_sensor.as_matrix(), cloud_transform=True)
        prepared.append((sweep, finite, points_sensor, integrated, world_SE3_sensor))
    mapper.oncePropagateCluster(if_propagate=True, if_cluster=True)
    void = [(np.asarray(mapper.segment(points, pose.as_matrix(), cloud_transform=True)) > 0) & integrated
            for _, _, points, integrated, pose in prepared]
    dufomap_s = time.perf_counter() - started
    started = time.perf_counter()
    labels = []
    for (sweep, finite, _, _, _), void_of_finite in zip(prepared, void):
        rows = sweep.row_index  # the kept rows (non-ground): only they are labelled
        position = np.searchsorted(finite, rows)
        on = void_of_finite[position]
        dynamic = np.zeros(sweep.num_points_raw, dtype=np.uint8)
        dynamic[rows[on]] = 1
        clusters = np.zeros(sweep.num_points_raw, dtype=np.int16)
        clusters[rows[on]] = cluster_ids(sweep.lidar_m[rows[on]].astype(np.float64), cluster)
        labels.append(SweepLabels(sweep.timestamp_ns, dynamic, clusters))
    return labels, LogLabelTiming(dufomap_s, time.perf_counter() - started)


def cluster_ids(points_m: NDArray[np.float64], settings: ClusterSettings) -> NDArray[np.int16]:
    """HDBSCAN cluster of each point, from 1; noise 0; all 0 when there are fewer points than a cluster needs."""
    if len(points_m) < settings.min_cluster_size:
        return np.zeros(len(points_m), dtype=np.int16)
    # The ``hdbscan`` package (scikit-learn-contrib, the reference's): scikit-learn 1.9.1's own HDBSCAN raised a
    # TypeError inside its epsilon search on some synthetic logs (docs/decisions.md, SeFlow).
    import hdbscan  # the optional 'seflow' extra

    found = hdbscan.HDBSCAN(min_cluster_size=settings.min_cluster_size, min_samples=settings.min_samples,
                            cluster_selection_epsilon=settings.cluster_selection_epsilon_m).fit_predict(points_m)
    return (np.asarray(found) + 1).astype(np.int16)


__all__ = ["ClusterSettings", "DufomapSettings", "LogLabelTiming", "SweepLabels", "cluster_ids", "label_log"]
