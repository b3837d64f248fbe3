"""A raw AV2 log's consecutive frame pairs, built in memory: the preprocess recipe without any store. Each sweep is
read once, ground removed by av2's own float32 test on the map's raster, ``ego1_SE3_ego0`` composed exactly (and as
av2's float32 ``ego1_SE3_ego0_av2``), and a labelled log's sweep t0 labelled by av2's recipe
(:mod:`deflow_pipeline.labelling.labels`); the preprocess stage writes what this yields.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.av2_rigid import city_points_float32, city_SE3_ego_float32, ego1_SE3_ego0_float32, rigid_flow_float32
from deflow_pipeline.contracts.av2log import AV2Log, LidarSweep, NonFinitePolicy
from deflow_pipeline.contracts.pairs import FramePair, SweepGaps, SweepRecord, SweepTruth, whole_sweep
from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.geometry import SE3, SweepRows
from deflow_pipeline.labelling.labels import FlowLabels, scene_flow_labels
from deflow_pipeline.settings.formats import CHALLENGE_GROUND_THRESHOLD_M


class PairRecipe(Protocol):
    """The settings the builder reads (a ``PreprocessConfig`` has them; the library needs no stage config)."""

    @property
    def ground_height_threshold_m(self) -> float: ...

    @property
    def cuboid_expansion_m(self) -> float: ...

    @property
    def nonfinite_points(self) -> NonFinitePolicy: ...


@dataclass(frozen=True)
class PreparedSweep:
    """One sweep read and ground-tested as every pair that holds it sees it."""

    sweep: LidarSweep
    city_SE3_ego: SE3
    city_SE3_ego_av2: Any  # av2's float32 pose (kornia Se3)
    keep: np.ndarray  # (N,) bool, non-ground by av2's rule, in av2's float32 arithmetic
    is_ground_2024: np.ndarray  # (N,) bool, ground by the 2024 challenge's rule

    @property
    def rows(self) -> SweepRows:
        return SweepRows(self.sweep.row_index, self.sweep.num_points_raw)

    lidar_id: NDArray[np.uint8] | None  # (R,) every row: 1 for the upper lidar (laser < 32), else 2
    lidar_dt_s: NDArray[np.float32] | None  # (R,) every row: offset_ns / 1e9

    @functools.cached_property
    def record(self) -> SweepRecord:
        """What the store keeps of the sweep: every row (the file's float16 values), av2's ground mask, the lidar
        details and the pose; made once, though two pairs hold the sweep."""
        sweep = self.sweep
        return whole_sweep(sweep.timestamp_ns, sweep.num_points_raw, sweep.row_index, sweep.xyz_ego_m, ~self.keep,
                           self.city_SE3_ego.as_matrix(), self.lidar_id, self.lidar_dt_s)

    def truth(self, labels: FlowLabels, instance_id: NDArray[np.int16]) -> SweepTruth:
        """Labels of the sweep's finite rows (every one, ground too) placed at their rows of the sweep file."""
        rows, count = self.sweep.row_index, self.sweep.num_points_raw

        def every_row(values: NDArray[Any], fill: Any = 0) -> NDArray[Any]:
            full = np.full((count, *values.shape[1:]), fill, dtype=values.dtype)
            full[rows] = values
            return full

        assert labels.track_index is not None and labels.flow_av2_m is not None
        moved = np.flatnonzero(labels.track_index >= 0)
        assert labels.is_dynamic_av2 is not None
        return SweepTruth(every_row(labels.flow_residual_m), every_row(labels.is_valid, True), every_row(labels.category_index),
                          every_row(instance_id), every_row(self.is_ground_2024, False), rows[moved].astype(np.int32),
                          labels.flow_av2_m[moved].astype(np.float32), every_row(labels.is_dynamic_av2, False))


@dataclass
class InstanceIds:
    """A log's track uuids as the authors number them: 1 + the order of first annotation (0: no object)."""

    ids: dict[str, int] = field(default_factory=dict)

    def see(self, tracks: Sequence[str]) -> None:
        for track in tracks:
            self.ids.setdefault(track, len(self.ids) + 1)

    def of(self, track_index: NDArray[np.int32], tracks: Sequence[str]) -> NDArray[np.int16]:
        """The id of each point's track (``track_index`` into ``tracks``, -1 for none)."""
        lookup = np.array([0, *(self.ids[track] for track in tracks)], dtype=np.int64)
        if lookup.max() > np.iinfo(np.int16).max:
            raise PipelineError(f"{len(self.ids)} tracks in one log: more than int16 instance ids hold")
        return lookup[track_index + 1].astype(np.int16)


def prepare_sweep(av2_log: AV2Log, timestamp_ns: int, config: PairRecipe) -> PreparedSweep:
    nonfinite: NonFinitePolicy = config.nonfinite_points
    sweep = av2_log.read_sweep(timestamp_ns, nonfinite=nonfinite)
    city_SE3_ego = av2_log.city_SE3_ego(timestamp_ns)
    city_SE3_ego_av2 = city_SE3_ego_float32(*av2_log.city_pose_wxyz(timestamp_ns))
    # av2's ground test as its loader runs it (float32 city points from kornia, then the raster): a point within
    # float32 rounding of the threshold is ground here exactly when it is in av2's masks and annotation files.
    points_city_av2 = city_points_float32(city_SE3_ego_av2, sweep.xyz_ego_m, SweepRows(sweep.row_index, sweep.num_points_raw))
    is_ground = av2_log.is_ground(points_city_av2, config.ground_height_threshold_m)
    # The 2024 challenge's loader works in float64 (its own poses): so does its rule here.
    is_ground_2024 = av2_log.is_ground(city_SE3_ego.transform_points(sweep.xyz_ego_m), CHALLENGE_GROUND_THRESHOLD_M, cell="nearest")
    laser, offset_ns = sweep.laser_number, sweep.offset_ns  # None: a sweep file without them
    return PreparedSweep(sweep=sweep, city_SE3_ego=city_SE3_ego, city_SE3_ego_av2=city_SE3_ego_av2, keep=~is_ground,
                         is_ground_2024=is_ground_2024,
                         lidar_id=None if laser is None else np.where(laser < 32, 1, 2).astype(np.uint8),
                         lidar_dt_s=None if offset_ns is None else (offset_ns / 1e9).astype(np.float32))


def iter_log_pairs(av2_log: AV2Log, config: PairRecipe, counters: dict[str, Any] | None = None) -> Iterator[FramePair]:
    """The log's consecutive pairs, one at a time; each sweep is read and ground-tested once. Sweeps not
    :data:`PAIR_INTERVAL_S` apart make no pair: the chain splits there (``counters``: ``sweep_gaps_split`` and the
    first); a log without any pair is an :class:`InputError`."""
    timestamps = [int(t) for t in av2_log.sweep_timestamps_ns]
    previous: PreparedSweep | None = None
    instances = InstanceIds()
    gaps = SweepGaps()
    for t0, t1 in zip(timestamps[:-1], timestamps[1:]):
        if gaps.split(t0, t1):
            previous = None
            continue
        s0 = previous if previous is not None else prepare_sweep(av2_log, t0, config)
        s1 = prepare_sweep(av2_log, t1, config)
        if counters is not None:
            counters["nonfinite_points_dropped"] += s1.sweep.num_points_nonfinite + (
                s0.sweep.num_points_nonfinite if previous is None else 0
            )
        ego1_SE3_ego0 = s1.city_SE3_ego.inverse().compose(s0.city_SE3_ego)
        # av2's float32 ego motion and rigid flow (its annotation files' convention), over the whole sweep as av2 does.
        ego1_SE3_ego0_av2 = ego1_SE3_ego0_float32(s0.city_SE3_ego_av2, s1.city_SE3_ego_av2)
        rigid_av2 = rigid_flow_float32(ego1_SE3_ego0_av2, s0.sweep.xyz_ego_m, s0.rows)
        truth = None
        if av2_log.is_labelled:
            instances.see(av2_log.cuboids(t0).track_uuid)
            # Labelled over the whole sweep, as av2 does, so that its float32 arithmetic sees av2's own arrays.
            every = scene_flow_labels(s0.sweep.xyz_ego_m.astype(np.float64), av2_log.cuboids(t0), av2_log.cuboids(t1),
                                      ego1_SE3_ego0, config.cuboid_expansion_m, rigid_av2, s0.rows)
            truth = s0.truth(every, instances.of(_tracks(every), every.tracks))
        record0 = s0.record
        yield FramePair(
            log_id=av2_log.log_id, sweep0=record0, sweep1=s1.record, ego1_SE3_ego0=ego1_SE3_ego0.as_matrix(),
            ego1_SE3_ego0_av2=ego1_SE3_ego0_av2,
            # The pair's labels and 2024 point set are the reader's views of the sweep's labels: the same by construction.
            labels=truth.labels(record0) if truth is not None else None,
            av2_truth=truth.av2_truth(record0, ego1_SE3_ego0_av2) if truth is not None else None,
            challenge2024=truth.challenge2024(record0) if truth is not None else None,
            sweep_truth=truth,
        )
        previous = s1
        gaps.pairs += 1
    if counters is not None:
        counters.update(gaps.counters())
    if not gaps.pairs:
        raise InputError(av2_log.sweep_path(timestamps[0]).parent, gaps.no_pair(f"holds {len(timestamps)} sweep(s)"))


def _tracks(labels: FlowLabels) -> NDArray[np.int32]:
    if labels.track_index is None:
        raise ValueError("labels made without tracks: scene_flow_labels always gives them")
    return labels.track_index


__all__ = ["InstanceIds", "PairRecipe", "PreparedSweep", "iter_log_pairs", "prepare_sweep"]
