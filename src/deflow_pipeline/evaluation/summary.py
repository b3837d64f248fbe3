"""An eval artifact's ``metrics.json``: per run the official metrics (av2's result names), the bucketed metric and the
error by distance, as one typed record. An undefined value (a subset without points) is NaN here and ``null`` in
the file, which is strict JSON.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deflow_pipeline.errors import InputError
from deflow_pipeline.metrics.bucketed import BucketedSummary
from deflow_pipeline.store import file_sha256, write_json

METRICS_FILE = "metrics.json"


def number(value: Any) -> float:
    """A float from metrics.json, where an undefined value (no points of that kind) is null."""
    return math.nan if value is None else float(value)


#: How metrics.json names a submission's predictions: this prefix and the archive's SHA-256 (else an infer id).
SUBMISSION_PREFIX = "submission:"


@dataclass(frozen=True)
class PredictedRun:
    """A run an evaluation compares whose predictions are an infer artifact (a model of ours or the ego-motion
    baseline): its label, the reference it was named by, its predictions, its training."""

    name: str
    reference: str
    infer_path: Path
    train_artifact: Path | None = None
    #: The model's grid in x-y (x_min, x_max, y_min, y_max; metres, ego frame t1): outside it, residual 0.
    grid_xy_m: tuple[float, float, float, float] | None = None
    #: Its checkpoint is its training's best.pt (chosen by validation; whatever the run is called in tables).
    chosen_best: bool = False

    @property
    def source(self) -> str:
        """Where the predictions are, as the report names them."""
        return f"`infer/{self.infer_path.name}`"

    @property
    def predictions_id(self) -> str:
        return self.infer_path.name


@dataclass(frozen=True)
class SubmittedRun:
    """A run an evaluation compares whose predictions are a submission archive in av2's format (anyone's)."""

    name: str
    reference: str
    submission: Path
    train_artifact: None = None
    grid_xy_m: None = None

    @property
    def source(self) -> str:
        return f"submission `{self.submission.name}`"

    @property
    def predictions_id(self) -> str:
        return SUBMISSION_PREFIX + file_sha256(self.submission)


#: One run an evaluation compares: tell the two apart by type (``isinstance``), never by a field being None.
EvaluatedRun = PredictedRun | SubmittedRun


@dataclass(frozen=True)
class DistanceBin:
    """Mean EPE of the evaluated points in one distance bin (x-y plane, ego frame t0), all or labelled-dynamic."""

    from_m: float
    to_m: float
    dynamic: bool
    points: int
    epe_m: float

    def to_json(self) -> dict[str, Any]:
        return {"from_m": self.from_m, "to_m": self.to_m, "dynamic": self.dynamic, "points": self.points, "epe_m": self.epe_m}


@dataclass(frozen=True)
class RunSummary:
    """One evaluated run."""

    name: str
    reference: str
    infer_artifact: str  # the infer artifact id, or SUBMISSION_PREFIX + the archive's SHA-256 for a submission
    train_artifact: str | None
    official: dict[str, float]  # av2's results_to_dict, by av2's names
    bucketed: BucketedSummary
    error_by_distance: tuple[DistanceBin, ...]
    evaluated_points: int

    @property
    def is_submission(self) -> bool:
        return self.infer_artifact.startswith(SUBMISSION_PREFIX)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "reference": self.reference, "infer_artifact": self.infer_artifact,
                "train_artifact": self.train_artifact, "official": dict(self.official), "bucketed": self.bucketed.to_json(),
                "error_by_distance": [row.to_json() for row in self.error_by_distance],
                "evaluated_points": self.evaluated_points}

    @classmethod
    def from_json(cls, value: Any) -> RunSummary:
        return cls(str(value["name"]), str(value["reference"]), str(value["infer_artifact"]), value.get("train_artifact"),
                   {str(k): number(v) for k, v in value["official"].items()}, BucketedSummary.from_json(value["bucketed"]),
                   tuple(DistanceBin(float(r["from_m"]), float(r["to_m"]), bool(r["dynamic"]), int(r["points"]), number(r["epe_m"]))
                         for r in value["error_by_distance"]), int(value["evaluated_points"]))


@dataclass(frozen=True)
class EvalSummary:
    """What ``metrics.json`` holds: the data, the subset, every run (the ego-motion baseline first)."""

    schema_version: int
    eval_artifact: str
    data_artifact: str
    subset: str
    evaluated_pairs: int
    runs: tuple[RunSummary, ...]
    code_version: dict[str, Any]
    av2_version: str
    #: Inputs read although not complete (``--allow-incomplete``), each "stage id: status"; empty normally.
    incomplete_inputs: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {"schema_version": self.schema_version, "eval_artifact": self.eval_artifact, "data_artifact": self.data_artifact,
                "subset": self.subset, "evaluated_pairs": self.evaluated_pairs, "runs": [run.to_json() for run in self.runs],
                "code_version": dict(self.code_version), "av2_version": self.av2_version,
                "incomplete_inputs": list(self.incomplete_inputs)}

    def write(self, path: Path) -> None:
        write_json(path, self.to_json())

    @classmethod
    def read(cls, path: Path) -> EvalSummary:
        try:
            value = json.loads(Path(path).read_text())
            return cls(int(value["schema_version"]), str(value["eval_artifact"]), str(value["data_artifact"]),
                       str(value["subset"]), int(value["evaluated_pairs"]),
                       tuple(RunSummary.from_json(run) for run in value["runs"]), dict(value["code_version"]),
                       str(value["av2_version"]), tuple(str(entry) for entry in value.get("incomplete_inputs", ())))
        except FileNotFoundError:
            raise InputError(path, "missing") from None
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise InputError(path, f"not an eval summary ({type(error).__name__}: {error})") from None


__all__ = ["METRICS_FILE", "SUBMISSION_PREFIX", "DistanceBin", "EvalSummary", "EvaluatedRun", "PredictedRun", "RunSummary", "SubmittedRun"]
