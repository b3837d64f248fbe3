"""The preprocessed store between preprocess and every later stage: one HDF5 file per log, a group per sweep
(docs/hdf5-schema.md), read as frame pairs and as windows of N frames.

Each sweep is stored once: its non-ground points as the sweep file holds them, their raw rows and its pose;
a sweep with a successor also holds its labels towards that successor and the ego motion to it. A pair is a
sweep and its successor (:func:`read_pair`); a window of N frames at sweep k is sweeps k-(N-2) .. k, k+1, every
one moved into the ego frame of k+1 (:func:`read_window`). ``index.parquet`` beside the files lists every pair
(its file, group, timestamps, point counts and position in its log), so a reader need not open each file to know
what an artifact holds, nor which windows a given N allows (:func:`window_pairs`).
Bump :data:`PAIRS_SCHEMA_VERSION` whenever a dataset's name, dtype, frame or meaning changes: the version is
part of every preprocess artifact id, so old and new files are never mixed.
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


@dataclass(frozen=True)
class Challenge2024Points:
    """What the 2024 challenge's loader (``bucketed-scene-flow-eval``) keeps of sweep t0 beyond this pair's pc0.

    Its ground rule differs from av2's (0.4 m, nearest raster cell; :mod:`deflow_pipeline.metrics.bucketed`):
    it removes some pc0 points, and keeps a few points that av2's rule (and so pc0) removes. Those ``extra``
    points are stored with their labels; a model never sees them, and they are scored with residual 0.
    """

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
    :mod:`deflow_pipeline.labelling.av2_rigid`): what the official metrics are computed against."""

    flow_m: NDArray[np.float16]  # (N0, 3) full flow, ego frame t0, metres per pair
    is_dynamic: NDArray[np.bool_]  # (N0,)


#: The parts of a pair beyond its points and poses, which a reader asks for by name (:func:`read_pair`):
#: training reads ``labels``, self-supervised training and inference none, evaluation all three.
PairPart = Literal["labels", "av2_truth", "challenge2024"]
ALL_PARTS: frozenset[PairPart] = frozenset(get_args(PairPart))
LABELS_ONLY: frozenset[PairPart] = frozenset({"labels"})
NO_PARTS: frozenset[PairPart] = frozenset()


@dataclass(frozen=True)
class SweepRecord:
    """One sweep as the store holds it: its non-ground points in its own frame, where they sit in the sweep
    file, and its pose. Metres."""

    timestamp_ns: int
    #: (N, 3) non-ground points as the source holds them: float16 from an AV2 sweep file (its own values), float32
    #: from an import whose values float16 cannot hold; the sweep's own frame (``points_frame`` of the artifact).
    points_m: NDArray[np.float16] | NDArray[np.float32]
    row_index: NDArray[np.int32]  # (N,) row of each point in the sweep file
    city_SE3_ego: NDArray[np.float64]  # (4, 4) the sweep's pose, float64
    num_points_raw: int  # rows of the sweep file
    num_points_nonfinite: int = 0  # rows dropped for NaN/inf coordinates

    @property
    def rows(self) -> SweepRows:
        """Where the points sit in the sweep file (av2's arithmetic runs over whole sweeps)."""
        return SweepRows(self.row_index, self.num_points_raw)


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
        if self.labels is None:
            raise PipelineError(f"pair {self.log_id}/{self.group_name} has no flow labels: an unlabelled split, or read "
                                "without the 'labels' part")
        return self.labels

    def require_av2_truth(self) -> Av2Truth:
        if self.av2_truth is None:
            raise PipelineError(f"pair {self.log_id}/{self.group_name} has no av2 ground truth: an unlabelled split, or "
                                "read without the 'av2_truth' part")
        return self.av2_truth

    def require_challenge2024(self) -> Challenge2024Points:
        if self.challenge2024 is None:
            raise PipelineError(f"pair {self.log_id}/{self.group_name} has no 2024 challenge points: an unlabelled split, "
                                "or read without the 'challenge2024' part")
        return self.challenge2024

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
_SWEEP_ATTRS = ("timestamp_ns", "num_points_raw", "num_points_nonfinite")
_NEXT, _PREVIOUS = "next_timestamp_ns", "previous_timestamp_ns"


def write_log_pairs(
    path: Path,
    file_attrs: dict[str, Any],
    pairs: Iterable[FramePair],
    compression: Compression = DEFAULT_COMPRESSION,
    compression_level: int = 1,
) -> list[dict[str, Any]]:
    """Write a log's consecutive pairs (consumed one at a time) to a new file, each sweep once; return the pairs'
    index rows. Pairs chain (each one's sweep 0 is the previous one's sweep 1); a pair that does not starts a new
    chain (an import whose file skips a sweep), and the windows of a chain never reach into the one before it.

    No creation times are stored, so the same pairs give the same file content.
    """
    rows: list[dict[str, Any]] = []
    with PAIRS_FILE.create(path, file_attrs, compression, compression_level) as writer:

        def end_chain(last: FramePair) -> None:  # the chain's last sweep: no successor, no labels
            writer.add(str(last.sweep1.timestamp_ns), _sweep_arrays(last.sweep1),
                       {**_sweep_attrs(last.sweep1), _PREVIOUS: last.sweep0.timestamp_ns},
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
            if pair.labels is not None:  # a labelled pair has every labelled part: the evaluation reads them all
                labels, truth = pair.labels, pair.require_av2_truth()
                instance = labels.instance_id if labels.instance_id is not None else np.zeros(len(labels.is_valid), np.int16)
                arrays.update({"flow": labels.flow_residual_m, "flow_is_valid": labels.is_valid, "flow_category": labels.category,
                               "flow_instance_id": instance, "flow_av2": truth.flow_m, "flow_is_dynamic_av2": truth.is_dynamic})
                subgroups["challenge2024"] = pair.require_challenge2024().arrays()
            links = {_NEXT: pair.sweep1.timestamp_ns} | ({_PREVIOUS: previous.sweep0.timestamp_ns} if previous else {})
            writer.add(pair.group_name, arrays, {**_sweep_attrs(pair.sweep0), **links}, subgroups,
                       small={"city_SE3_ego": pair.sweep0.city_SE3_ego.astype(np.float64),
                              "ego_motion": pair.ego1_SE3_ego0.astype(np.float64),
                              "ego_motion_av2": pair.ego1_SE3_ego0_av2.astype(np.float32)})
            rows.append(pair.index_row(position))
            previous, position = pair, position + 1
        if previous is not None:
            end_chain(previous)
    return rows


def _sweep_arrays(sweep: SweepRecord) -> dict[str, NDArray[Any]]:
    return {"points": sweep.points_m, "row_index": sweep.row_index}


def _sweep_attrs(sweep: SweepRecord) -> dict[str, int]:
    return {name: getattr(sweep, name) for name in _SWEEP_ATTRS}


def read_pair(path: Path, group_name: str, handle: h5py.File | None = None, *, parts: Collection[PairPart] = ALL_PARTS) -> FramePair:
    """Read one pair, the sweep at t0 = ``group_name`` and its successor: their points and poses, and the
    ``parts`` asked for that it has (an unlabelled pair has none); pass an open ``handle`` to read many pairs from
    one file. Training reads ``{"labels"}``; a self-supervised run none (it cannot use what it is not given);
    evaluation all."""
    if handle is None:
        with open_pairs_file(path) as own:
            return read_pair(path, group_name, own, parts=parts)
    unknown = set(parts) - ALL_PARTS
    if unknown:
        raise ValueError(f"unknown pair part(s) {sorted(unknown)}: the parts are {sorted(ALL_PARTS)}")
    with PAIRS_FILE.group(path, handle, group_name) as group:
        if _NEXT not in group.attrs:
            raise InputError(path, f"sweep {group_name} is its log's last: it starts no pair")
        labelled = "flow" in group
        sweep1 = _read_sweep(path, handle, str(int(group.attrs[_NEXT])))
        return FramePair(
            log_id=str(handle.attrs["log_id"]),
            sweep0=_sweep_of(group),
            sweep1=sweep1,
            ego1_SE3_ego0=group["ego_motion"][()],
            ego1_SE3_ego0_av2=group["ego_motion_av2"][()],
            labels=(PairLabels(group["flow"][()], group["flow_is_valid"][()], group["flow_category"][()], group["flow_instance_id"][()])
                    if labelled and "labels" in parts else None),
            av2_truth=(Av2Truth(group["flow_av2"][()], group["flow_is_dynamic_av2"][()])
                       if labelled and "av2_truth" in parts else None),
            challenge2024=_read_challenge(group["challenge2024"]) if labelled and "challenge2024" in parts else None,
        )


def _read_sweep(path: Path, handle: h5py.File, group_name: str) -> SweepRecord:
    with PAIRS_FILE.group(path, handle, group_name) as group:
        return _sweep_of(group)


def _sweep_of(group: h5py.Group) -> SweepRecord:
    return SweepRecord(**{name: int(group.attrs[name]) for name in _SWEEP_ATTRS}, points_m=group["points"][()],
                       row_index=group["row_index"][()], city_SE3_ego=group["city_SE3_ego"][()])


def read_window(path: Path, group_name: str, num_frames: int, handle: h5py.File | None = None, *,
                parts: Collection[PairPart] = ALL_PARTS) -> FrameWindow:
    """The window of ``num_frames`` (≥ 2) ending at the pair at t0 = ``group_name``: sweeps k-(N-2) .. k, k+1,
    oldest first, each moved into the ego frame of t1 by the float64 composition of the poses
    (``inverse(city_SE3_ego(t1)) ∘ city_SE3_ego(frame)``). History before the log's first sweep repeats that
    sweep (the authors' evaluation rule; training draws only windows inside the log: :func:`window_pairs`)."""
    if num_frames < 2:
        raise ValueError(f"a window has at least 2 frames, not {num_frames}")
    if handle is None:
        with open_pairs_file(path) as own:
            return read_window(path, group_name, num_frames, own, parts=parts)
    pair = read_pair(path, group_name, handle, parts=parts)
    history: list[tuple[SweepRecord, bool]] = []
    current, repeat = pair.sweep0, False
    for _ in range(num_frames - 2):  # newest first, walking back through the links
        with PAIRS_FILE.group(path, handle, str(current.timestamp_ns)) as group:
            previous = group.attrs.get(_PREVIOUS)
        if previous is not None and not repeat:
            current = _read_sweep(path, handle, str(int(previous)))
        else:
            repeat = True
        history.append((current, repeat))
    ego1_SE3_city = SE3.from_matrix(pair.sweep1.city_SE3_ego).inverse()
    frames = []
    for sweep, is_repeat in [*reversed(history), (pair.sweep0, False), (pair.sweep1, False)]:
        ego1_SE3_ego = ego1_SE3_city.compose(SE3.from_matrix(sweep.city_SE3_ego)).as_matrix()
        frames.append(WindowFrame(sweep, moved_points(ego1_SE3_ego, sweep.points_m), ego1_SE3_ego,
                                  (sweep.timestamp_ns - pair.sweep1.timestamp_ns) / 1e9, is_repeat))
    return FrameWindow(pair, tuple(frames))


def _read_challenge(group: h5py.Group) -> Challenge2024Points:
    return Challenge2024Points(*(group[name][()] for name in Challenge2024Points.DATASETS))


def moved_points(ego1_SE3_ego0: NDArray[np.float64], points_ego0_m: NDArray[np.floating]) -> NDArray[np.float32]:
    """Points of t0 in the ego frame of t1 (float64 maths, float32 result): how a pair's pc0 is made from pc0_ego0.

    Element by element (``x·r₀ + y·r₁ + z·r₂ + t``, in that order), not a matrix product: a BLAS kernel's rounding
    depends on the processor, and this is the same on every IEEE CPU. torch rather than numpy: in a DataLoader
    worker torch keeps to one thread, while numpy starts threads of its own in every worker.
    """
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
