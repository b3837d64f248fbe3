"""The HDF5 contract of the infer stage's predictions (docs/hdf5-schema.md, "Predictions"): a file per log, a group
per pair named by t0's timestamp_ns. Bump :data:`PREDICTIONS_SCHEMA_VERSION` with any change of a dataset's name,
dtype, frame or meaning: it is part of every infer artifact id.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.contracts.logfile import LogFileFormat
from deflow_pipeline.settings.formats import PREDICTIONS_SCHEMA_VERSION

PREDICTIONS_FILE = LogFileFormat("predictions", "prediction", PREDICTIONS_SCHEMA_VERSION)


@dataclass(frozen=True)
class PairPrediction:
    """The predicted flow of one pair (metres per pair, about 0.1 s)."""

    timestamp_ns_0: int
    timestamp_ns_1: int
    flow_residual_m: NDArray[np.float32]  # (N0, 3) for the pair's kept pc0 points: pc0 + flow = position at t1
    in_range: NDArray[np.bool_]  # (N0,) inside the model's grid (outside: residual 0)
    num_points_raw_0: int
    #: (num_points_raw_0, 3) AV2's full flow of every row of sweep file t0: rigid + residual; ground points and
    #: points out of range get the rigid flow, rows with NaN/inf coordinates NaN. None when not exported.
    full_flow_m: NDArray[np.float32] | None = None

    @property
    def group_name(self) -> str:
        return str(self.timestamp_ns_0)


def write_log_predictions(path: Path, file_attrs: dict[str, Any], predictions: Iterable[PairPrediction]) -> int:
    """Write a log's predictions (consumed one at a time) to a new file; return how many pairs."""
    count = 0
    with PREDICTIONS_FILE.create(path, file_attrs) as writer:
        for prediction in predictions:
            arrays = {"flow": prediction.flow_residual_m.astype(np.float32), "in_range": prediction.in_range.astype(bool)}
            if prediction.full_flow_m is not None:
                arrays["full_flow"] = prediction.full_flow_m.astype(np.float32)
            writer.add(prediction.group_name, arrays, {name: getattr(prediction, name)
                                                       for name in ("timestamp_ns_0", "timestamp_ns_1", "num_points_raw_0")})
            count += 1
    return count


def open_predictions_file(path: Path) -> h5py.File:
    return PREDICTIONS_FILE.open(path)


def read_prediction(path: Path, group_name: str, handle: h5py.File, full_flow: bool = False) -> PairPrediction:
    """One pair's prediction from an open file; a missing pair is an error that names the file and pair."""
    with PREDICTIONS_FILE.group(path, handle, group_name) as group:
        return PairPrediction(
            timestamp_ns_0=int(group.attrs["timestamp_ns_0"]),
            timestamp_ns_1=int(group.attrs["timestamp_ns_1"]),
            flow_residual_m=group["flow"][()],
            in_range=group["in_range"][()],
            num_points_raw_0=int(group.attrs["num_points_raw_0"]),
            full_flow_m=group["full_flow"][()] if (full_flow and "full_flow" in group) else None,
        )
