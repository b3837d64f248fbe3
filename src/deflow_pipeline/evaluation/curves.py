"""``deflow-pipeline curves``: training runs side by side from their metrics.jsonl (nothing is evaluated): each run's
name, steps and best validation, and one figure of loss, validation and (when it changes) learning rate against
the step, a fine-tune drawn on from its parent's step; ``--csv`` writes the logged rows as one table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from deflow_pipeline.contracts.metrics_log import read_metrics
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.evaluation.figures import TrainingCurve, best_val_entry, training_curves_figure
from deflow_pipeline.settings.metric_names import MetricName
from deflow_pipeline.store import Store

#: The columns of the table, after run, train_artifact, kind, step (the step drawn) and epoch.
COLUMNS = ("loss", "learning_rate", MetricName.EPE_3WAY, MetricName.EPE_FOREGROUND_DYNAMIC, MetricName.EPE_FOREGROUND_STATIC,
           MetricName.EPE_BACKGROUND_STATIC, MetricName.DYNAMIC_IOU, MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE)


@dataclass(frozen=True)
class RunCurve:
    """One training run's logged curve, found by its id."""

    artifact_id: str
    curve: TrainingCurve

    def summary(self) -> str:
        train = [e["step"] for e in self.curve.entries if e.get("kind") == "train"]
        best = best_val_entry(self.curve)
        start = self.curve.start_step
        steps = f"steps {start + min(train)}–{start + max(train)}" if train else "no step logged"
        shown = (f"best {self.curve.best_metric} {float(best[self.curve.best_metric]):.4f} at step {start + best['step']}"
                 if best is not None and best.get(self.curve.best_metric) is not None else "no validation")
        return f"{self.curve.name} ({self.artifact_id}): {steps}{f' (fine-tuned from step {start})' if start else ''}; {shown}"


def run_curves(train_ids: list[str], store: Store) -> list[RunCurve]:
    """Each run's curve, in the order given; a run without a log is an error naming it."""
    runs: list[RunCurve] = []
    for reference in train_ids:
        path = store.find("train", reference)
        entries = read_metrics(path)
        if not entries:
            raise ConfigError(f"{path}: train artifact {path.name} has logged nothing yet (metrics.jsonl is missing or empty)")
        try:
            config = json.loads((path / "config.json").read_text())["train"]
        except (OSError, ValueError, KeyError):
            config = {}
        name = str(config.get("name") or path.name[:8])
        names = [run.curve.name for run in runs]
        if name in names:  # two runs of one name: told apart by their ids
            name = f"{name} ({path.name[:8]})"
        runs.append(RunCurve(path.name, TrainingCurve(name, entries, str(config.get("best_metric", MetricName.EPE_3WAY)),
                                                      str(config.get("loss", "deflow")))))
    return runs


def curves_table(runs: list[RunCurve]) -> pd.DataFrame:
    """Every train and validation row of every run, its step counted from the start of its parent's training."""
    rows = []
    for run in runs:
        for entry in run.curve.entries:
            if entry.get("kind") in ("train", "val"):
                rows.append({"run": run.curve.name, "train_artifact": run.artifact_id, "kind": entry["kind"],
                             "step": run.curve.start_step + int(entry["step"]), "epoch": entry.get("epoch"),
                             **{str(column): entry.get(column) for column in COLUMNS}})
    return pd.DataFrame(rows)


def write_curves(runs: list[RunCurve], figure: Path, csv: Path | None = None) -> list[Path]:
    """The figure (and the table) of these runs; returns what was written."""
    try:
        figure.parent.mkdir(parents=True, exist_ok=True)
        written = [training_curves_figure(figure, [run.curve for run in runs])]
        if csv is not None:
            csv.parent.mkdir(parents=True, exist_ok=True)
            curves_table(runs).to_csv(csv, index=False)
            written.append(csv)
    except OSError as error:
        raise ConfigError(f"{error.filename or figure}: cannot write there ({error.strerror or error})") from None
    return written


__all__ = ["RunCurve", "curves_table", "run_curves", "write_curves"]
