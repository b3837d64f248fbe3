"""The infer stage: predicted flow for every pair of a preprocess artifact, and the AV2 submission archive.

Items are logs, as in preprocess: ``data/<log_id>.h5`` holds each pair's residual flow for its kept points
and (``full_flow``) AV2's full flow for every row of sweep file t0, read from the raw log; pairs of the
official subset also get a submission file ``submission/<log_id>/<t0>.feather`` written by av2's own writer,
and the evaluation mask ``masks/<log_id>/<t0>.feather`` in av2's mask format. When every log is done,
``submission.zip`` is packed and checked by av2's ``make_submission_archive`` against the mask archive:
the official one (``mask_file``, for the test split) or ``masks.zip``, ours.

The predictor is a checkpoint or the ego-motion baseline (``inference.resolve_predictor``).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from av2.evaluation.scene_flow.make_submission_archive import make_submission_archive
from av2.evaluation.scene_flow.utils import write_output_file
from pydantic import Field
from tqdm import tqdm

from deflow_pipeline.av2log import LIDAR_SUBDIR, read_lidar_sweep
from deflow_pipeline.config import StageConfig, canonical_json
from deflow_pipeline.data import PairDataset, collate_pairs, pair_sample
from deflow_pipeline.datasets import Shard, get_dataset
from deflow_pipeline.errors import ConfigError, InputError, PipelineError
from deflow_pipeline.inference import DYNAMIC_THRESHOLD_M, Predictor, resolve_predictor
from deflow_pipeline.metrics.official import evaluation_points, official_subset
from deflow_pipeline.pairs import FramePair
from deflow_pipeline.predictions import PREDICTIONS_SCHEMA_VERSION, PairPrediction, write_log_predictions
from deflow_pipeline.runner import guarded
from deflow_pipeline.stages.preprocess import pairs_by_log, read_index
from deflow_pipeline.stages.train import resolve_data, select_device
from deflow_pipeline.store import Artifact, ArtifactSpec, Store, atomic_dir, atomic_path, file_sha256, write_json
from deflow_pipeline.version import code_version

STAGE = "infer"
SUBMISSION_ZIP = "submission.zip"
MASKS_ZIP = "masks.zip"
log = logging.getLogger(__name__)


class InferConfig(StageConfig):
    """What is predicted, from what. Every key is part of the artifact id (the references by what they resolve to)."""

    section = "infer"

    data: str = Field(description="a preprocess artifact id, or DATASET/SPLIT (default preprocess settings)")
    checkpoint: str = Field(description="ego-motion, a train artifact id (ID, ID:best, ID:last) or a checkpoint file")
    full_flow: bool = Field(True, description="also store AV2's full flow of every raw point of t0 (reads the raw sweeps)")
    submission: bool = Field(True, description="write the AV2 challenge submission files and submission.zip")
    mask_file: str | None = Field(None, description="the official av2 mask archive (test split); default: our masks")


@dataclass(frozen=True)
class InferOptions:
    """How to run, not what: none of these change the artifact id."""

    device: str = "auto"
    batch_size: int = 1  # pairs per forward pass
    shard: Shard = field(default_factory=Shard)
    force: bool = False
    progress: bool = False
    finalize_only: bool = False  # predict nothing: pack the submission if every log is done (a cluster finalizer)


@dataclass(frozen=True)
class InferResult:
    artifact_path: Path
    artifact_id: str
    status: str
    predictor: str
    processed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    pairs: int = 0
    submission: Path | None = None
    manifest: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Plan:
    """Everything one log's work needs, resolved once per run."""

    data_path: Path
    raw_split_dir: Path | None
    subset: set[tuple[str, int]]
    official_masks: Path | None
    config: InferConfig
    file_attrs: dict[str, Any]


def infer_spec(config: InferConfig, data_path: Path, predictor: Predictor, mask_sha256: str | None) -> ArtifactSpec:
    settings = {key: value for key, value in config.to_dict().items() if key not in ("data", "checkpoint", "mask_file")}
    return ArtifactSpec(
        stage=STAGE,
        config=settings,
        inputs={"data": data_path.name, "predictor": predictor.identity, "mask_file_sha256": mask_sha256},
        schema_version=PREDICTIONS_SCHEMA_VERSION,
    )


@dataclass(frozen=True)
class InferTarget:
    """An infer artifact, opened with its manifest listing every log; what a run or a cluster submission needs."""

    artifact: Artifact
    data_path: Path
    predictor: Predictor
    official_masks: Path | None
    index: pd.DataFrame
    logs: list[str]


def open_infer(config: InferConfig, store: Store, data_manifest: Path | str | None = None) -> InferTarget:
    """Resolve the data and the predictor, and open the artifact they identify."""
    data_path = resolve_data(config.data, store, data_manifest)
    predictor = resolve_predictor(config.checkpoint, store, data_manifest)
    official_masks = _official_masks(config)
    if official_masks is not None and not config.full_flow:
        raise ConfigError("infer: mask_file needs full_flow: true (the official masks cover ground points too)")
    _require_complete(data_path)
    index = read_index(data_path)
    logs = sorted(set(index["log_id"]))
    artifact = store.open(infer_spec(config, data_path, predictor, file_sha256(official_masks) if official_masks else None))
    write_json(artifact.path / "config.json", {"infer": config.to_dict(), "resolved": {
        "data_artifact": str(data_path), "predictor": predictor.name, "predictor_identity": predictor.identity,
        "train_artifact": str(predictor.train_artifact) if predictor.train_artifact else None}})
    with artifact.lock():
        artifact.update_manifest(logs)
    return InferTarget(artifact, data_path, predictor, official_masks, index, logs)


def infer(
    config: InferConfig,
    store: Store | None = None,
    data_manifest: Path | str | None = None,
    options: InferOptions = InferOptions(),
) -> InferResult:
    """Predict every pair of this shard's logs; pack the submission when all logs of the artifact are done."""
    store = store or Store()
    started = time.perf_counter()
    target = open_infer(config, store, data_manifest)
    artifact, data_path, predictor, official_masks, index, logs = (
        target.artifact, target.data_path, target.predictor, target.official_masks, target.index, target.logs)

    plan = _Plan(
        data_path=data_path,
        raw_split_dir=_raw_split_dir(data_path, store, data_manifest) if config.full_flow else None,
        subset=_subset(index, official_masks) if config.submission else set(),
        official_masks=official_masks,
        config=config,
        file_attrs={"schema_version": PREDICTIONS_SCHEMA_VERSION, "artifact_id": artifact.id,
                    "data_artifact_id": data_path.name, "predictor": predictor.name,
                    "predictor_identity": canonical_json(predictor.identity), "config": canonical_json(config.to_dict()),
                    "code_version": canonical_json(code_version())},
    )
    mine = [] if options.finalize_only else options.shard.select(logs)
    todo = [log_id for log_id in mine if options.force or not artifact.item_is_done(log_id)]
    device = select_device(options.device)
    predictor = predictor.to(device)
    dataset = PairDataset(data_path)
    by_log: dict[str, list[int]] = {}
    for position, (_, _, log_id) in enumerate(dataset.items):
        by_log.setdefault(log_id, []).append(position)
    outcomes = []
    with tqdm(total=sum(len(by_log[log_id]) for log_id in todo), desc=f"infer {predictor.name}", unit="pair",
              disable=not options.progress) as bar:
        for log_id in todo:
            outcomes.append(guarded(artifact, log_id, lambda log_id=log_id: _infer_log(
                log_id, by_log[log_id], dataset, predictor, device, options.batch_size, plan, artifact, bar)))

    with artifact.lock():
        manifest = artifact.update_manifest(logs)
        submission = artifact.path / SUBMISSION_ZIP if config.submission else None
        if manifest["status"] == "complete" and config.submission:
            if outcomes or not any(entry["path"] == SUBMISSION_ZIP for entry in manifest["files"]):
                manifest = artifact.update_manifest(logs, extra_files=_pack_submission(artifact, plan))
        else:
            submission = None
    failed = {log_id: error for log_id, error in outcomes if error is not None}
    return InferResult(
        artifact_path=artifact.path,
        artifact_id=artifact.id,
        status=manifest["status"],
        predictor=predictor.name,
        processed=[log_id for log_id, error in outcomes if error is None],
        skipped=[log_id for log_id in mine if log_id not in todo],
        failed=failed,
        seconds=time.perf_counter() - started,
        pairs=sum(len(by_log[log_id]) for log_id, error in outcomes if error is None),
        submission=submission,
        manifest=manifest,
    )


def _require_complete(data_path: Path) -> None:
    """Predictions of a partial split would make a wrong official subset (it counts pairs over the split)."""
    status = json.loads((data_path / "manifest.json").read_text()).get("status")
    if status != "complete":
        raise ConfigError(f"{data_path}: the preprocess artifact is {status}; finish it first (re-run its preprocess)")


def _official_masks(config: InferConfig) -> Path | None:
    if config.mask_file is None:
        return None
    path = Path(config.mask_file)
    if not path.is_file():
        raise InputError(path, "mask_file not found (the official av2 scene-flow mask archive, a .zip)")
    if not zipfile.is_zipfile(path):
        raise InputError(path, "mask_file is not a zip archive")
    return path


def _raw_split_dir(data_path: Path, store: Store, data_manifest: Path | str | None) -> Path:
    """The raw split folder the preprocess artifact was made from (for the full flow of ground points)."""
    manifest = json.loads((data_path / "manifest.json").read_text())
    dataset = manifest.get("inputs", {}).get("dataset", {})
    if not dataset.get("name"):
        raise InputError(data_path / "manifest.json", "does not name the dataset it was made from")
    return get_dataset(dataset["name"], data_manifest, store).split_dir(dataset["split"])


def _subset(index: pd.DataFrame, official_masks: Path | None) -> set[tuple[str, int]]:
    """The pairs that go into the submission: the official mask archive's, else av2's every-5th rule."""
    pairs = pairs_by_log(index)
    if official_masks is None:
        return official_subset(list(pairs.items()))
    ours = {(log_id, t0) for log_id, timestamps in pairs.items() for t0 in timestamps}
    with zipfile.ZipFile(official_masks) as masks:
        names = [name for name in masks.namelist() if name.endswith(".feather")]
    wanted = set()
    for name in names:
        log_id, _, stem = name.rpartition("/")
        if not stem[: -len(".feather")].isdigit():
            raise InputError(official_masks, f"member {name!r} is not <log_id>/<timestamp_ns>.feather")
        wanted.add((log_id, int(stem[: -len(".feather")])))
    missing = sorted(wanted - ours)
    if missing:
        raise InputError(official_masks, f"asks for {len(missing)} pair(s) the data does not have, first {missing[0]}")
    return wanted


def _infer_log(
    log_id: str, positions: list[int], dataset: PairDataset, predictor: Predictor, device: torch.device,
    batch_size: int, plan: _Plan, artifact: Artifact, bar: Any,
) -> tuple[list[Path], dict[str, Any]]:
    started = time.perf_counter()
    output = artifact.path / "data" / f"{log_id}.h5"
    submission_dir = artifact.path / "submission" / log_id
    masks_dir = artifact.path / "masks" / log_id
    artifact.remove_temporaries([output, submission_dir, masks_dir, artifact.item_record_path(log_id)])
    files: list[Path] = []
    with atomic_path(output) as tmp, atomic_dir(submission_dir) as tmp_submission, atomic_dir(masks_dir) as tmp_masks:
        tmp_submission.mkdir(parents=True)
        tmp_masks.mkdir(parents=True)
        predictions = _predict_log(positions, dataset, predictor, device, batch_size, plan, tmp_submission, tmp_masks, bar)
        count = write_log_predictions(tmp, {**plan.file_attrs, "log_id": log_id}, predictions)
        written = sorted(p.name for p in tmp_submission.iterdir())
    files.append(output)
    files += [submission_dir / name for name in written]
    files += sorted(masks_dir.iterdir()) if masks_dir.is_dir() else []
    return files, {"num_pairs": count, "submission_pairs": len(written), "seconds": round(time.perf_counter() - started, 3)}


def _predict_log(
    positions: list[int], dataset: PairDataset, predictor: Predictor, device: torch.device, batch_size: int,
    plan: _Plan, submission_dir: Path, masks_dir: Path, bar: Any,
) -> Iterator[PairPrediction]:
    for start in range(0, len(positions), batch_size):
        chunk = positions[start : start + batch_size]
        pairs = [dataset.pair(position) for position in chunk]
        batch = collate_pairs([pair_sample(pair) for pair in pairs]).to(device)
        residual, in_range = predictor.residual_flow(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size)
        residual_np, in_range_np = residual.cpu().numpy(), in_range.cpu().numpy()
        offsets = np.cumsum([0] + [len(pair.pc0_ego1_m) for pair in pairs])
        for b, pair in enumerate(pairs):
            pair_residual = residual_np[offsets[b] : offsets[b + 1]]
            full = _full_flow(pair, pair_residual, plan.raw_split_dir) if plan.raw_split_dir is not None else None
            if (pair.log_id, pair.timestamp_ns_0) in plan.subset:
                _write_submission_file(pair, pair_residual, full, plan, submission_dir, masks_dir)
            yield PairPrediction(
                timestamp_ns_0=pair.timestamp_ns_0,
                timestamp_ns_1=pair.timestamp_ns_1,
                flow_residual_m=pair_residual,
                in_range=in_range_np[offsets[b] : offsets[b + 1]],
                num_points_raw_0=pair.num_points_raw_0,
                full_flow_m=full,
            )
        bar.update(len(chunk))


def _full_flow(pair: FramePair, residual_m: np.ndarray, raw_split_dir: Path) -> np.ndarray:
    """AV2's full flow of every row of sweep file t0: rigid for all, plus the residual for the kept points."""
    path = raw_split_dir / pair.log_id / LIDAR_SUBDIR / f"{pair.timestamp_ns_0}.feather"
    sweep = read_lidar_sweep(path, pair.timestamp_ns_0)
    if sweep.num_points_raw != pair.num_points_raw_0:
        raise InputError(path, f"has {sweep.num_points_raw} rows, but the pair was made from {pair.num_points_raw_0}: "
                               "the raw data changed since preprocessing")
    full = np.full((sweep.num_points_raw, 3), np.nan, dtype=np.float64)
    xyz = sweep.xyz_ego_m.astype(np.float64)
    full[sweep.row_index] = pair.rigid_flow_m(xyz)
    full[pair.pc0_index] += residual_m
    return full.astype(np.float32)


def _write_submission_file(
    pair: FramePair, residual_m: np.ndarray, full: np.ndarray | None, plan: _Plan, submission_dir: Path, masks_dir: Path
) -> None:
    """One pair's prediction in the challenge format (float16 flow, bool is_dynamic; the masked rows only)."""
    if plan.official_masks is not None:
        assert full is not None  # mask_file requires full_flow (checked in infer)
        with zipfile.ZipFile(plan.official_masks) as masks:
            mask = pd.read_feather(masks.open(f"{pair.log_id}/{pair.timestamp_ns_0}.feather")).to_numpy().astype(bool).ravel()
        if len(mask) != pair.num_points_raw_0:
            raise InputError(plan.official_masks, f"mask of {pair.log_id}/{pair.timestamp_ns_0} has {len(mask)} rows, "
                                                  f"the sweep {pair.num_points_raw_0}")
        residual_raw = np.zeros((pair.num_points_raw_0, 3), dtype=np.float32)
        residual_raw[pair.pc0_index] = residual_m
        flow, residual_rows = full[mask], residual_raw[mask]
    else:
        points = evaluation_points(pair.pc0_ego1_m, pair.ego1_SE3_ego0)
        use = points.evaluated  # pc0_index is ascending, so these rows are in file order, as av2's mask
        flow, residual_rows = points.rigid_flow_m[use] + residual_m[use], residual_m[use]
        mask = np.zeros(pair.num_points_raw_0, dtype=bool)
        mask[pair.pc0_index[use]] = True
        pd.DataFrame({"mask": mask}).to_feather(masks_dir / f"{pair.timestamp_ns_0}.feather")
    # av2's writer puts the file at <output_dir>/<log_id>/<timestamp>.feather: aim it at our temporary folder.
    write_output_file(flow, np.linalg.norm(residual_rows, axis=1) >= DYNAMIC_THRESHOLD_M,
                      (submission_dir.name, pair.timestamp_ns_0), submission_dir.parent)


def _pack_submission(artifact: Artifact, plan: _Plan) -> list[Path]:
    """masks.zip (unless official masks are given), then submission.zip through av2's validator."""
    mask_zip = plan.official_masks
    extra: list[Path] = []
    if mask_zip is None:
        mask_zip = artifact.path / MASKS_ZIP
        with atomic_path(mask_zip) as tmp, zipfile.ZipFile(tmp, "w") as archive:
            for path in sorted((artifact.path / "masks").glob("*/*.feather")):
                archive.write(path, arcname=f"{path.parent.name}/{path.name}")
        extra.append(mask_zip)
    output = artifact.path / SUBMISSION_ZIP
    messages = io.StringIO()
    with atomic_path(output) as tmp:
        with contextlib.redirect_stdout(messages):  # av2 prints its progress and its verdict
            valid = make_submission_archive(str(artifact.path / "submission"), str(mask_zip), str(tmp))
        if not valid:
            problem = messages.getvalue().strip().splitlines()
            raise PipelineError(f"{output}: av2's submission check failed: {problem[-1] if problem else 'no reason given'}")
    extra.append(output)
    return extra


def describe(result: InferResult) -> str:
    lines = [
        f"infer artifact {result.artifact_id} ({result.predictor}): {result.status}",
        f"  path: {result.artifact_path}",
        f"  this run: {len(result.processed)} log(s) predicted ({result.pairs} pairs, "
        f"{result.pairs / result.seconds if result.seconds else 0:.1f} pairs/s), {len(result.skipped)} already done, "
        f"{len(result.failed)} failed",
    ]
    if result.submission is not None:
        lines.append(f"  submission: {result.submission} (checked by av2's make_submission_archive)")
    lines += [f"  FAILED {error}" for error in result.failed.values()]
    return "\n".join(lines)
