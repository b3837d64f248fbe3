"""The eval stage: official AV2 metrics of one or more runs on a labelled split, and a report.

Each run is a predictor reference (a checkpoint, a train artifact id); the ego-motion baseline is always
evaluated too, first, so every report shows the trivial score beside the models. Predictions come from
infer artifacts (made here when missing, with default infer settings, and reused otherwise).

Items are logs: ``stats/<log_id>.parquet`` holds, per run and evaluated pair, av2's per-subset rows
(``compute_metrics``), the bucketed sums of the 2024 metric and EPE sums by distance; all are sums or
point-count-weighted rows, so logs (and cluster shards) combine exactly. When every log is done the
summary is written: ``metrics.json``, ``metrics.csv``, ``report.md`` and ``figures/``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from pydantic import Field, field_validator

from deflow_pipeline.config import StageConfig
from deflow_pipeline.datasets import Shard
from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.inference import EGO_MOTION
from deflow_pipeline.metrics.bucketed import bucket_stats, summarize_buckets
from deflow_pipeline.metrics.official import evaluation_points, frame_rows, official_subset, summarize
from deflow_pipeline.pairs import iter_pairs
from deflow_pipeline.predictions import open_predictions_file, read_prediction
from deflow_pipeline.report import write_report
from deflow_pipeline.runner import guarded
from deflow_pipeline.stages.infer import InferConfig, InferOptions, infer, open_infer
from deflow_pipeline.stages.preprocess import pairs_by_log, read_index
from deflow_pipeline.stages.train import resolve_data
from deflow_pipeline.store import Artifact, ArtifactSpec, Store, atomic_path
from deflow_pipeline.version import code_version, library_versions

STAGE = "eval"
EVAL_SCHEMA_VERSION = 1
log = logging.getLogger(__name__)


class EvalConfig(StageConfig):
    """What is evaluated, on what. Every key is part of the artifact id."""

    section = "eval"

    data: str = Field(description="a labelled preprocess artifact id, or DATASET/SPLIT")
    runs: list[str] = Field(default_factory=list, description="predictor references; the ego-motion baseline is always added")
    subset: Literal["official", "all"] = Field("official", description="official: av2's every-5th-pair subset")
    distance_bin_m: float = Field(5.0, gt=0, le=50, description="bin width of the error-against-distance figure")
    bev_pairs: int = Field(2, ge=0, le=20, description="pairs drawn as bird's-eye-view flow images")
    rerun: bool = Field(False, description="also write a rerun-sdk recording (needs the rerun-sdk package)")

    @field_validator("runs")
    @classmethod
    def _unique(cls, runs: list[str]) -> list[str]:
        if len(set(runs)) != len(runs):
            raise ValueError("runs lists a predictor twice")
        return runs

    @property
    def all_runs(self) -> list[str]:
        return [EGO_MOTION] + [run for run in self.runs if run != EGO_MOTION]


@dataclass(frozen=True)
class EvalOptions:
    device: str = "auto"
    batch_size: int = 1
    shard: Shard = field(default_factory=Shard)
    force: bool = False
    progress: bool = False
    finalize_only: bool = False  # evaluate nothing: write the summary and report if every log is done


@dataclass(frozen=True)
class RunInfo:
    """One evaluated run: its label, where its predictions are, where it was trained (if known)."""

    name: str
    reference: str
    infer_path: Path
    train_artifact: Path | None


@dataclass(frozen=True)
class EvalResult:
    artifact_path: Path
    artifact_id: str
    status: str
    runs: list[RunInfo]
    processed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    seconds: float = 0.0  # this run, after predictions were ready
    seconds_summary: float = 0.0  # of which: the summary, report and figures
    pairs: int = 0


def eval_spec(config: EvalConfig, data_path: Path, runs: list[RunInfo]) -> ArtifactSpec:
    settings = {key: value for key, value in config.to_dict().items() if key not in ("data", "runs")}
    return ArtifactSpec(
        stage=STAGE,
        config=settings,
        inputs={"data": data_path.name, "predictions": [run.infer_path.name for run in runs],
                "av2": library_versions()["av2"]},  # the metric code is av2's: its version is part of the meaning
        schema_version=EVAL_SCHEMA_VERSION,
    )


def evaluate(
    config: EvalConfig,
    store: Store | None = None,
    data_manifest: Path | str | None = None,
    options: EvalOptions = EvalOptions(),
) -> EvalResult:
    """Evaluate every run on this shard's logs; write the summary and report when all logs are done."""
    store = store or Store()
    data_path, index, logs = _labelled_data(config, store, data_manifest)
    # A shard predicts (if needed) and evaluates its own logs; the whole split is needed only at the end.
    needed = logs if (options.finalize_only or options.shard.count == 1) else options.shard.select(logs)
    runs = []
    for reference in config.all_runs:
        result = infer(InferConfig(data=data_path.name, checkpoint=reference), store, data_manifest,
                       InferOptions(device=options.device, batch_size=options.batch_size, progress=options.progress,
                                    shard=options.shard, finalize_only=options.finalize_only))
        items = result.manifest.get("items", {})
        unpredicted = [log_id for log_id in needed if items.get(log_id, {}).get("status") != "done"]
        if unpredicted:
            problems = "; ".join(result.failed.values()) or f"{len(unpredicted)} log(s) not predicted, first {unpredicted[0]}"
            raise PipelineError(f"{result.artifact_path}: predictions of {reference} are {result.status}: {problems}")
        runs.append(_run_info(reference, result.artifact_path))

    started = time.perf_counter()
    artifact = store.open(eval_spec(config, data_path, runs))
    evaluated = _evaluated_pairs(index, config.subset)
    with artifact.lock():
        artifact.update_manifest(logs)
    mine = [] if options.finalize_only else options.shard.select(logs)
    todo = [log_id for log_id in mine if options.force or not artifact.item_is_done(log_id)]
    files = dict(zip(index["log_id"], index["file"]))
    outcomes = [
        guarded(artifact, log_id, lambda log_id=log_id: _evaluate_log(
            log_id, data_path / files[log_id], evaluated.get(log_id, set()), runs, config, artifact))
        for log_id in todo
    ]
    summary = None
    summary_started = time.perf_counter()
    with artifact.lock():
        manifest = artifact.update_manifest(logs)
        if manifest["status"] == "complete":
            summary_path = artifact.path / "metrics.json"
            if outcomes or not any(entry["path"] == "metrics.json" for entry in manifest["files"]):
                summary = summarize_artifact(artifact, logs, runs, config, data_path)
                extra = write_report(artifact.path, summary, runs, config, data_path, evaluated)
                manifest = artifact.update_manifest(logs, extra_files=extra)
            else:
                summary = json.loads(summary_path.read_text())
    return EvalResult(
        artifact_path=artifact.path, artifact_id=artifact.id, status=manifest["status"], runs=runs,
        processed=[log_id for log_id, error in outcomes if error is None],
        skipped=[log_id for log_id in mine if log_id not in todo],
        failed={log_id: error for log_id, error in outcomes if error is not None},
        summary=summary, seconds=time.perf_counter() - started, seconds_summary=time.perf_counter() - summary_started,
        pairs=sum(len(evaluated.get(log_id, ())) for log_id, error in outcomes if error is None),
    )


def _labelled_data(config: EvalConfig, store: Store, data_manifest: Path | str | None) -> tuple[Path, pd.DataFrame, list[str]]:
    data_path = resolve_data(config.data, store, data_manifest)
    index = read_index(data_path)
    if not bool(index["labelled"].all()):
        raise InputError(data_path, "has no flow labels (an unlabelled split): nothing to evaluate against")
    return data_path, index, sorted(set(index["log_id"]))


def _run_info(reference: str, infer_path: Path) -> RunInfo:
    info = json.loads((infer_path / "config.json").read_text())["resolved"]
    return RunInfo(info["predictor"], reference, infer_path, Path(info["train_artifact"]) if info.get("train_artifact") else None)


def open_eval(config: EvalConfig, store: Store, data_manifest: Path | str | None = None) -> tuple[Artifact, list[str]]:
    """The eval artifact ``config`` makes and its logs, without predicting or evaluating (for cluster submissions)."""
    data_path, _, logs = _labelled_data(config, store, data_manifest)
    runs = [_run_info(reference, open_infer(InferConfig(data=data_path.name, checkpoint=reference), store, data_manifest).artifact.path)
            for reference in config.all_runs]
    artifact = store.open(eval_spec(config, data_path, runs))
    with artifact.lock():
        artifact.update_manifest(logs)
    return artifact, logs


def _evaluated_pairs(index: pd.DataFrame, subset: str) -> dict[str, set[int]]:
    pairs = pairs_by_log(index)
    chosen = official_subset(list(pairs.items())) if subset == "official" else {(k, t) for k, v in pairs.items() for t in v}
    by_log: dict[str, set[int]] = {}
    for log_id, t0 in chosen:
        by_log.setdefault(log_id, set()).add(t0)
    return by_log


def _evaluate_log(
    log_id: str, pairs_path: Path, timestamps: set[int], runs: list[RunInfo], config: EvalConfig, artifact: Artifact
) -> tuple[list[Path], dict[str, Any]]:
    output = artifact.path / "stats" / f"{log_id}.parquet"
    artifact.remove_temporaries([output, artifact.item_record_path(log_id)])
    paths = {run.name: (run.infer_path / "data" / f"{log_id}.h5") for run in runs}
    tables: list[pd.DataFrame] = []
    opened = {name: open_predictions_file(path) for name, path in paths.items()}
    try:
        for pair in iter_pairs(pairs_path):
            if pair.timestamp_ns_0 not in timestamps:
                continue
            assert pair.flow_residual_m is not None and pair.flow_is_valid is not None and pair.flow_category is not None
            points = evaluation_points(pair.pc0_ego1_m, pair.ego1_SE3_ego0)
            use = points.evaluated & pair.flow_is_valid
            distance = np.linalg.norm(points.points_ego0_m[use, :2], axis=1)
            dynamic = np.linalg.norm(pair.flow_residual_m[use], axis=1) >= 0.05
            for name, handle in opened.items():
                prediction = read_prediction(paths[name], pair.group_name, handle)
                if len(prediction.flow_residual_m) != len(pair.pc0_ego1_m):
                    raise InputError(paths[name], f"prediction of pair {pair.group_name} has {len(prediction.flow_residual_m)} "
                                                    f"points, the pair {len(pair.pc0_ego1_m)}: made from other data")
                predicted = prediction.flow_residual_m
                rows = pd.DataFrame(frame_rows(pair.pc0_ego1_m, pair.ego1_SE3_ego0, predicted, pair.flow_residual_m,
                                               pair.flow_is_valid, pair.flow_category, points))
                buckets = bucket_stats(points.points_ego0_m[use], predicted[use], pair.flow_residual_m[use], pair.flow_category[use])
                error = np.linalg.norm(predicted[use] - pair.flow_residual_m[use], axis=1)
                bins = np.floor(distance / config.distance_bin_m).astype(int)
                by_distance = pd.DataFrame({"bin": bins, "epe": error, "dynamic": dynamic}).groupby(["bin", "dynamic"]).agg(
                    count=("epe", "size"), epe_sum=("epe", "sum")).reset_index()
                for table, kind in ((rows, "official"), (buckets, "bucketed"), (by_distance, "distance")):
                    tables.append(table.assign(kind=kind, run=name, timestamp_ns=pair.timestamp_ns_0))
    finally:
        for handle in opened.values():
            handle.close()
    found = {int(t) for table in tables for t in table["timestamp_ns"].unique()} if tables else set()
    missing = sorted(timestamps - found)
    if missing:
        raise InputError(pairs_path, f"has no pair at t0 = {missing[0]} that the evaluation subset lists")
    frame = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame({"kind": [], "run": [], "timestamp_ns": []})
    frame.columns = [str(getattr(column, "value", column)) for column in frame.columns]  # av2 names columns by enums
    with atomic_path(output) as tmp:
        frame.to_parquet(tmp, index=False)
    return [output], {"evaluated_pairs": len(timestamps)}


def summarize_artifact(
    artifact: Artifact, logs: list[str], runs: list[RunInfo], config: EvalConfig, data_path: Path
) -> dict[str, Any]:
    """metrics.json's content: per run the official metrics, the bucketed metric and error by distance."""
    frames = [pd.read_parquet(artifact.path / "stats" / f"{log_id}.parquet") for log_id in logs]
    frame = pd.concat(frames, ignore_index=True)
    summary_runs = []
    for run in runs:
        mine = frame[frame["run"] == run.name]
        official = mine[mine["kind"] == "official"].rename(columns={"timestamp_ns": "Example"})
        buckets = mine[mine["kind"] == "bucketed"]
        distance = mine[mine["kind"] == "distance"].groupby(["bin", "dynamic"])[["count", "epe_sum"]].sum().reset_index()
        summary_runs.append({
            "name": run.name,
            "reference": run.reference,
            "infer_artifact": run.infer_path.name,
            "train_artifact": run.train_artifact.name if run.train_artifact else None,
            "official": summarize(official) if len(official) else {},
            "bucketed": summarize_buckets(buckets),
            "error_by_distance": [
                {"from_m": int(row["bin"]) * config.distance_bin_m, "to_m": (int(row["bin"]) + 1) * config.distance_bin_m,
                 "dynamic": bool(row["dynamic"]), "points": int(row["count"]), "epe_m": row["epe_sum"] / row["count"]}
                for _, row in distance.iterrows()
            ],
            "evaluated_points": int(official["Count"].sum()) if len(official) else 0,
        })
    num_pairs = int(frame[frame["kind"] == "official"][["timestamp_ns"]].drop_duplicates().shape[0])
    return {
        "schema_version": EVAL_SCHEMA_VERSION,
        "eval_artifact": artifact.id,
        "data_artifact": data_path.name,
        "subset": config.subset,
        "evaluated_pairs": num_pairs,
        "runs": summary_runs,
        "code_version": code_version(),
        "av2_version": library_versions()["av2"],
    }


def describe(result: EvalResult) -> str:
    lines = [f"eval artifact {result.artifact_id}: {result.status}", f"  path: {result.artifact_path}"]
    if result.summary is not None:
        lines.append(f"  {result.summary['evaluated_pairs']} pairs ({result.summary['subset']} subset):")
        for entry in result.summary["runs"]:
            official = entry["official"]
            lines.append(
                f"    {entry['name']:<34} EPE 3-way {official.get('EPE 3-Way Average', math.nan):.4f}  "
                f"FD {official.get('EPE/Foreground/Dynamic', math.nan):.4f}  "
                f"Dynamic IoU {official.get('Dynamic IoU', math.nan):.3f}  "
                f"bucketed dyn. norm. EPE {entry['bucketed']['mean_dynamic_normalized_epe']:.3f}"
            )
        lines.append(f"  report: {result.artifact_path / 'report.md'}")
    lines += [f"  FAILED {error}" for error in result.failed.values()]
    return "\n".join(lines)
