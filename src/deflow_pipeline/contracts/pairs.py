"""The preprocessed store between preprocess and every later stage: one HDF5 file per log, a group per sweep
(docs/hdf5-schema.md), read as frame pairs and as windows of N frames.

Each sweep is stored once, whole, with its ground mask, pose and (towards its successor) labels. A pair is a sweep
and its successor (:func:`read_pair`); a window of N frames at sweep k is sweeps k-(N-2) .. k+1, each moved into the
ego frame of k+1 (:func:`read_window`). ``index.parquet`` lists every pair, so a reader knows what an artifact holds
and which windows an N allows (:func:`window_pairs`) without opening the files. Bump :data:`PAIRS_SCHEMA_VERSION`
whenever a dataset's name, dtype, frame or meaning changes: it is part of every preprocess id.
"""

from __future__ import annotations

import functools
from collections.abc import Collection, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, get_args

import h5py
import numpy as np
import pandas as pd
from numpy.typing import NDArray

from deflow_pipeline.contracts.logfile import LogFileFormat
from deflow_pipeline.errors import InputError, PipelineError, brief
from deflow_pipeline.geometry import SE3, SweepRows
from deflow_pipeline.settings.formats import DEFAULT_COMPRESSION, PAIRS_SCHEMA_VERSION, Compression

INDEX_FILE = "index.parquet"
PAIRS_FILE = LogFileFormat("pairs", "pair", PAIRS_SCHEMA_VERSION)
#: Seconds a pair's sweeps may be apart: AV2's lidar turns at 10 Hz, its sweeps 0.1 s apart within a few ms. Sweeps
#: further than half a period from that are not consecutive (a dropped sweep leaves 0.2 s): no pair or window spans them.
PAIR_INTERVAL_S = (0.05, 0.15)


@dataclass
class SweepGaps:
    """What a reader of a log's sweeps, in time order, found: the pairs it made and the gaps that split the chain."""

    pairs: int = 0
    gaps: int = 0
    first_gap: str = ""

    def split(self, t0_ns: int, t1_ns: int) -> bool:
        """Whether consecutive sweeps at ``t0_ns`` and ``t1_ns`` make no pair (not :data:`PAIR_INTERVAL_S` apart)."""
        seconds = (t1_ns - t0_ns) / 1e9
        if PAIR_INTERVAL_S[0] <= seconds <= PAIR_INTERVAL_S[1]:
            return False
        self.gaps += 1
        self.first_gap = self.first_gap or f"sweeps {t0_ns} and {t1_ns} are {seconds:.3g} s apart"
        return True

    def counters(self) -> dict[str, Any]:
        """The item record's ``sweep_gaps_split`` and ``first_sweep_gap``, where a gap split the chain: a log without one
        keeps the record it had, and so do the ids of what is made from it."""
        return {"sweep_gaps_split": self.gaps, "first_sweep_gap": self.first_gap} if self.gaps else {}

    def no_pair(self, sweeps: str) -> str:
        """Why a log of ``sweeps`` ("holds 3 sweep(s)") gave no pair."""
        gap = f" ({self.first_gap}{f', and {self.gaps - 1} more such gap(s)' if self.gaps > 1 else ''})" if self.gaps else ""
        return (f"{sweeps}; a frame pair needs at least 2, consecutive and {PAIR_INTERVAL_S[0]:g} to {PAIR_INTERVAL_S[1]:g} "
                f"s apart{gap}")


@dataclass(frozen=True)
class Challenge2024Points:
    """What the 2024 challenge's loader keeps of sweep t0 beyond this pair's pc0: its ground rule (0.4 m, nearest cell)
    removes some pc0 points and keeps a few av2's removes; those ``extra`` points are stored with their labels, never
    shown to a model, and scored with residual 0."""

    pc0_is_ground: NDArray[np.bool_]  # (N0,) pc0 points the challenge's ground rule removes
    extra_ego0_m: NDArray[np.float16]  # (M, 3) the sweep file's values, ego frame t0
    extra_index: NDArray[np.int32]  # (M,) their rows in sweep file t0
    extra_flow_residual_m: NDArray[np.float32]  # (M, 3) labels as ``flow``
    extra_flow_is_valid: NDArray[np.bool_]  # (M,)
    extra_flow_category: NDArray[np.uint8]  # (M,)

    DATASETS: ClassVar[tuple[str, ...]] = ("pc0_is_ground", "extra_ego0", "extra_index", "extra_flow", "extra_flow_is_valid", "extra_flow_category")

    def arrays(self) -> dict[str, NDArray[Any]]:
        values = (self.pc0_is_ground, self.extra_ego0_m, self.extra_index, self.extra_flow_residual_m,
                  self.extra_flow_is_valid, self.extra_flow_category)
        return dict(zip(self.DATASETS, values))


@dataclass(frozen=True)
class PairLabels:
    """Our flow labels of a pair's pc0 (the training target): float64 arithmetic on the exact poses
    (:mod:`deflow_pipeline.labelling.labels`). Residual flow: pc0 + flow = the point's position at t1, ego frame t1."""

    flow_residual_m: NDArray[np.float32]  # (N0, 3) metres per pair
    is_valid: NDArray[np.bool_]  # (N0,) False: in a cuboid whose track ends at t0
    category: NDArray[np.uint8]  # (N0,) av2's category index, 0 = background
    #: (N0,) the cuboid's track as a per-log integer (1 + the order the log's tracks are first annotated, as the
    #: authors number them), 0 for none; only points of a track annotated at t1 too. None: read without it.
    instance_id: NDArray[np.int16] | None = None


@dataclass(frozen=True)
class Av2Truth:
    """av2's ground truth of a pair's pc0, as its annotation files hold it (its float32 arithmetic:
    :mod:`deflow_pipeline.av2_rigid`): what the official metrics are computed against."""

    flow_m: NDArray[np.float16]  # (N0, 3) full flow, ego frame t0, metres per pair
    is_dynamic: NDArray[np.bool_]  # (N0,)


#: The parts of a pair beyond its points and poses, which a reader asks for by name (:func:`read_pair`):
#: training reads ``labels``, self-supervised training and inference none, evaluation the first three, an export all.
PairPart = Literal["labels", "av2_truth", "challenge2024", "sweep_truth"]
KNOWN_PARTS: frozenset[PairPart] = frozenset(get_args(PairPart))
ALL_PARTS: frozenset[PairPart] = frozenset({"labels", "av2_truth", "challenge2024"})  # what an evaluation reads
LABELS_ONLY: frozenset[PairPart] = frozenset({"labels"})
NO_PARTS: frozenset[PairPart] = frozenset()


@dataclass(frozen=True)
class SweepRecord:
    """One sweep as the store holds it: every row of its sweep file, av2's ground mask over them, and its pose.
    The sweep's *points* are its kept rows, finite and not ground (what pairs and windows read). Metres."""

    timestamp_ns: int
    #: (R, 3) every row of the sweep file in the sweep's own frame (``points_frame`` of the artifact): float16 from
    #: an AV2 sweep file (its own values), float32 from an import whose values float16 cannot hold; NaN where the
    #: file's coordinates are not finite.
    lidar_m: NDArray[np.float16] | NDArray[np.float32]
    ground_mask: NDArray[np.bool_]  # (R,) av2's ground rule (False at non-finite rows)
    city_SE3_ego: NDArray[np.float64]  # (4, 4) the sweep's pose, float64
    lidar_id: NDArray[np.uint8] | None = None  # (R,) 1: the upper lidar (laser < 32), 2: the lower; None: not known
    lidar_dt_s: NDArray[np.float32] | None = None  # (R,) each point's time offset in the sweep, seconds

    @property
    def num_points_raw(self) -> int:
        """Rows of the sweep file."""
        return len(self.lidar_m)

    @functools.cached_property
    def is_finite(self) -> NDArray[np.bool_]:
        return np.asarray(np.isfinite(self.lidar_m).all(axis=1))

    @property
    def num_points_nonfinite(self) -> int:
        """Rows dropped for NaN/inf coordinates."""
        return int(len(self.lidar_m) - np.count_nonzero(self.is_finite))

    @functools.cached_property
    def row_index(self) -> NDArray[np.int32]:
        """(N,) the kept rows, ascending: finite and not ground."""
        return np.flatnonzero(self.is_finite & ~self.ground_mask).astype(np.int32)

    @functools.cached_property
    def points_m(self) -> NDArray[np.float16] | NDArray[np.float32]:
        """(N, 3) the kept rows' points, as stored."""
        return self.lidar_m[self.row_index]

    @property
    def rows(self) -> SweepRows:
        """Where the points sit in the sweep file (av2's arithmetic runs over whole sweeps)."""
        return SweepRows(self.row_index, self.num_points_raw)

    @property
    def finite_rows(self) -> SweepRows:
        """Every finite row: the sweep av2's loader builds (ground too)."""
        return SweepRows(np.flatnonzero(self.is_finite).astype(np.int32), self.num_points_raw)


def whole_sweep(timestamp_ns: int, num_rows: int, finite_rows: NDArray[np.integer], xyz_m: NDArray[np.floating],
                is_ground: NDArray[np.bool_], city_SE3_ego: NDArray[np.float64], lidar_id: NDArray[np.uint8] | None = None,
                lidar_dt_s: NDArray[np.float32] | None = None) -> SweepRecord:
    """A sweep record from its finite rows (``xyz_m``, ``is_ground`` over them): the other rows become NaN; float16
    when it holds every value exactly (an AV2 sweep file's own values), else float32."""
    lidar = np.full((num_rows, 3), np.nan, dtype=np.float32)
    lidar[finite_rows] = xyz_m
    half = lidar.astype(np.float16)
    exact = np.array_equal(half.astype(np.float32), lidar, equal_nan=True)
    ground = np.zeros(num_rows, dtype=bool)
    ground[finite_rows] = is_ground
    return SweepRecord(int(timestamp_ns), half if exact else lidar, ground, np.asarray(city_SE3_ego, dtype=np.float64),
                       lidar_id, lidar_dt_s)


@dataclass(frozen=True)
class SweepTruth:
    """Sweep t0's labels towards t1 over every row of its sweep file (0, True, 0, 0 at non-finite rows): what a
    pair's labels and 2024 point set are taken from, and what an export of the whole sweep writes."""

    flow_residual_m: NDArray[np.float32]  # (R, 3) as PairLabels.flow_residual_m
    is_valid: NDArray[np.bool_]  # (R,)
    category: NDArray[np.uint8]  # (R,)
    instance_id: NDArray[np.int16]  # (R,)
    is_ground_2024: NDArray[np.bool_]  # (R,) the 2024 challenge's ground rule
    #: (K,) the rows whose av2 full flow is not av2's float32 rigid flow (points of a cuboid tracked to t1), and
    #: (K, 3) that flow in float32: av2's full flow of every row is its rigid flow with these rows replaced, exactly.
    av2_moved_rows: NDArray[np.int32]
    av2_moved_flow_m: NDArray[np.float32]
    is_dynamic_av2: NDArray[np.bool_]  # (R,) av2's ``is_dynamic`` (its float32 test of that flow against the rigid one)

    #: The group's datasets, in field order but ``is_ground_2024`` (``challenge2024/ground_mask``).
    DATASETS: ClassVar[tuple[str, ...]] = ("flow", "flow_is_valid", "flow_category", "flow_instance_id",
                                           "flow_av2_moved_rows", "flow_av2_moved", "flow_is_dynamic_av2")

    def arrays(self) -> dict[str, NDArray[Any]]:
        return dict(zip(self.DATASETS, (self.flow_residual_m, self.is_valid, self.category, self.instance_id,
                                        self.av2_moved_rows, self.av2_moved_flow_m, self.is_dynamic_av2)))

    def labels(self, sweep: SweepRecord) -> PairLabels:
        rows = sweep.row_index
        return PairLabels(self.flow_residual_m[rows], self.is_valid[rows], self.category[rows], self.instance_id[rows])

    def challenge2024(self, sweep: SweepRecord) -> Challenge2024Points:
        """The 2024 point set: pc0's points its rule calls ground, and the finite rows it keeps that av2's removed."""
        extra = np.flatnonzero(sweep.is_finite & sweep.ground_mask & ~self.is_ground_2024).astype(np.int32)
        return Challenge2024Points(self.is_ground_2024[sweep.row_index], sweep.lidar_m[extra].astype(np.float16), extra,
                                   self.flow_residual_m[extra], self.is_valid[extra], self.category[extra])

    def av2_full_flow_m(self, rigid_flow_m: NDArray[np.float32]) -> NDArray[np.float32]:
        """av2's full float32 flow of every row, given av2's float32 rigid flow of every row (:func:`av2_rigid_flow_m`)."""
        full = np.array(rigid_flow_m, dtype=np.float32)
        full[self.av2_moved_rows] = self.av2_moved_flow_m
        return full

    def av2_truth(self, sweep: SweepRecord, ego1_SE3_ego0_av2: NDArray[np.float32]) -> Av2Truth:
        """av2's truth of the kept rows, as its annotation files hold it (float16 flow). The rigid flow of the kept rows
        alone: av2's arithmetic gives each row of the sweep's tensor a result of its own (av2_rigid)."""
        from deflow_pipeline.av2_rigid import rigid_flow_float32  # torch and kornia: only readers of av2's truth

        rows = sweep.row_index
        full = rigid_flow_float32(ego1_SE3_ego0_av2, sweep.points_m.astype(np.float32), sweep.rows)
        moved = np.isin(self.av2_moved_rows, rows, assume_unique=True)
        full[np.searchsorted(rows, self.av2_moved_rows[moved])] = self.av2_moved_flow_m[moved]
        return Av2Truth(full.astype(np.float16), self.is_dynamic_av2[rows])


def av2_rigid_flow_m(sweep: SweepRecord, ego1_SE3_ego0_av2: NDArray[np.float32]) -> NDArray[np.float32]:
    """(R, 3) av2's float32 rigid flow of every finite row of the sweep (0 at the others): the one place the store's
    readers compute it, by av2's and kornia's own code over the sweep av2's loader builds (av2_rigid)."""
    from deflow_pipeline.av2_rigid import rigid_flow_float32  # torch and kornia: only readers of av2's truth

    finite = sweep.finite_rows
    rigid = np.zeros((sweep.num_points_raw, 3), dtype=np.float32)
    rigid[finite.row_index] = rigid_flow_float32(ego1_SE3_ego0_av2, sweep.lidar_m[finite.row_index].astype(np.float32), finite)
    return rigid


@dataclass(frozen=True)
class FramePair:
    """One frame pair: two consecutive sweeps of a log, the ego motion between them, and the parts it was read
    with (None: not stored, an unlabelled split, or not asked for). ``pc0``/``pc1`` are the two sweeps' points in
    the ego frame of t1; metres; flows are metres per pair (about 0.1 s)."""

    log_id: str
    sweep0: SweepRecord
    sweep1: SweepRecord
    ego1_SE3_ego0: NDArray[np.float64]  # (4, 4) exact composition of the poses
    ego1_SE3_ego0_av2: NDArray[np.float32]  # (4, 4) av2's float32 composition (its rigid flow, submissions)
    labels: PairLabels | None = None
    av2_truth: Av2Truth | None = None  # labelled pairs
    challenge2024: Challenge2024Points | None = None  # labelled pairs
    sweep_truth: SweepTruth | None = None  # labelled pairs: every row's labels (the writer's input, an export's)

    @property
    def pc0_ego0_m(self) -> NDArray[np.floating]:
        """(N0, 3) sweep t0's points as stored, ego frame t0 (av2's range tests and rigid flow start here)."""
        return self.sweep0.points_m

    @functools.cached_property
    def pc0_ego1_m(self) -> NDArray[np.float32]:
        """(N0, 3) sweep t0's points moved by ``ego1_SE3_ego0`` (:func:`moved_points`)."""
        return moved_points(self.ego1_SE3_ego0, self.sweep0.points_m)

    @functools.cached_property
    def pc1_ego1_m(self) -> NDArray[np.float32]:
        """(N1, 3) sweep t1's points, float32 (exactly the stored values)."""
        return self.sweep1.points_m.astype(np.float32)

    @property
    def pc0_index(self) -> NDArray[np.int32]:
        return self.sweep0.row_index

    @property
    def pc1_index(self) -> NDArray[np.int32]:
        return self.sweep1.row_index

    @property
    def is_labelled(self) -> bool:
        return self.labels is not None

    def require_labels(self) -> PairLabels:
        """The flow labels, or an error naming the pair (a stage reading labels checks the split first)."""
        return self._require(self.labels, "labels", "flow labels")

    def require_av2_truth(self) -> Av2Truth:
        return self._require(self.av2_truth, "av2_truth", "av2 ground truth")

    def require_challenge2024(self) -> Challenge2024Points:
        return self._require(self.challenge2024, "challenge2024", "2024 challenge points")

    def _require(self, part: Any, name: str, what: str) -> Any:
        if part is None:
            raise PipelineError(f"pair {self.log_id}/{self.group_name} has no {what}: an unlabelled split, or read "
                                f"without the {name!r} part")
        return part

    @property
    def group_name(self) -> str:
        return str(self.sweep0.timestamp_ns)

    @property
    def pc0_rows(self) -> SweepRows:
        """Where pc0's points sit in sweep file t0 (av2's arithmetic runs over whole sweeps)."""
        return self.sweep0.rows

    def rigid_flow_m(self, points_ego0_m: NDArray[np.floating]) -> NDArray[np.float64]:
        """Ego-motion flow ``ego1_SE3_ego0·p − p`` of points in ego frame t0."""
        return SE3.from_matrix(self.ego1_SE3_ego0).transform_points(points_ego0_m) - points_ego0_m

    def index_row(self, position: int) -> dict[str, Any]:
        """The pair's row of the index; ``position``: t0's place in its chain of consecutive sweeps (0 for the first)."""
        return {
            "log_id": self.log_id,
            "group": self.group_name,
            "timestamp_ns_0": self.sweep0.timestamp_ns,
            "timestamp_ns_1": self.sweep1.timestamp_ns,
            "num_points_0": int(len(self.sweep0.points_m)),
            "num_points_1": int(len(self.sweep1.points_m)),
            "num_points_raw_0": self.sweep0.num_points_raw,
            "num_points_raw_1": self.sweep1.num_points_raw,
            "position": position,
            "labelled": self.is_labelled,
        }


@dataclass(frozen=True)
class WindowFrame:
    """One frame of a window: a sweep, moved into the ego frame of the window's last frame (t1)."""

    sweep: SweepRecord
    points_ego1_m: NDArray[np.float32]  # (N, 3) the sweep's points in the ego frame of t1
    ego1_SE3_ego: NDArray[np.float64]  # (4, 4) inverse(city_SE3_ego(t1)) ∘ city_SE3_ego(this sweep), float64
    time_offset_s: float  # this sweep's time minus t1's, seconds (0 for t1, about -0.1 for t0)
    is_repeat: bool  # history before the log's start: its first sweep again (the authors' evaluation rule)


@dataclass(frozen=True)
class FrameWindow:
    """N frames ending at a pair: sweeps k-(N-2) .. k, k+1 oldest first, every one in the ego frame of t1 = k+1;
    ``pair`` is frames k, k+1 as :func:`read_pair` reads them (the flow target is its labels, over pc0)."""

    pair: FramePair
    frames: tuple[WindowFrame, ...]

    @property
    def num_frames(self) -> int:
        return len(self.frames)

    @property
    def history(self) -> tuple[WindowFrame, ...]:
        """The frames before pc0, oldest first (empty for a window of 2)."""
        return self.frames[:-2]


# The store's datasets: per sweep, then towards the successor (the pair whose t0 it is).
_NEXT, _PREVIOUS = "next_timestamp_ns", "previous_timestamp_ns"
_CHALLENGE = "challenge2024"
#: The file attribute holding ``ego_SE3_up_lidar`` (4, 4) float64, where the log's calibration gives it.
EGO_SE3_UP_LIDAR_ATTR = "ego_SE3_up_lidar"


def write_log_pairs(path: Path, file_attrs: dict[str, Any], pairs: Iterable[FramePair],
                    compression: Compression = DEFAULT_COMPRESSION, compression_level: int = 1) -> list[dict[str, Any]]:
    """Write a log's consecutive pairs (consumed one at a time) to a new file, each sweep once, with no creation times;
    return the index rows. A pair whose sweep 0 is not the previous one's sweep 1 starts a new chain, which no window
    reaches across. A labelled pair brings its ``sweep_truth`` (its other parts are views of it)."""
    rows: list[dict[str, Any]] = []
    with PAIRS_FILE.create(path, file_attrs, compression, compression_level) as writer:

        def end_chain(last: FramePair) -> None:  # the chain's last sweep: no successor, no labels
            writer.add(str(last.sweep1.timestamp_ns), _sweep_arrays(last.sweep1), {_PREVIOUS: last.sweep0.timestamp_ns},
                       small={"city_SE3_ego": last.sweep1.city_SE3_ego.astype(np.float64)}, is_pair=False)

        previous: FramePair | None = None
        position = 0  # of t0 in its chain
        for pair in pairs:
            if previous is not None and previous.sweep1.timestamp_ns != pair.sweep0.timestamp_ns:
                if pair.sweep0.timestamp_ns <= previous.sweep1.timestamp_ns:
                    raise ValueError(f"pair {pair.group_name} comes after pair {previous.group_name}: pairs are written in time order")
                end_chain(previous)
                previous, position = None, 0
            arrays, subgroups = _sweep_arrays(pair.sweep0), {}
            if pair.sweep_truth is not None:  # a labelled pair has every labelled part: the evaluation reads them all
                subgroups[_CHALLENGE] = {"ground_mask": pair.sweep_truth.is_ground_2024}
                arrays.update(pair.sweep_truth.arrays())
            links = {_NEXT: pair.sweep1.timestamp_ns} | ({_PREVIOUS: previous.sweep0.timestamp_ns} if previous else {})
            writer.add(pair.group_name, arrays, links, subgroups,
                       small={"city_SE3_ego": pair.sweep0.city_SE3_ego.astype(np.float64),
                              "ego_motion": pair.ego1_SE3_ego0.astype(np.float64),
                              "ego_motion_av2": pair.ego1_SE3_ego0_av2.astype(np.float32)})
            rows.append(pair.index_row(position))
            previous, position = pair, position + 1
        if previous is not None:
            end_chain(previous)
    return rows


def _sweep_arrays(sweep: SweepRecord) -> dict[str, NDArray[Any]]:
    optional = {"lidar_id": sweep.lidar_id, "lidar_dt": sweep.lidar_dt_s}
    return {"lidar": sweep.lidar_m, "ground_mask": sweep.ground_mask} | {k: v for k, v in optional.items() if v is not None}


def read_pair(path: Path, group_name: str, handle: h5py.File | None = None, *, parts: Collection[PairPart] = ALL_PARTS) -> FramePair:
    """Read one pair, the sweep at t0 = ``group_name`` and its successor: their points and poses, and the
    ``parts`` asked for that it has (an unlabelled pair has none); pass an open ``handle`` to read many pairs from
    one file. Training reads ``{"labels"}``; a self-supervised run none (it cannot use what it is not given);
    evaluation :data:`ALL_PARTS`; an export ``sweep_truth`` too."""
    if handle is None:
        with open_pairs_file(path) as own:
            return read_pair(path, group_name, own, parts=parts)
    return _read_pair(path, handle, group_name, parts)[0]


def _read_pair(path: Path, handle: h5py.File, group_name: str, parts: Collection[PairPart]) -> tuple[FramePair, int | None]:
    """The pair and the timestamp of the sweep before t0 (None at a chain's start)."""
    unknown = set(parts) - KNOWN_PARTS
    if unknown:
        raise ValueError(f"unknown pair part(s) {sorted(unknown)}: the parts are {sorted(KNOWN_PARTS)}")
    with PAIRS_FILE.group(path, handle, group_name) as group:
        if _NEXT not in group.attrs:
            raise InputError(path, f"sweep {group_name} is its log's last: it starts no pair")
        sweep0, previous = _sweep_of(group, "sweep_truth" in parts), group.attrs.get(_PREVIOUS)
        labels = challenge = truth = av2 = None
        if "flow" in group:
            wanted = set(parts)
            if wanted & {"av2_truth", "challenge2024", "sweep_truth"}:
                flow, valid, category, instance, moved_rows, moved_flow, dynamic = (group[name][()] for name in SweepTruth.DATASETS)
                truth = SweepTruth(flow, valid, category, instance, group[_CHALLENGE]["ground_mask"][()], moved_rows, moved_flow, dynamic)
                labels = truth.labels(sweep0) if "labels" in wanted else None
                challenge = truth.challenge2024(sweep0) if "challenge2024" in wanted else None
                av2 = truth.av2_truth(sweep0, group["ego_motion_av2"][()]) if "av2_truth" in wanted else None
            elif "labels" in wanted:  # the 2024, av2 and export arrays stay unread
                rows = sweep0.row_index
                labels = PairLabels(*(group[name][()][rows] for name in SweepTruth.DATASETS[:4]))
        motions = (group["ego_motion"][()], group["ego_motion_av2"][()])
        next_name = str(int(group.attrs[_NEXT]))
    with PAIRS_FILE.group(path, handle, next_name) as group:
        sweep1 = _sweep_of(group, "sweep_truth" in parts)
    pair = FramePair(
        log_id=str(handle.attrs["log_id"]), sweep0=sweep0, sweep1=sweep1, ego1_SE3_ego0=motions[0], ego1_SE3_ego0_av2=motions[1],
        labels=labels, av2_truth=av2, challenge2024=challenge,
        sweep_truth=truth if "sweep_truth" in parts else None,
    )
    return pair, None if previous is None else int(previous)


def _sweep_of(group: h5py.Group, details: bool = False) -> SweepRecord:
    """The sweep; its per-point lidar id and time offset only with ``details`` (an export's: no model reads them)."""
    lidar_id, lidar_dt = ((group[name][()] if details and name in group else None) for name in ("lidar_id", "lidar_dt"))
    return SweepRecord(int(group.name.rsplit("/", 1)[-1]), group["lidar"][()], group["ground_mask"][()], group["city_SE3_ego"][()],
                       lidar_id, lidar_dt)


def read_sweep(path: Path, timestamp_ns: int, handle: h5py.File, details: bool = False) -> tuple[SweepRecord, int | None]:
    """One sweep of an open file (``details``: with its lidar ids and time offsets), and the timestamp of the sweep
    before it (None at a chain's start)."""
    with PAIRS_FILE.group(path, handle, str(timestamp_ns)) as group:
        previous = group.attrs.get(_PREVIOUS)
        return _sweep_of(group, details), None if previous is None else int(previous)


def read_window(path: Path, group_name: str, num_frames: int, handle: h5py.File | None = None, *,
                parts: Collection[PairPart] = ALL_PARTS) -> FrameWindow:
    """The window of ``num_frames`` (≥ 2) ending at the pair at t0 = ``group_name``: sweeps k-(N-2) .. k, k+1,
    oldest first, each moved into the ego frame of t1 by the float64 composition of the poses
    (``inverse(city_SE3_ego(t1)) ∘ city_SE3_ego(frame)``). History before the log's first sweep repeats that
    sweep (the authors' evaluation rule; training draws only windows inside the log: :func:`window_pairs`).
    Each sweep's group is opened once."""
    if num_frames < 2:
        raise ValueError(f"a window has at least 2 frames, not {num_frames}")
    if handle is None:
        with open_pairs_file(path) as own:
            return read_window(path, group_name, num_frames, own, parts=parts)
    pair, previous = _read_pair(path, handle, group_name, parts)
    history: list[tuple[SweepRecord, bool]] = []
    current = pair.sweep0
    for _ in range(num_frames - 2):  # newest first, walking back through the links
        if previous is not None:
            current, previous = read_sweep(path, previous, handle)
            history.append((current, False))
        else:
            history.append((current, True))
    ego1_SE3_city = SE3.from_matrix(pair.sweep1.city_SE3_ego).inverse()
    frames = []
    for sweep, is_repeat in reversed(history):
        ego1_SE3_ego = ego1_SE3_city.compose(SE3.from_matrix(sweep.city_SE3_ego)).as_matrix()
        frames.append(WindowFrame(sweep, moved_points(ego1_SE3_ego, sweep.points_m), ego1_SE3_ego,
                                  (sweep.timestamp_ns - pair.sweep1.timestamp_ns) / 1e9, is_repeat))
    for sweep, points in ((pair.sweep0, pair.pc0_ego1_m), (pair.sweep1, pair.pc1_ego1_m)):  # moved once, shared with the pair
        ego1_SE3_ego = ego1_SE3_city.compose(SE3.from_matrix(sweep.city_SE3_ego)).as_matrix()
        frames.append(WindowFrame(sweep, points, ego1_SE3_ego, (sweep.timestamp_ns - pair.sweep1.timestamp_ns) / 1e9, False))
    return FrameWindow(pair, tuple(frames))


def moved_points(ego1_SE3_ego0: NDArray[np.float64], points_ego0_m: NDArray[np.floating]) -> NDArray[np.float32]:
    """Points of t0 in the ego frame of t1 (float64 maths, float32 result): how pc0 is made from pc0_ego0. Element by
    element (``x·r₀ + y·r₁ + z·r₂ + t``), not a BLAS product whose rounding depends on the processor; in torch, which
    keeps to one thread in a DataLoader worker (numpy would start its own)."""
    import torch  # the loader's library; pairs.py is otherwise torch-free

    matrix = torch.from_numpy(np.asarray(ego1_SE3_ego0, dtype=np.float64))
    points = torch.from_numpy(np.asarray(points_ego0_m)).to(torch.float64)
    rotation, translation = matrix[:3, :3], matrix[:3, 3]
    moved = points[:, 0:1] * rotation[:, 0]  # in place from here: the same sums in the same order, fewer arrays
    moved += points[:, 1:2] * rotation[:, 1]
    moved += points[:, 2:3] * rotation[:, 2]
    moved += translation
    return moved.to(torch.float32).numpy()


def open_pairs_file(path: Path) -> h5py.File:
    """Open a pairs file read-only, checking its schema version."""
    return PAIRS_FILE.open(path)


def iter_pairs(path: Path, *, parts: Collection[PairPart] = ALL_PARTS) -> Iterator[FramePair]:
    """Every pair of a file, in time order, with ``parts`` (:func:`read_pair`)."""
    with open_pairs_file(path) as handle:
        names = list(handle.keys())
        if foreign := [name for name in names if not name.isdigit()]:
            raise InputError(path, f"holds {brief(foreign[0])}, not a sweep's group (named by its timestamp_ns)")
        for name in sorted(names, key=int):
            if _NEXT in handle[name].attrs:
                yield read_pair(path, name, handle, parts=parts)


# -- the pair index -------------------------------------------------------------------------------------


def write_index(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write ``index.parquet`` from index rows (:meth:`FramePair.index_row` plus ``file``), atomically."""
    from deflow_pipeline.store import atomic_path  # the store knows nothing of pairs; pairs use its writer

    with atomic_path(path) as tmp:
        pd.DataFrame(rows).to_parquet(tmp, index=False)


def read_index(artifact_path: Path) -> pd.DataFrame:
    """The pair index of a preprocess artifact: one row per pair, in log then time order."""
    path = Path(artifact_path) / INDEX_FILE
    if not path.is_file():
        raise InputError(path, "missing: the artifact has no done logs")
    try:
        index = pd.read_parquet(path)
    except (OSError, ValueError) as error:  # pyarrow's ArrowInvalid is a ValueError
        raise InputError(path, f"not a readable pair index ({type(error).__name__}: {str(error)[:200]}); run the "
                               "preprocess stage again to rebuild it") from None
    missing = sorted({"log_id", "group", "timestamp_ns_0", "position", "file", "labelled"} - set(index.columns))
    if missing:
        raise InputError(path, f"not a pair index: no column(s) {', '.join(missing)}")
    return index


def window_pairs(index: pd.DataFrame, num_frames: int) -> pd.DataFrame:
    """The pairs of an index whose window of ``num_frames`` lies wholly inside its log (the authors' training
    rule): those with at least N-2 sweeps before t0. Evaluation reads every pair (history repeats at a log's start)."""
    return index[index["position"] >= num_frames - 2].reset_index(drop=True)


def pairs_by_log(index: pd.DataFrame) -> dict[str, list[int]]:
    """t0 timestamps of each log's pairs, in time order, from a pair index."""
    pairs: dict[str, list[int]] = {}
    for log_id, t0 in zip(index["log_id"], index["timestamp_ns_0"]):
        pairs.setdefault(str(log_id), []).append(int(t0))
    return {log_id: sorted(timestamps) for log_id, timestamps in pairs.items()}
