"""The preprocess stage: raw AV2 logs (or the authors' files, an ``osf-h5`` dataset, imported with their labels) → the
per-sweep store (:mod:`deflow_pipeline.contracts.pairs`). Each log is an item: ``data/<log_id>.h5`` written under a
temporary name, then its record; a failed log records its error and the others go on; ``index.parquet`` lists
every pair of every done log.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deflow_pipeline.config import canonical_json
from deflow_pipeline.contracts.av2log import AV2Log, ego_SE3_sensor
from deflow_pipeline.contracts.pairs import EGO_SE3_UP_LIDAR_ATTR, INDEX_FILE, PAIR_INTERVAL_S, write_index, write_log_pairs
from deflow_pipeline.datasets import LOG_ID_PATTERN, LogEntry
from deflow_pipeline.errors import InputError
from deflow_pipeline.kernel import ItemResult, RunOptions, Stage, StageRun, Target, run_stage
from deflow_pipeline.labelling.frame_pairs import iter_log_pairs
from deflow_pipeline.labelling.osf_pairs import (
    IMPORT_NOTE,
    ImportCounts,
    declared_bytes,
    file_mounting,
    file_points_frame,
    iter_osf_pairs,
    pose_convention_note,
)
from deflow_pipeline.references import Request, resolve_preprocess
from deflow_pipeline.specs import PreprocessConfig
from deflow_pipeline.store import (
    FREE_SPACE_MARGIN_BYTES,
    Artifact,
    FileEntry,
    ItemStatus,
    Manifest,
    atomic_path,
    atomic_write_text,
    file_entry,
    json_text,
    remove_temporaries,
    require_free_space,
)
from deflow_pipeline.version import code_version, library_versions
from deflow_pipeline.workspace import Workspace


@dataclass(frozen=True)
class PreprocessPlan:
    config: PreprocessConfig
    logs: dict[str, LogEntry]  # by log id
    labelled: bool
    file_attrs: dict[str, Any]  # written into every pairs file
    kind: str = "av2-sensor"  # the dataset's kind: osf-h5 logs are imported files
    declared_points_frame: str | None = None  # osf-h5: for files that do not say
    calibration_dir: Path | None = None  # osf-h5: ``<av2_root>/sensor/<split>``, the logs' calibration, where declared
    #: Said after an input file's error: how to get the file back ("" when only the user can: real AV2 data).
    restore_hint: str = ""


class PreprocessStage(Stage[PreprocessConfig, PreprocessPlan]):
    name = "preprocess"
    config_type = PreprocessConfig
    parallel = True
    finalize_incomplete = True  # the index of the done logs, whatever failed

    resolve = staticmethod(resolve_preprocess)

    def open(self, request: Request, workspace: Workspace) -> Target[PreprocessPlan]:
        config: PreprocessConfig = request.config
        dataset = workspace.dataset(config.dataset)
        logs = dataset.list_logs(config.split)
        labelled = dataset.is_labelled(config.split)
        artifact = workspace.store.open(request.spec)
        # A synthetic log is the store's own output: its stage redoes a log whose files changed (size or time).
        hint = (f"; a synthetic log: `deflow-pipeline synth --dataset {config.dataset}` restores it (after damage that "
                "kept a file's size and time, run `deflow-pipeline verify` first)") if dataset.kind == "synthetic" else ""
        calibration = dataset.av2_root / "sensor" / config.split if dataset.av2_root is not None else None
        plan = PreprocessPlan(config, {entry.log_id: entry for entry in logs}, labelled, _file_attrs(config, artifact, labelled),
                              dataset.kind, dataset.points_frame, calibration, hint)
        return Target(artifact, tuple(entry.log_id for entry in logs), plan)

    def run_item(self, target: Target[PreprocessPlan], item: str) -> ItemResult:
        try:
            return self._log(target, item)
        except InputError as error:
            if not target.context.restore_hint:
                raise
            raise InputError(error.path, error.problem + target.context.restore_hint) from None

    def _log(self, target: Target[PreprocessPlan], item: str) -> ItemResult:
        plan, artifact = target.context, target.artifact
        entry = plan.logs[item]
        started = time.perf_counter()
        output_path = artifact.path / "data" / f"{entry.log_id}.h5"
        if not LOG_ID_PATTERN.fullmatch(entry.log_id):
            raise InputError(entry.log_dir, f"log id {entry.log_id!r} is not a safe file name")
        remove_temporaries([output_path, artifact.path / RAW_FILES_DIR / f"{entry.log_id}.json", artifact.item_record_path(entry.log_id)])
        counters: dict[str, Any] = {"nonfinite_points_dropped": 0}
        if plan.kind == "osf-h5":
            if not entry.log_dir.is_file():
                raise InputError(entry.log_dir, "no such file")
            file_frame = file_points_frame(entry.log_dir, plan.declared_points_frame)  # type: ignore[arg-type]
            counts, inputs = ImportCounts(), [entry.log_dir]
            mounting = None
            if file_frame == "up_lidar":  # moved into the ego frame where the lidar's mounting is known: the file's, else AV2's
                mounting = file_mounting(entry.log_dir)
                if mounting is None and plan.calibration_dir is not None:
                    mounting = ego_SE3_sensor(plan.calibration_dir / entry.log_id, "up_lidar", "an import of a file in its frame")
            frame = "ego" if mounting is not None else file_frame
            # The store needs about what the file's sweeps declare, which a compressed file may hold in a fraction of it.
            needed_bytes = max(2 * entry.log_dir.stat().st_size, declared_bytes(entry.log_dir))
            attrs = {**plan.file_attrs, "log_id": entry.log_id, "city": "", "points_frame": frame, "imported": IMPORT_NOTE}
            if mounting is not None:
                attrs[EGO_SE3_UP_LIDAR_ATTR] = mounting.as_matrix()
            pairs = iter_osf_pairs(entry.log_dir, entry.log_id, plan.labelled, counts, plan.config.nonfinite_points, mounting,
                                   lidar_frame=file_frame == "up_lidar")
            source = {"city": "", "points_frame": frame, "imported": IMPORT_NOTE, "file_points_frame": file_frame}
        else:
            av2_log = AV2Log.open(entry.log_dir, plan.labelled)
            # The store holds each sweep whole, compressed (docs/hdf5-schema.md gives its size): twice the raw size is ample.
            needed_bytes = 2 * sum(av2_log.sweep_path(int(t)).stat().st_size for t in av2_log.sweep_timestamps_ns)
            attrs = {**plan.file_attrs, "log_id": entry.log_id, "city": av2_log.city, "points_frame": "ego"}
            if (mounting := av2_log.ego_SE3_up_lidar()) is not None:  # what DUFOMap's rays and an up_lidar export need
                attrs[EGO_SE3_UP_LIDAR_ATTR] = mounting.as_matrix()
            pairs = iter_log_pairs(av2_log, plan.config, counters)
            source = {"city": av2_log.city, "points_frame": "ego"}
            inputs = av2_log.input_files()
        # What the log is made from, taken before its sweeps are read (written once its pairs are): the root stays out of
        # ids (data may move), so a file changed in place would otherwise be reused without a word.
        raw_entries = [file_entry(path, _raw_root(entry)).to_json() for path in inputs]
        # HDF5 cannot fail cleanly on a full disk (it may crash the process): make sure the file fits first.
        require_free_space(output_path, needed_bytes + FREE_SPACE_MARGIN_BYTES)
        with atomic_path(output_path) as tmp_path:
            rows = write_log_pairs(tmp_path, attrs, pairs, compression=plan.config.compression,
                                   compression_level=plan.config.compression_level)
        # Not one of the item's files: a record of its inputs, which :func:`changed_raw_files` keeps up to date.
        atomic_write_text(artifact.path / RAW_FILES_DIR / f"{entry.log_id}.json", json_text(raw_entries))
        if plan.kind == "osf-h5":
            counters.update(nonfinite_points_dropped=counts.nonfinite_points_dropped, empty_groups_skipped=counts.empty_groups_skipped,
                            **counts.sweep_gaps.counters())
            if counts.pose_convention_points:
                counters.update({key: value for key, value in vars(counts).items() if key.startswith("pose_convention")})
        details = {
            "num_pairs": len(rows),
            **source,
            "pairs": rows,
            "seconds": round(time.perf_counter() - started, 3),
            **counters,
        }
        return [output_path], details

    def is_finalized(self, target: Target[PreprocessPlan], manifest: Manifest) -> bool:
        return manifest.has_stage_file(INDEX_FILE) or not manifest.items_with(ItemStatus.DONE)

    def finalize(self, target: Target[PreprocessPlan], manifest: Manifest) -> Sequence[Path]:
        """Rebuild index.parquet from the done logs' records (one row per pair, with its file)."""
        artifact = target.artifact
        rows: list[dict[str, Any]] = []
        for log_id in manifest.items_with(ItemStatus.DONE):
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
        pairs = sum(state.details.get("num_pairs", 0) for state in manifest.items.values() if state.status == ItemStatus.DONE)
        changed = changed_raw_files(target, manifest)
        convention = pose_convention_note(state.details for state in manifest.items.values() if state.status == ItemStatus.DONE)
        notes = [f"NOTE: {convention}"] if convention else []
        if gaps := [(log_id, state.details) for log_id, state in manifest.items.items()
                    if state.status == ItemStatus.DONE and state.details.get("sweep_gaps_split")]:
            log_id, details = gaps[0]
            notes.append(f"NOTE: {sum(d['sweep_gaps_split'] for _, d in gaps)} pair(s) not made where a log's sweeps are not "
                         f"{PAIR_INTERVAL_S[0]:g} to {PAIR_INTERVAL_S[1]:g} s apart (a dropped sweep), in {len(gaps)} log(s), first "
                         f"{log_id}: {details.get('first_sweep_gap', '')}; no pair or window spans such a gap")
        if changed:
            log_id, problem = next(iter(changed.items()))
            notes.append(f"WARNING: the raw files of {len(changed)} done log(s) changed since they were preprocessed, first "
                         f"{log_id}: {problem}; the artifact holds what they were: run again with --force to redo them "
                         "(and the stages downstream with --force: their ids do not follow the data's place or time)")
        return f"{pairs} pairs", notes, {"pairs": pairs, "changed_raw_logs": sorted(changed)}


def preprocess(config: PreprocessConfig, workspace: Workspace | None = None, options: RunOptions = RunOptions()) -> StageRun:
    """Preprocess this shard's logs of ``config.split`` into the store, skipping done ones unless ``force``;
    ``options.finalize_only`` processes none and rebuilds the index and manifest from every shard's records."""
    return run_stage(PreprocessStage(), config, workspace or Workspace.at(), options)


#: Per log, ``raw/<log_id>.json``: each input file (relative to the log's folder) with its size, time and SHA-256
#: (beside the item's files, not one of them: its times are brought up to date when a copy changed only those).
RAW_FILES_DIR = "raw"


def _raw_root(entry: LogEntry) -> Path:
    return entry.log_dir if entry.log_dir.is_dir() else entry.log_dir.parent  # a folder (AV2) or a file (osf-h5)


def changed_raw_files(target: Target[PreprocessPlan], manifest: Manifest) -> dict[str, str]:
    """The done logs whose input files are not those recorded, with the first difference. A stat per file; one whose
    time changed but not its size is hashed, and if its bytes are the recorded ones its record takes the new time. A
    file no longer there (raw data deleted once preprocessed) is not compared."""
    changed = {}
    for log_id in manifest.items_with(ItemStatus.DONE):
        entry = target.context.logs.get(log_id)
        path = target.artifact.path / RAW_FILES_DIR / f"{log_id}.json"
        try:
            recorded = [FileEntry.from_json(value) for value in json.loads(path.read_text())]
        except (OSError, ValueError, KeyError, TypeError):  # made by a version that kept no record: nothing to compare
            continue
        if entry is None:
            continue
        problem, now = _compare_raw(_raw_root(entry), recorded)
        if problem is not None:
            changed[log_id] = problem
        elif now != recorded:
            with contextlib.suppress(OSError):  # a store this process cannot write: checked again next time
                atomic_write_text(path, json_text([value.to_json() for value in now]))
    return changed


def _compare_raw(root: Path, recorded: list[FileEntry]) -> tuple[str | None, list[FileEntry]]:
    """(the first difference or None, the records with the times of files whose bytes are unchanged)."""
    now = []
    for value in recorded:
        path = root / value.path
        if not path.exists():
            now.append(value)
            continue
        if (problem := value.problem(root, follow_links=True)) is not None:  # a new time alone: hashed there
            return problem, recorded
        now.append(dataclasses.replace(value, mtime_ns=path.stat().st_mtime_ns))
    return None, now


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


__all__ = ["PreprocessConfig", "PreprocessStage", "preprocess"]
