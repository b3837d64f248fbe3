"""The eval stage: official AV2 metrics of every run beside the ego-motion baseline, and a readable report.

Items are logs. A run's predictions are an infer artifact (the registry's input: the command makes it first) or
a submission archive in av2's format; the 2023 ground truth is the data's own or a folder of av2's annotation files.
Each log writes ``stats/<log_id>.parquet`` (av2's per-frame rows, the bucketed sums, EPE by distance); a complete
artifact sums them into ``metrics.json`` and ``metrics.csv`` and draws ``report.md`` and ``figures/``, which a
changed presentation setting redraws without evaluating again.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from deflow_pipeline.contracts.pairs import FramePair, open_pairs_file, pairs_by_log, read_index, read_pair
from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.evaluation.report import PRESENTATION_FILE, presentation_matches, write_report
from deflow_pipeline.evaluation.run_predictions import log_predictions
from deflow_pipeline.evaluation.summary import (
    METRICS_FILE,
    DistanceBin,
    EvalSummary,
    EvaluatedRun,
    PredictedRun,
    RunSummary,
    SubmittedRun,
)
from deflow_pipeline.kernel import ItemResult, ItemWork, RunOptions, Stage, Target
from deflow_pipeline.labelling.osf_pairs import pose_convention_note
from deflow_pipeline.metrics.official import EvaluationPoints, GroundTruthRows, evaluated_pairs
from deflow_pipeline.metrics.scoring import DISTANCE_STATS_BIN_M, scoring_pair_of, split_metrics
from deflow_pipeline.references import Request, resolve_eval
from deflow_pipeline.settings.metric_names import MetricName
from deflow_pipeline.specs import EVAL_SCHEMA_VERSION, EvalConfig
from deflow_pipeline.store import ID_PREFIX, ArtifactStatus, InputArtifact, ItemStatus, Manifest, atomic_path, remove_temporaries
from deflow_pipeline.submission import AnnotationFiles, SubmissionArchive
from deflow_pipeline.version import code_version, library_versions
from deflow_pipeline.workspace import Workspace


@dataclass(frozen=True)
class EvalPlan:
    config: EvalConfig
    data: InputArtifact
    index: pd.DataFrame
    runs: list[EvaluatedRun]  # the ego-motion baseline first, then the runs, then the submissions
    evaluated: dict[str, set[int]]  # t0 of the evaluated pairs, by log
    workspace: Workspace
    annotations: AnnotationFiles | None  # av2's annotation files, when they are the ground truth

    @property
    def incomplete_inputs(self) -> list[str]:
        """Inputs read although not complete (allowed by --allow-incomplete): the report names them."""
        found = [] if self.data.manifest.status == ArtifactStatus.COMPLETE else [f"preprocess {self.data.id}: {self.data.manifest.status}"]
        for run in self.runs:
            manifest = self.workspace.store.manifest("train", run.train_artifact.name) if run.train_artifact else None
            if manifest is not None and manifest.status != ArtifactStatus.COMPLETE:
                found.append(f"train {manifest.id}: {manifest.status} (the checkpoint of {run.name} is not its final one)")
        return found


class EvalStage(Stage[EvalConfig, EvalPlan]):
    name = "eval"
    config_type = EvalConfig

    resolve = staticmethod(resolve_eval)

    def open(self, request: Request, workspace: Workspace) -> Target[EvalPlan]:
        config: EvalConfig = request.config
        data = request.inputs["data"]
        index = read_index(data.path)
        if not bool(index["labelled"].all()):
            raise InputError(data.path, "has no flow labels (an unlabelled split): nothing to evaluate against")
        runs = _runs(request, workspace)
        artifact = workspace.store.open(request.spec)
        annotations = AnnotationFiles(Path(config.annotations)) if config.annotations is not None else None
        evaluated = evaluated_pairs(pairs_by_log(index), config.subset) if annotations is None else _annotated_pairs(index, annotations, data)
        plan = EvalPlan(config, data, index, runs, evaluated, workspace, annotations)
        return Target(artifact, tuple(sorted(set(index["log_id"]))), plan)

    @contextlib.contextmanager
    def prepare(self, target: Target[EvalPlan], options: RunOptions, todo: Sequence[str]) -> Iterator[ItemWork]:
        """Check the predictions first: every run's for the logs this run evaluates (a shard's own; all of them
        to finalize), each submission's for every evaluated frame."""
        plan = target.context
        logs = list(target.items)
        needed = logs if (options.finalize_only or options.shard.count == 1) else options.shard.select(logs)
        frames = {(log_id, t0) for log_id, timestamps in plan.evaluated.items() for t0 in timestamps}
        for run in plan.runs:
            if isinstance(run, SubmittedRun):
                archive = SubmissionArchive(run.submission)
                archive.require(frames)
                archive.close()
            else:
                _require_predictions(run, needed, plan.workspace)
        files = dict(zip(plan.index["log_id"], plan.index["file"]))
        yield lambda log_id: _evaluate_log(log_id, plan.data.path / files[log_id], plan, target)

    def is_finalized(self, target: Target[EvalPlan], manifest: Manifest) -> bool:
        """The metrics are written and the report drawn with this config's presentation settings."""
        return manifest.has_stage_file(METRICS_FILE) and manifest.has_stage_file(PRESENTATION_FILE) and presentation_matches(
            target.artifact.path, target.context.config)

    def finalize(self, target: Target[EvalPlan], manifest: Manifest) -> Sequence[Path]:
        """Sum the logs' stats (reading them, computing nothing per point), then draw the report."""
        plan = target.context
        summary = summarize_artifact(target, list(target.items))
        metrics = target.artifact.path / METRICS_FILE
        summary.write(metrics)  # the stage's result; the report only draws from it
        return [metrics, *write_report(target.artifact.path, summary, plan.runs, plan.config, plan.data, plan.evaluated)]

    def summarize(self, target: Target[EvalPlan], manifest: Manifest) -> tuple[str, list[str], dict[str, Any]]:
        if manifest.status != ArtifactStatus.COMPLETE or not manifest.has_stage_file(METRICS_FILE):
            return "", [], {}
        summary = EvalSummary.read(target.artifact.path / METRICS_FILE)
        lines = [f"{summary.evaluated_pairs} pairs ({summary.subset} subset):"]
        for run in summary.runs:
            official = run.official
            lines.append(
                f"  {run.name:<34} EPE 3-way {official.get(MetricName.EPE_3WAY, math.nan):.4f}  "
                f"FD {official.get(MetricName.EPE_FOREGROUND_DYNAMIC, math.nan):.4f}  "
                f"Dynamic IoU {official.get(MetricName.DYNAMIC_IOU, math.nan):.3f}  "
                f"bucketed dyn. norm. EPE {run.bucketed.mean_dynamic_normalized_epe:.3f}"
            )
        if convention := pose_convention_note(state.details for state in target.context.data.manifest.items.values()):
            lines.append(f"NOTE: the data's {convention}")
        lines.append(f"report: {target.artifact.path / 'report.md'}")
        return "", lines, {"summary": summary, "runs": target.context.runs}


def _runs(request: Request, workspace: Workspace) -> list[EvaluatedRun]:
    """Each run's infer artifact (identified, not opened nor predicted) and what its reference resolved to; then each
    submission archive."""
    runs: list[EvaluatedRun] = []
    for reference, predictor, predictions in zip(request.config.all_runs, request.predictors, request.predictions):
        name = predictor.name
        if name in {run.name for run in runs}:  # two runs named alike (one pipeline file, other settings)
            name = f"{name} ({(predictor.train_artifact.name if predictor.train_artifact else predictions.spec.artifact_id)[:8]})"
        best = predictor.checkpoint is not None and predictor.checkpoint.name == "best.pt"
        head, colon, which = reference.partition(":")
        if predictor.train_artifact is not None and ID_PREFIX.fullmatch(head):  # the report records the id, not the typed start
            reference = predictor.train_artifact.name + colon + which
        runs.append(PredictedRun(name, reference, workspace.store.root / predictions.path, predictor.train_artifact,
                                 grid_xy_m=predictor.grid_xy_m, chosen_best=best))
    for submission in request.config.submissions:
        path = Path(submission).resolve()
        runs.append(SubmittedRun(path.name, submission, path))
    return runs


def _require_predictions(run: PredictedRun, logs: Sequence[str], workspace: Workspace) -> None:
    """``run``'s infer artifact has predicted ``logs`` (incomplete is allowed: a shard's logs may be all it has)."""
    manifest = workspace.store.manifest("infer", run.infer_path.name)
    command = f"deflow-pipeline infer --data <the data> --checkpoint {run.reference}"
    if manifest is None:
        raise InputError(run.infer_path, f"the predictions of {run.reference} do not exist: run `{command}` first "
                                         "(the eval command makes them)")
    missing = [log_id for log_id in logs if log_id not in manifest.items or manifest.items[log_id].status != ItemStatus.DONE]
    if missing:
        failed = [str(manifest.items[log_id].error) for log_id in missing if log_id in manifest.items and manifest.items[log_id].error]
        raise PipelineError(f"{run.infer_path}: predictions of {run.reference} are {manifest.status}: "
                            + ("; ".join(failed) if failed else f"{len(missing)} log(s) not predicted, first {missing[0]}"))


def _annotated_pairs(index: pd.DataFrame, annotations: AnnotationFiles, data: InputArtifact) -> dict[str, set[int]]:
    """The frames of av2's annotation files, each of which must be a pair of the data."""
    ours = {(str(log_id), int(t0)) for log_id, t0 in zip(index["log_id"], index["timestamp_ns_0"])}
    unknown = sorted(annotations.frames - ours)
    if unknown:
        raise InputError(annotations.path, f"holds {len(unknown)} frame(s) the data {data.id} has no pair for, first "
                                           f"{unknown[0][0]}/{unknown[0][1]}.feather: annotations of another split")
    by_log: dict[str, set[int]] = {}
    for log_id, t0 in annotations.frames:
        by_log.setdefault(log_id, set()).add(t0)
    return by_log


def _annotation_rows(annotations: AnnotationFiles, pair: FramePair, points: EvaluationPoints) -> GroundTruthRows:
    return annotations.read(pair.log_id, pair.sweep0.timestamp_ns, int(points.evaluated.sum()))


def _evaluate_log(log_id: str, pairs_path: Path, plan: EvalPlan, target: Target[EvalPlan]) -> ItemResult:
    artifact, timestamps = target.artifact, plan.evaluated.get(log_id, set())
    output = artifact.path / "stats" / f"{log_id}.parquet"
    remove_temporaries([output, artifact.item_record_path(log_id)])
    tables: list[pd.DataFrame] = []
    with contextlib.ExitStack() as stack:
        readers = [stack.enter_context(log_predictions(run, log_id)) for run in plan.runs] if timestamps else []
        handle = stack.enter_context(open_pairs_file(pairs_path)) if timestamps else None
        for t0 in sorted(timestamps):  # only the pairs scored: the official subset is a fifth of them
            pair = read_pair(pairs_path, str(t0), handle)
            read_truth = functools.partial(_annotation_rows, plan.annotations, pair) if plan.annotations else None
            scoring = scoring_pair_of(pair, read_truth)
            for run, reader in zip(plan.runs, readers):
                prediction = reader.read(pair, scoring.points)
                scores = scoring.score(prediction.residual_m, prediction.rows)
                for table, kind in ((pd.DataFrame(scores.official), "official"), (scores.buckets, "bucketed"),
                                    (scores.distance, "distance")):
                    tables.append(table.assign(kind=kind, run=run.name, timestamp_ns=pair.sweep0.timestamp_ns))
    frame = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame({"kind": [], "run": [], "timestamp_ns": []})
    frame.columns = [str(getattr(column, "value", column)) for column in frame.columns]  # av2 names columns by enums
    with atomic_path(output) as tmp:
        frame.to_parquet(tmp, index=False)
    return [output], {"evaluated_pairs": len(timestamps)}


def summarize_artifact(target: Target[EvalPlan], logs: list[str]) -> EvalSummary:
    """metrics.json's content: per run the official metrics, the bucketed metric and error by distance."""
    plan, artifact = target.context, target.artifact
    frames = [pd.read_parquet(artifact.path / "stats" / f"{log_id}.parquet") for log_id in logs]
    frame = pd.concat(frames, ignore_index=True)
    summaries = []
    for run in plan.runs:
        mine = frame[frame["run"] == run.name]
        official = mine[mine["kind"] == "official"].rename(columns={"timestamp_ns": "Example"})
        buckets = mine[mine["kind"] == "bucketed"]
        official_metrics, bucketed = split_metrics(official, buckets)
        distance = mine[mine["kind"] == "distance"].groupby(["bin", "dynamic"])[["count", "epe_sum"]].sum().reset_index()
        bin_m = DISTANCE_STATS_BIN_M
        summaries.append(RunSummary(
            name=run.name, reference=run.reference, infer_artifact=run.predictions_id,
            train_artifact=run.train_artifact.name if run.train_artifact else None, official=official_metrics, bucketed=bucketed,
            error_by_distance=tuple(
                DistanceBin(from_m=int(row["bin"]) * bin_m, to_m=(int(row["bin"]) + 1) * bin_m, dynamic=bool(row["dynamic"]),
                            points=int(row["count"]), epe_m=row["epe_sum"] / row["count"])
                for _, row in distance.iterrows()),
            evaluated_points=int(official["Count"].sum()) if len(official) else 0,
        ))
    num_pairs = int(frame[frame["kind"] == "official"][["timestamp_ns"]].drop_duplicates().shape[0])
    return EvalSummary(
        schema_version=EVAL_SCHEMA_VERSION, eval_artifact=artifact.id, data_artifact=plan.data.id,
        subset="annotations" if plan.annotations is not None else plan.config.subset, evaluated_pairs=num_pairs,
        runs=tuple(summaries), code_version=code_version(), av2_version=library_versions()["av2"],
        incomplete_inputs=tuple(plan.incomplete_inputs))


__all__ = ["EvalConfig", "EvalStage"]
