"""The preprocess stage: raw AV2 logs → ground-removed, ego-compensated HDF5 frame pairs with flow labels.

Each log is one item of the artifact: its pairs go to ``data/<log_id>.h5`` (written under a temporary name,
renamed when complete), then its record to ``items/<log_id>.json``. A log that fails records its error and
the others go on. ``index.parquet`` lists every pair of every done log, so readers need not open each file.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deflow_pipeline.config import canonical_json
from deflow_pipeline.contracts.av2log import AV2Log, LidarSweep, NonFinitePolicy
from deflow_pipeline.contracts.pairs import (
    INDEX_FILE,
    Av2Truth,
    Challenge2024Points,
    FramePair,
    PairLabels,
    moved_points,
    write_index,
    write_log_pairs,
)
from deflow_pipeline.datasets import LOG_ID_PATTERN, LogEntry
from deflow_pipeline.errors import InputError
from deflow_pipeline.kernel import ItemResult, RunOptions, Stage, StageRun, Target, run_stage
from deflow_pipeline.labelling.av2_rigid import (
    city_points_float32,
    city_SE3_ego_float32,
    ego1_SE3_ego0_float32,
    rigid_flow_float32,
)
from deflow_pipeline.labelling.geometry import SE3, SweepRows
from deflow_pipeline.labelling.labels import FlowLabels, scene_flow_labels
from deflow_pipeline.metrics.bucketed import CHALLENGE_GROUND_THRESHOLD_M
from deflow_pipeline.references import preprocess_artifact_spec
from deflow_pipeline.specs import PreprocessConfig
from deflow_pipeline.store import FREE_SPACE_MARGIN_BYTES, Artifact, ArtifactSpec, Manifest, atomic_path, require_free_space
from deflow_pipeline.version import code_version, library_versions
from deflow_pipeline.workspace import Workspace


@dataclass(frozen=True)
class PreprocessPlan:
    config: PreprocessConfig
    logs: dict[str, LogEntry]  # by log id
    labelled: bool
    file_attrs: dict[str, Any]  # written into every pairs file


class PreprocessStage(Stage[PreprocessConfig, PreprocessPlan]):
    name = "preprocess"
    config_type = PreprocessConfig
    parallel = True
    finalize_incomplete = True  # the index of the done logs, whatever failed

    def spec(self, config: PreprocessConfig, workspace: Workspace) -> ArtifactSpec:
        return preprocess_artifact_spec(config, workspace)

    def open(self, config: PreprocessConfig, workspace: Workspace) -> Target[PreprocessPlan]:
        dataset = workspace.dataset(config.dataset)
        logs = dataset.list_logs(config.split)
        labelled = dataset.is_labelled(config.split)
        artifact = workspace.store.open(self.spec(config, workspace))
        plan = PreprocessPlan(config, {entry.log_id: entry for entry in logs}, labelled, _file_attrs(config, artifact, labelled))
        return Target(artifact, tuple(entry.log_id for entry in logs), plan)

    def run_item(self, target: Target[PreprocessPlan], item: str) -> ItemResult:
        plan, artifact = target.context, target.artifact
        entry = plan.logs[item]
        started = time.perf_counter()
        output_path = artifact.path / "data" / f"{entry.log_id}.h5"
        if not LOG_ID_PATTERN.fullmatch(entry.log_id):
            raise InputError(entry.log_dir, f"log id {entry.log_id!r} is not a safe file name")
        artifact.remove_temporaries([output_path, artifact.item_record_path(entry.log_id)])
        av2_log = AV2Log.open(entry.log_dir, plan.labelled)
        # HDF5 cannot fail cleanly on a full disk (it may crash the process): make sure the file fits first.
        # Measured on the AV2 excerpt: 1.26 MiB of pairs per 0.97 MiB sweep file; ask for twice the raw size.
        raw_bytes = sum(av2_log.sweep_path(int(t)).stat().st_size for t in av2_log.sweep_timestamps_ns)
        require_free_space(output_path, 2 * raw_bytes + FREE_SPACE_MARGIN_BYTES)
        attrs = {**plan.file_attrs, "log_id": entry.log_id, "city": av2_log.city}
        counters = {"nonfinite_points_dropped": 0}
        with atomic_path(output_path) as tmp_path:
            rows = write_log_pairs(
                tmp_path,
                attrs,
                iter_log_pairs(av2_log, plan.config, counters),
                compression=plan.config.compression,
                compression_level=plan.config.compression_level,
            )
        details = {
            "num_pairs": len(rows),
            "city": av2_log.city,
            "pairs": rows,
            "seconds": round(time.perf_counter() - started, 3),
            **counters,
        }
        return [output_path], details

    def is_finalized(self, target: Target[PreprocessPlan], manifest: Manifest) -> bool:
        return manifest.has_stage_file(INDEX_FILE) or not manifest.items_with("done")

    def finalize(self, target: Target[PreprocessPlan], manifest: Manifest) -> Sequence[Path]:
        """Rebuild index.parquet from the done logs' records (one row per pair, with its file)."""
        artifact = target.artifact
        rows: list[dict[str, Any]] = []
        for log_id in manifest.items_with("done"):
            record = artifact.read_item(log_id)
            if record is None:
                continue
            rows.extend({**row, "file": record.files[0].path} for row in record.details["pairs"])
        path = artifact.path / INDEX_FILE
        if not rows:
            path.unlink(missing_ok=True)
            return []
        write_index(path, rows)
        return [path]

    def summarize(self, target: Target[PreprocessPlan], manifest: Manifest) -> tuple[str, list[str], dict[str, Any]]:
        pairs = sum(state.details.get("num_pairs", 0) for state in manifest.items.values() if state.status == "done")
        return f"{pairs} pairs", [], {"pairs": pairs}


def preprocess(config: PreprocessConfig, workspace: Workspace | None = None, options: RunOptions = RunOptions()) -> StageRun:
    """Preprocess this shard's logs of ``config.split`` into the store; skip logs already done unless ``force``.

    ``options.finalize_only`` processes no log: it rebuilds the pair index and manifest from every shard's
    records (what a cluster's finalizer job runs after the array), which is what each run also does at its end.
    """
    return run_stage(PreprocessStage(), config, workspace or Workspace.at(), options)


def _file_attrs(config: PreprocessConfig, artifact: Artifact, labelled: bool) -> dict[str, Any]:
    return {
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


@dataclass(frozen=True)
class _PreparedSweep:
    sweep: LidarSweep
    city_SE3_ego: SE3
    city_SE3_ego_av2: Any  # av2's float32 pose (kornia Se3)
    keep: np.ndarray  # (N,) bool, non-ground by av2's rule, in av2's float32 arithmetic
    is_ground_2024: np.ndarray  # (N,) bool, ground by the 2024 challenge's rule

    @property
    def rows(self) -> SweepRows:
        return SweepRows(self.sweep.row_index, self.sweep.num_points_raw)


def _prepare(av2_log: AV2Log, timestamp_ns: int, config: PreprocessConfig) -> _PreparedSweep:
    nonfinite: NonFinitePolicy = config.nonfinite_points
    sweep = av2_log.read_sweep(timestamp_ns, nonfinite=nonfinite)
    city_SE3_ego = av2_log.city_SE3_ego(timestamp_ns)
    city_SE3_ego_av2 = city_SE3_ego_float32(*av2_log.city_pose_wxyz(timestamp_ns))
    # av2's ground test as its loader runs it (float32 city points from kornia, then the raster): a point within
    # float32 rounding of the threshold is ground here exactly when it is in av2's masks and annotation files.
    points_city_av2 = city_points_float32(city_SE3_ego_av2, sweep.xyz_ego_m, SweepRows(sweep.row_index, sweep.num_points_raw))
    is_ground = av2_log.is_ground(points_city_av2, config.ground_height_threshold_m)
    # The 2024 challenge's loader works in float64 (its own poses): so does its rule here.
    is_ground_2024 = av2_log.is_ground(city_SE3_ego.transform_points(sweep.xyz_ego_m), CHALLENGE_GROUND_THRESHOLD_M, cell="nearest")
    return _PreparedSweep(sweep=sweep, city_SE3_ego=city_SE3_ego, city_SE3_ego_av2=city_SE3_ego_av2,
                          keep=~is_ground, is_ground_2024=is_ground_2024)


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
        # av2's float32 ego motion and rigid flow (its annotation files' convention), over the whole sweep as av2 does.
        ego1_SE3_ego0_av2 = ego1_SE3_ego0_float32(s0.city_SE3_ego_av2, s1.city_SE3_ego_av2)
        rigid_av2 = rigid_flow_float32(ego1_SE3_ego0_av2, s0.sweep.xyz_ego_m, s0.rows)
        # The 2024 challenge also scores a few points av2's ground rule removes: labelled beside pc0.
        extra = ~s0.keep & ~s0.is_ground_2024
        labels, challenge = None, None
        if av2_log.is_labelled:
            # Labelled over the whole sweep, as av2 does, so that its float32 arithmetic sees av2's own arrays.
            every = scene_flow_labels(s0.sweep.xyz_ego_m.astype(np.float64), av2_log.cuboids(t0), av2_log.cuboids(t1),
                                      ego1_SE3_ego0, config.cuboid_expansion_m, rigid_av2, s0.rows)
            labels, extra_labels = every.rows(np.flatnonzero(s0.keep)), every.rows(np.flatnonzero(extra))
            challenge = Challenge2024Points(
                pc0_is_ground=s0.is_ground_2024[s0.keep],
                extra_ego0_m=s0.sweep.xyz_ego_m[extra].astype(np.float16),
                extra_index=s0.sweep.row_index[extra],
                extra_flow_residual_m=extra_labels.flow_residual_m,
                extra_flow_is_valid=extra_labels.is_valid,
                extra_flow_category=extra_labels.category_index,
            )
        yield FramePair(
            log_id=av2_log.log_id,
            timestamp_ns_0=t0,
            timestamp_ns_1=t1,
            pc0_ego1_m=moved_points(ego1_SE3_ego0.as_matrix(), s0.sweep.xyz_ego_m[s0.keep]),  # as readers make it
            pc0_ego0_m=s0.sweep.xyz_ego_m[s0.keep].astype(np.float16),
            ego1_SE3_ego0_av2=ego1_SE3_ego0_av2,
            pc1_ego1_m=s1.sweep.xyz_ego_m[s1.keep],
            pc0_index=s0.sweep.row_index[s0.keep],
            pc1_index=s1.sweep.row_index[s1.keep],
            ego1_SE3_ego0=ego1_SE3_ego0.as_matrix(),
            num_points_raw_0=s0.sweep.num_points_raw,
            num_points_raw_1=s1.sweep.num_points_raw,
            num_points_nonfinite_0=s0.sweep.num_points_nonfinite,
            num_points_nonfinite_1=s1.sweep.num_points_nonfinite,
            labels=PairLabels(labels.flow_residual_m, labels.is_valid, labels.category_index) if labels else None,
            av2_truth=_av2_truth(labels) if labels else None,
            challenge2024=challenge,
        )
        previous = s1


def _av2_truth(labels: FlowLabels) -> Av2Truth:
    if labels.flow_av2_m is None or labels.is_dynamic_av2 is None:
        raise ValueError("labels made without av2's rigid flow: preprocessing always gives it")
    return Av2Truth(labels.flow_av2_m.astype(np.float16), labels.is_dynamic_av2)


__all__ = ["PreprocessConfig", "PreprocessStage", "iter_log_pairs", "preprocess"]
