"""A raw AV2 log's consecutive frame pairs, built in memory: the preprocess recipe without any store.

Per pair: each sweep read once (non-finite rows dropped or refused), ground removed by av2's own float32 test
on the map's raster, ``ego1_SE3_ego0`` composed exactly from the city poses (and av2's float32
``ego1_SE3_ego0_av2``), each sweep's record (its kept points, rows and pose) made once, and for a labelled log
every point of sweep t0
labelled by av2's recipe (:mod:`deflow_pipeline.labelling.labels`): our labels, av2's truth, and the 2024
challenge's point set. The preprocess stage writes what this yields (:mod:`deflow_pipeline.contracts.pairs`).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.contracts.av2log import AV2Log, LidarSweep, NonFinitePolicy
from deflow_pipeline.contracts.pairs import Av2Truth, Challenge2024Points, FramePair, PairLabels, SweepRecord
from deflow_pipeline.errors import PipelineError
from deflow_pipeline.geometry import SE3, SweepRows
from deflow_pipeline.labelling.av2_rigid import (
    city_points_float32,
    city_SE3_ego_float32,
    ego1_SE3_ego0_float32,
    rigid_flow_float32,
)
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

    @functools.cached_property
    def record(self) -> SweepRecord:
        """What the store keeps of the sweep: its non-ground points (the file's float16 values), rows and pose;
        made once, though two pairs hold the sweep."""
        return SweepRecord(timestamp_ns=self.sweep.timestamp_ns, points_m=self.sweep.xyz_ego_m[self.keep].astype(np.float16),
                           row_index=self.sweep.row_index[self.keep], city_SE3_ego=self.city_SE3_ego.as_matrix(),
                           num_points_raw=self.sweep.num_points_raw, num_points_nonfinite=self.sweep.num_points_nonfinite)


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
    return PreparedSweep(sweep=sweep, city_SE3_ego=city_SE3_ego, city_SE3_ego_av2=city_SE3_ego_av2,
                          keep=~is_ground, is_ground_2024=is_ground_2024)


def iter_log_pairs(av2_log: AV2Log, config: PairRecipe, counters: dict[str, int] | None = None) -> Iterator[FramePair]:
    """The log's consecutive pairs, one at a time; each sweep is read and ground-tested once."""
    timestamps = [int(t) for t in av2_log.sweep_timestamps_ns]
    previous: PreparedSweep | None = None
    instances = InstanceIds()
    for t0, t1 in zip(timestamps[:-1], timestamps[1:]):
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
        # The 2024 challenge also scores a few points av2's ground rule removes: labelled beside pc0.
        extra = ~s0.keep & ~s0.is_ground_2024
        labels, challenge = None, None
        if av2_log.is_labelled:
            instances.see(av2_log.cuboids(t0).track_uuid)
            # Labelled over the whole sweep, as av2 does, so that its float32 arithmetic sees av2's own arrays.
            every = scene_flow_labels(s0.sweep.xyz_ego_m.astype(np.float64), av2_log.cuboids(t0), av2_log.cuboids(t1),
                                      ego1_SE3_ego0, config.cuboid_expansion_m, rigid_av2, s0.rows)
            labels, extra_labels = every.rows(np.flatnonzero(s0.keep)), every.rows(np.flatnonzero(extra))
            challenge = Challenge2024Points(
                pc0_is_ground=s0.is_ground_2024[s0.keep],
                extra_ego0_m=s0.sweep.xyz_ego_m[extra].astype(np.float16),
                extra_index=s0.sweep.row_index[extra],
                extra_flow_residual_m=extra_labels.flow_residual_m,
                extra_flow_is_valid=extra_labels.is_valid,
                extra_flow_category=extra_labels.category_index,
            )
        yield FramePair(
            log_id=av2_log.log_id,
            sweep0=s0.record,
            sweep1=s1.record,
            ego1_SE3_ego0=ego1_SE3_ego0.as_matrix(),
            ego1_SE3_ego0_av2=ego1_SE3_ego0_av2,
            labels=(PairLabels(labels.flow_residual_m, labels.is_valid, labels.category_index, instances.of(_tracks(labels), labels.tracks))
                    if labels else None),
            av2_truth=_av2_truth(labels) if labels else None,
            challenge2024=challenge,
        )
        previous = s1


def _tracks(labels: FlowLabels) -> NDArray[np.int32]:
    if labels.track_index is None:
        raise ValueError("labels made without tracks: scene_flow_labels always gives them")
    return labels.track_index


def _av2_truth(labels: FlowLabels) -> Av2Truth:
    if labels.flow_av2_m is None or labels.is_dynamic_av2 is None:
        raise ValueError("labels made without av2's rigid flow: preprocessing always gives it")
    return Av2Truth(labels.flow_av2_m.astype(np.float16), labels.is_dynamic_av2)


__all__ = ["InstanceIds", "PairRecipe", "PreparedSweep", "iter_log_pairs", "prepare_sweep"]
