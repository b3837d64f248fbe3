"""A run's prediction of one pair as the evaluation and the report read it: from an infer artifact (a residual per pc0
point; av2's submission rows made from it as infer writes them), or from a submission archive in av2's format (the
residual is its full flow minus av2's float32 rigid flow, 0 where it has no row).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from numpy.typing import NDArray

from deflow_pipeline.contracts.pairs import FramePair
from deflow_pipeline.contracts.predictions import open_predictions_file, read_prediction
from deflow_pipeline.errors import InputError
from deflow_pipeline.evaluation.summary import EvaluatedRun, SubmittedRun
from deflow_pipeline.metrics.official import EvaluationPoints, SubmittedRows, submission_rows, submitted_residual
from deflow_pipeline.submission import SubmissionArchive


@dataclass(frozen=True)
class ScoredPrediction:
    residual_m: NDArray[np.float32]  # (N0, 3) over the pair's pc0, metres per pair
    rows: SubmittedRows  # over av2's evaluated points, as a submission file holds them


class LogPredictions:
    """One run's predictions of one log's pairs, read pair by pair (:func:`log_predictions` opens it)."""

    def __init__(self, run: EvaluatedRun, log_id: str, handle: h5py.File | None, archive: SubmissionArchive | None) -> None:
        self.run, self.log_id, self._handle, self._archive = run, log_id, handle, archive

    @property
    def path(self) -> Path:
        if isinstance(self.run, SubmittedRun):
            return self.run.submission
        return self.run.infer_path / "data" / f"{self.log_id}.h5"

    def read(self, pair: FramePair, points: EvaluationPoints) -> ScoredPrediction:
        if self._archive is not None:
            rows = self._archive.read(pair.log_id, pair.sweep0.timestamp_ns, int(points.evaluated.sum()))
            return ScoredPrediction(submitted_residual(points, rows), rows)
        assert self._handle is not None
        residual = read_prediction(self.path, pair.group_name, self._handle).flow_residual_m
        if len(residual) != len(pair.pc0_ego1_m):
            raise InputError(self.path, f"prediction of pair {pair.group_name} has {len(residual)} points, the pair "
                                        f"{len(pair.pc0_ego1_m)}: made from other data")
        return ScoredPrediction(residual, submission_rows(points, residual))


@contextlib.contextmanager
def log_predictions(run: EvaluatedRun, log_id: str) -> Iterator[LogPredictions]:
    if isinstance(run, SubmittedRun):
        archive = SubmissionArchive(run.submission)
        try:
            yield LogPredictions(run, log_id, None, archive)
        finally:
            archive.close()
        return
    with open_predictions_file(run.infer_path / "data" / f"{log_id}.h5") as handle:
        yield LogPredictions(run, log_id, handle, None)


__all__ = ["LogPredictions", "ScoredPrediction", "log_predictions"]
