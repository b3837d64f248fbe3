"""The preprocess stage: raw AV2 logs → ground-removed, ego-compensated HDF5 frame pairs with flow labels.

Each log is one item of the artifact: its pairs go to ``data/<log_id>.h5`` (written under a temporary name,
renamed when complete), then its record to ``items/<log_id>.json``. A log that fails records its error and
the others go on. ``index.parquet`` lists every pair of every done log, so readers need not open each file.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from pydantic import Field

from deflow_pipeline.av2log import AV2Log, LidarSweep, NonFinitePolicy
from deflow_pipeline.config import StageConfig, canonical_json
from deflow_pipeline.datasets import LOG_ID_PATTERN, Dataset, LogEntry, Shard, get_dataset
from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.geometry import SE3
from deflow_pipeline.labels import BOUNDING_BOX_EXPANSION_M, scene_flow_labels
from deflow_pipeline.pairs import PAIRS_SCHEMA_VERSION, Compression, FramePair, write_log_pairs
from deflow_pipeline.runner import guarded, run_all
from deflow_pipeline.store import Artifact, ArtifactSpec, Store, atomic_path
from deflow_pipeline.version import code_version, library_versions

STAGE = "preprocess"
INDEX_FILE = "index.parquet"
log = logging.getLogger(__name__)


class PreprocessConfig(StageConfig):
    """What the preprocess stage makes. Every key is part of the artifact id."""

    section = "preprocess"

    dataset: str = Field(min_length=1, description="a dataset declared in data_manifest.yaml")
    split: str = Field(min_length=1)
    #: av2's ground rule: ground if |z - h(x, y)| <= this, or below the surface (av2: 0.3 m).
    ground_height_threshold_m: float = Field(0.3, gt=0, le=5)
    #: Cuboid enlargement in length and width before the interior test (av2: 0.2 m).
    cuboid_expansion_m: float = Field(BOUNDING_BOX_EXPANSION_M, ge=0, le=5)
    #: Points with NaN/inf coordinates: dropped and counted per sweep, or fail the log.
    nonfinite_points: Literal["drop", "error"] = "drop"
    compression: Compression = "gzip"
    #: gzip level: 1 writes about 20% faster than 4 for files about 4% larger (bench/preprocess.py).
    compression_level: int = Field(1, ge=1, le=9)


@dataclass(frozen=True)
class PreprocessResult:
    """What a run did. ``status`` is the whole artifact's (all shards), the lists are this run's."""

    artifact_path: Path
    artifact_id: str
    status: str
    processed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    manifest: dict[str, Any] = field(default_factory=dict)


def preprocess(
    config: PreprocessConfig,
    store: Store | None = None,
    data_manifest: Path | str | None = None,
    shard: Shard = Shard(),
    jobs: int = 1,
    force: bool = False,
    progress: bool = False,
    finalize_only: bool = False,
) -> PreprocessResult:
    """Preprocess this shard's logs of ``config.split`` into the store; skip logs already done unless ``force``.

    ``finalize_only`` processes no log: it rebuilds the pair index and manifest from every shard's records
    (what a cluster's finalizer job runs after the array), which is what each run also does at its end.
    """
    store = store or Store()
    dataset = get_dataset(config.dataset, data_manifest, store)
    logs = dataset.list_logs(config.split)
    labelled = dataset.is_labelled(config.split)
    artifact = store.open(preprocess_spec(config, dataset))
    expected = [entry.log_id for entry in logs]
    with artifact.lock():
        artifact.update_manifest(expected)

    mine = [] if finalize_only else shard.select(logs)
    todo = [entry for entry in mine if force or not artifact.item_is_done(entry.log_id)]
    skipped = [entry.log_id for entry in mine if entry not in todo]
    log.info("preprocess %s: %d log(s) in shard %s, %d to do", artifact.path, len(mine), shard, len(todo))
    file_attrs = _file_attrs(config, artifact, labelled)

    outcomes = run_all(preprocess_log, [(entry, labelled, config, artifact, file_attrs) for entry in todo], jobs, progress, "preprocess")

    with artifact.lock():
        index_path = _write_index(artifact, expected)
        manifest = artifact.update_manifest(expected, extra_files=[index_path] if index_path else [])
    return PreprocessResult(
        artifact_path=artifact.path,
        artifact_id=artifact.id,
        status=manifest["status"],
        processed=[log_id for log_id, error in outcomes if error is None],
        skipped=skipped,
        failed={log_id: error for log_id, error in outcomes if error is not None},
        manifest=manifest,
    )


def preprocess_spec(config: PreprocessConfig, dataset: Dataset) -> ArtifactSpec:
    """The identity of the artifact that ``config`` makes from ``dataset``."""
    return ArtifactSpec(
        stage=STAGE,
        config=config.to_dict(),
        inputs={"dataset": dataset.identity(config.split)},
        schema_version=PAIRS_SCHEMA_VERSION,
    )


def find_preprocessed(
    dataset_name: str, split: str, store: Store, data_manifest: Path | str | None = None, **settings: Any
) -> Path:
    """The complete preprocess artifact of a dataset split (default settings unless given), or a clear error."""
    config = PreprocessConfig(dataset=dataset_name, split=split, **settings)
    spec = preprocess_spec(config, get_dataset(dataset_name, data_manifest, store))
    path = store.root / STAGE / spec.artifact_id
    manifest_path = path / "manifest.json"
    status = json.loads(manifest_path.read_text()).get("status") if manifest_path.is_file() else None
    if status != "complete":
        state = "does not exist" if status is None else f"is {status}"
        raise ConfigError(
            f"{path}: the preprocess artifact of {dataset_name}/{split} {state}: run "
            f"`deflow-pipeline preprocess --dataset {dataset_name} --split {split}` first"
        )
    return path


def _file_attrs(config: PreprocessConfig, artifact: Artifact, labelled: bool) -> dict[str, Any]:
    return {
        "schema_version": PAIRS_SCHEMA_VERSION,
        "dataset": config.dataset,
        "split": config.split,
        "labelled": labelled,
        "artifact_id": artifact.id,
        "config_hash": config.config_hash(),
        "config": canonical_json(config.to_dict()),
        "code_version": canonical_json(code_version()),
        "library_versions": canonical_json(library_versions()),
        "av2_version": library_versions()["av2"],
    }


def preprocess_log(
    entry: LogEntry, labelled: bool, config: PreprocessConfig, artifact: Artifact, file_attrs: dict[str, Any]
) -> tuple[str, str | None]:
    """Write one log's pairs file and item record; return ``(log_id, error or None)``. Never raises."""
    return guarded(artifact, entry.log_id, lambda: _preprocess_log(entry, labelled, config, artifact, file_attrs))


def _preprocess_log(
    entry: LogEntry, labelled: bool, config: PreprocessConfig, artifact: Artifact, file_attrs: dict[str, Any]
) -> tuple[list[Path], dict[str, Any]]:
    started = time.perf_counter()
    output_path = artifact.path / "data" / f"{entry.log_id}.h5"
    if not LOG_ID_PATTERN.fullmatch(entry.log_id):
        raise InputError(entry.log_dir, f"log id {entry.log_id!r} is not a safe file name")
    artifact.remove_temporaries([output_path, artifact.item_record_path(entry.log_id)])
    av2_log = AV2Log.open(entry.log_dir, labelled)
    attrs = {**file_attrs, "log_id": entry.log_id, "city": av2_log.city}
    counters = {"nonfinite_points_dropped": 0}
    with atomic_path(output_path) as tmp_path:
        rows = write_log_pairs(
            tmp_path,
            attrs,
            iter_log_pairs(av2_log, config, counters),
            compression=config.compression,
            compression_level=config.compression_level,
        )
    details = {
        "num_pairs": len(rows),
        "city": av2_log.city,
        "pairs": rows,
        "seconds": round(time.perf_counter() - started, 3),
        **counters,
    }
    return [output_path], details


@dataclass(frozen=True)
class _PreparedSweep:
    sweep: LidarSweep
    city_SE3_ego: SE3
    keep: np.ndarray  # (N,) bool, non-ground


def _prepare(av2_log: AV2Log, timestamp_ns: int, config: PreprocessConfig) -> _PreparedSweep:
    nonfinite: NonFinitePolicy = config.nonfinite_points
    sweep = av2_log.read_sweep(timestamp_ns, nonfinite=nonfinite)
    city_SE3_ego = av2_log.city_SE3_ego(timestamp_ns)
    is_ground = av2_log.is_ground(city_SE3_ego.transform_points(sweep.xyz_ego_m), config.ground_height_threshold_m)
    return _PreparedSweep(sweep=sweep, city_SE3_ego=city_SE3_ego, keep=~is_ground)


def iter_log_pairs(av2_log: AV2Log, config: PreprocessConfig, counters: dict[str, int] | None = None) -> Iterator[FramePair]:
    """The log's consecutive pairs, one at a time; each sweep is read and ground-tested once."""
    timestamps = [int(t) for t in av2_log.sweep_timestamps_ns]
    previous: _PreparedSweep | None = None
    for t0, t1 in zip(timestamps[:-1], timestamps[1:]):
        s0 = previous if previous is not None else _prepare(av2_log, t0, config)
        s1 = _prepare(av2_log, t1, config)
        if counters is not None:
            counters["nonfinite_points_dropped"] += s1.sweep.num_points_nonfinite + (
                s0.sweep.num_points_nonfinite if previous is None else 0
            )
        ego1_SE3_ego0 = s1.city_SE3_ego.inverse().compose(s0.city_SE3_ego)
        points0_ego0 = s0.sweep.xyz_ego_m[s0.keep].astype(np.float64)
        labels = None
        if av2_log.is_labelled:
            labels = scene_flow_labels(
                points0_ego0, av2_log.cuboids(t0), av2_log.cuboids(t1), ego1_SE3_ego0, config.cuboid_expansion_m
            )
        yield FramePair(
            log_id=av2_log.log_id,
            timestamp_ns_0=t0,
            timestamp_ns_1=t1,
            pc0_ego1_m=ego1_SE3_ego0.transform_points(points0_ego0).astype(np.float32),
            pc1_ego1_m=s1.sweep.xyz_ego_m[s1.keep],
            pc0_index=s0.sweep.row_index[s0.keep],
            pc1_index=s1.sweep.row_index[s1.keep],
            ego1_SE3_ego0=ego1_SE3_ego0.as_matrix(),
            num_points_raw_0=s0.sweep.num_points_raw,
            num_points_raw_1=s1.sweep.num_points_raw,
            num_points_nonfinite_0=s0.sweep.num_points_nonfinite,
            num_points_nonfinite_1=s1.sweep.num_points_nonfinite,
            flow_residual_m=labels.flow_residual_m if labels else None,
            flow_is_valid=labels.is_valid if labels else None,
            flow_category=labels.category_index if labels else None,
        )
        previous = s1


def _write_index(artifact: Artifact, expected: list[str]) -> Path | None:
    """Rebuild index.parquet from the done logs' records (one row per pair, with its file)."""
    rows = []
    for log_id in expected:
        record = artifact.read_item(log_id)
        if record is None or record.get("status") != "done" or not artifact.item_is_done(log_id):
            continue
        file_path = record["files"][0]["path"]
        rows.extend({**row, "file": file_path} for row in record["details"]["pairs"])
    path = artifact.path / INDEX_FILE
    if not rows:
        path.unlink(missing_ok=True)
        return None
    frame = pd.DataFrame(rows)
    with atomic_path(path) as tmp:
        frame.to_parquet(tmp, index=False)
    return path


def read_index(artifact_path: Path) -> pd.DataFrame:
    """The pair index of a preprocess artifact."""
    path = Path(artifact_path) / INDEX_FILE
    if not path.is_file():
        raise InputError(path, "missing: the artifact has no done logs")
    return pd.read_parquet(path)


def pairs_by_log(index: pd.DataFrame) -> dict[str, list[int]]:
    """t0 timestamps of each log's pairs, in time order, from a pair index."""
    pairs: dict[str, list[int]] = {}
    for log_id, t0 in zip(index["log_id"], index["timestamp_ns_0"]):
        pairs.setdefault(str(log_id), []).append(int(t0))
    return {log_id: sorted(timestamps) for log_id, timestamps in pairs.items()}


def describe(result: PreprocessResult) -> str:
    """A short human summary of a run, for the CLI."""
    items = result.manifest.get("items", {})
    done = sum(1 for entry in items.values() if entry["status"] == "done")
    pairs = sum(entry.get("details", {}).get("num_pairs", 0) for entry in items.values() if entry["status"] == "done")
    lines = [
        f"preprocess artifact {result.artifact_id}: {result.status} "
        f"({done}/{len(items)} logs done, {pairs} pairs)",
        f"  path: {result.artifact_path}",
        f"  this run: {len(result.processed)} processed, {len(result.skipped)} already done, {len(result.failed)} failed",
    ]
    lines += [f"  FAILED {error}" for error in result.failed.values()]
    return "\n".join(lines)


__all__ = ["PreprocessConfig", "PreprocessResult", "preprocess", "preprocess_log", "iter_log_pairs", "read_index"]
