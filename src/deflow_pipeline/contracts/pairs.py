"""The HDF5 frame-pair contract between preprocess and every later stage (see docs/hdf5-schema.md).

One file per log, ``<log_id>.h5``; one group per consecutive sweep pair, named by t0's timestamp_ns.
``index.parquet`` beside the files lists every pair (its file, group, timestamps and point counts), so a
reader need not open each file to know what an artifact holds.
Bump :data:`PAIRS_SCHEMA_VERSION` whenever a dataset's name, dtype, frame or meaning changes: the version is
part of every preprocess artifact id, so old and new files are never mixed.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, get_args

import h5py
import numpy as np
import pandas as pd
from numpy.typing import NDArray

from deflow_pipeline.contracts.logfile import LogFileFormat
from deflow_pipeline.errors import InputError, PipelineError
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
class FramePair:
    """One frame pair: its points and poses, and the parts it was read with (None: not stored, an unlabelled
    split, or not asked for). Points are in the ego frame of t1 unless named ``_ego0``; metres; flows are metres
    per pair (about 0.1 s)."""

    log_id: str
    timestamp_ns_0: int
    timestamp_ns_1: int
    pc0_ego0_m: NDArray[np.float16]  # (N0, 3) non-ground points of t0: the sweep file's own values, ego frame t0
    pc0_ego1_m: NDArray[np.float32]  # (N0, 3) the same, moved by ego1_SE3_ego0
    pc1_ego1_m: NDArray[np.float32]  # (N1, 3) non-ground points of t1
    pc0_index: NDArray[np.int32]  # (N0,) row of each pc0 point in sweep file t0
    pc1_index: NDArray[np.int32]  # (N1,) row of each pc1 point in sweep file t1
    ego1_SE3_ego0: NDArray[np.float64]  # (4, 4) exact composition of the poses
    ego1_SE3_ego0_av2: NDArray[np.float32]  # (4, 4) av2's float32 composition (its rigid flow, submissions)
    num_points_raw_0: int
    num_points_raw_1: int
    num_points_nonfinite_0: int = 0
    num_points_nonfinite_1: int = 0
    labels: PairLabels | None = None
    av2_truth: Av2Truth | None = None  # labelled pairs
    challenge2024: Challenge2024Points | None = None  # labelled pairs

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
        return str(self.timestamp_ns_0)

    @property
    def pc0_rows(self) -> SweepRows:
        """Where pc0's points sit in sweep file t0 (av2's arithmetic runs over whole sweeps)."""
        return SweepRows(self.pc0_index, self.num_points_raw_0)

    def rigid_flow_m(self, points_ego0_m: NDArray[np.floating]) -> NDArray[np.float64]:
        """Ego-motion flow ``ego1_SE3_ego0·p − p`` of points in ego frame t0."""
        return SE3.from_matrix(self.ego1_SE3_ego0).transform_points(points_ego0_m) - points_ego0_m

    def index_row(self) -> dict[str, Any]:
        return {
            "log_id": self.log_id,
            "group": self.group_name,
            "timestamp_ns_0": self.timestamp_ns_0,
            "timestamp_ns_1": self.timestamp_ns_1,
            "num_points_0": int(len(self.pc0_ego1_m)),
            "num_points_1": int(len(self.pc1_ego1_m)),
            "num_points_raw_0": self.num_points_raw_0,
            "num_points_raw_1": self.num_points_raw_1,
            "labelled": self.is_labelled,
        }


_GROUP_ATTRS = (
    "timestamp_ns_0", "timestamp_ns_1", "num_points_raw_0", "num_points_raw_1",
    "num_points_nonfinite_0", "num_points_nonfinite_1",
)  # fmt: skip


def write_log_pairs(
    path: Path,
    file_attrs: dict[str, Any],
    pairs: Iterable[FramePair],
    compression: Compression = DEFAULT_COMPRESSION,
    compression_level: int = 1,
) -> list[dict[str, Any]]:
    """Write pairs (consumed one at a time) to a new HDF5 file; return their index rows.

    No creation times are stored, so the same pairs give the same file content.
    """
    rows = []
    with PAIRS_FILE.create(path, file_attrs, compression, compression_level) as writer:
        for pair in pairs:
            # pc0 in the ego frame of t1 is pc0_ego0 moved by ego_motion: not stored (its float32 digits would cost
            # 0.95 MiB a pair compressed); pc1 is float32 of the file's float16 values, whose zero bytes compress away.
            arrays: dict[str, NDArray[Any]] = {"pc0_ego0": pair.pc0_ego0_m, "pc1": pair.pc1_ego1_m,
                                               "pc0_index": pair.pc0_index, "pc1_index": pair.pc1_index}
            subgroups = {}
            if pair.labels is not None:  # a labelled pair has every labelled part: the evaluation reads them all
                labels, truth = pair.labels, pair.require_av2_truth()
                arrays.update({"flow": labels.flow_residual_m, "flow_is_valid": labels.is_valid, "flow_category": labels.category,
                               "flow_av2": truth.flow_m, "flow_is_dynamic_av2": truth.is_dynamic})
                subgroups["challenge2024"] = pair.require_challenge2024().arrays()
            writer.add(pair.group_name, arrays, {name: getattr(pair, name) for name in _GROUP_ATTRS}, subgroups,
                       small={"ego_motion": pair.ego1_SE3_ego0.astype(np.float64),
                              "ego_motion_av2": pair.ego1_SE3_ego0_av2.astype(np.float32)})
            rows.append(pair.index_row())
    return rows


def read_pair(path: Path, group_name: str, handle: h5py.File | None = None, *, parts: Collection[PairPart] = ALL_PARTS) -> FramePair:
    """Read one pair: its points and poses, and the ``parts`` asked for that it has (an unlabelled pair has none);
    pass an open ``handle`` to read many pairs from one file. Training reads ``{"labels"}``; a self-supervised
    run none (it cannot use what it is not given); evaluation all."""
    if handle is None:
        with open_pairs_file(path) as own:
            return read_pair(path, group_name, own, parts=parts)
    unknown = set(parts) - ALL_PARTS
    if unknown:
        raise ValueError(f"unknown pair part(s) {sorted(unknown)}: the parts are {sorted(ALL_PARTS)}")
    with PAIRS_FILE.group(path, handle, group_name) as group:
        labelled = "flow" in group
        pc0_ego0, ego_motion = group["pc0_ego0"][()], group["ego_motion"][()]
        return FramePair(
            log_id=str(handle.attrs["log_id"]),
            **{name: int(group.attrs[name]) for name in _GROUP_ATTRS},
            pc0_ego0_m=pc0_ego0,
            pc0_ego1_m=moved_points(ego_motion, pc0_ego0),
            pc1_ego1_m=group["pc1"][()],
            pc0_index=group["pc0_index"][()],
            pc1_index=group["pc1_index"][()],
            ego1_SE3_ego0=ego_motion,
            ego1_SE3_ego0_av2=group["ego_motion_av2"][()],
            labels=(PairLabels(group["flow"][()], group["flow_is_valid"][()], group["flow_category"][()])
                    if labelled and "labels" in parts else None),
            av2_truth=(Av2Truth(group["flow_av2"][()], group["flow_is_dynamic_av2"][()])
                       if labelled and "av2_truth" in parts else None),
            challenge2024=_read_challenge(group["challenge2024"]) if labelled and "challenge2024" in parts else None,
        )


def _read_challenge(group: h5py.Group) -> Challenge2024Points:
    return Challenge2024Points(*(group[name][()] for name in Challenge2024Points.DATASETS))


def moved_points(ego1_SE3_ego0: NDArray[np.float64], points_ego0_m: NDArray[np.floating]) -> NDArray[np.float32]:
    """Points of t0 in the ego frame of t1 (float64 maths, float32 result): how a pair's pc0 is made from pc0_ego0.

    torch's matmul rather than numpy's: in a DataLoader worker torch keeps to one thread, while numpy's BLAS
    starts threads of its own in every worker and, on a machine with few cores, halved the loader's rate.
    """
    import torch  # the loader's library; pairs.py is otherwise torch-free

    matrix = torch.from_numpy(np.asarray(ego1_SE3_ego0, dtype=np.float64))
    points = torch.from_numpy(np.asarray(points_ego0_m)).to(torch.float64)
    return (points @ matrix[:3, :3].T + matrix[:3, 3]).to(torch.float32).numpy()


def open_pairs_file(path: Path) -> h5py.File:
    """Open a pairs file read-only, checking its schema version."""
    return PAIRS_FILE.open(path)


def iter_pairs(path: Path, *, parts: Collection[PairPart] = ALL_PARTS) -> Iterator[FramePair]:
    """Every pair of a file, in time order, with ``parts`` (:func:`read_pair`)."""
    with open_pairs_file(path) as handle:
        for name in sorted(handle.keys(), key=int):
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
    missing = sorted({"log_id", "group", "timestamp_ns_0", "file", "labelled"} - set(index.columns))
    if missing:
        raise InputError(path, f"not a pair index: no column(s) {', '.join(missing)}")
    return index


def pairs_by_log(index: pd.DataFrame) -> dict[str, list[int]]:
    """t0 timestamps of each log's pairs, in time order, from a pair index."""
    pairs: dict[str, list[int]] = {}
    for log_id, t0 in zip(index["log_id"], index["timestamp_ns_0"]):
        pairs.setdefault(str(log_id), []).append(int(t0))
    return {log_id: sorted(timestamps) for log_id, timestamps in pairs.items()}
