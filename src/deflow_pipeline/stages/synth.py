"""The synth stage: write a synthetic dataset's logs, in the AV2 sensor layout, into its store artifact.

The artifact ``<store>/synth/<id>/`` *is* the dataset root (``sensor/<split>/<log_id>/``); its id hashes the
dataset's generator settings, so preprocess finds it from ``data_manifest.yaml`` alone. Each log is one item:
generated into a temporary folder and renamed into place when complete, so a killed run never leaves a log
that looks finished, and a re-run generates only the missing logs.
"""

from __future__ import annotations

import logging
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from joblib import Parallel, delayed
from tqdm import tqdm

from deflow_pipeline.datasets import Dataset, get_dataset
from deflow_pipeline.errors import ConfigError, PipelineError
from deflow_pipeline.store import Artifact, Store, atomic_dir
from deflow_pipeline.synth.config import SynthConfig
from deflow_pipeline.synth.scene import build_scene, log_id_for
from deflow_pipeline.synth.writer import write_log

STAGE = "synth"
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LogJob:
    split: str
    index: int
    log_id: str
    labelled: bool


@dataclass(frozen=True)
class SynthResult:
    artifact_path: Path
    artifact_id: str
    status: str
    generated: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    manifest: dict[str, Any] = field(default_factory=dict)


def planned_logs(dataset: Dataset) -> list[LogJob]:
    """Every log the generator settings ask for, in split then index order."""
    generator = _generator(dataset)
    return [
        LogJob(split, index, log_id_for(generator.seed, split, index), dataset.is_labelled(split))
        for split, count in sorted(generator.logs.items())
        for index in range(count)
    ]


def _generator(dataset: Dataset) -> SynthConfig:
    if dataset.generator is None:
        raise ConfigError(f"{dataset.manifest_path}: dataset '{dataset.name}' is {dataset.kind}, not synthetic")
    return dataset.generator


def synth(
    dataset_name: str,
    store: Store | None = None,
    data_manifest: Path | str | None = None,
    jobs: int = 1,
    force: bool = False,
    progress: bool = False,
) -> SynthResult:
    """Generate the logs of synthetic dataset ``dataset_name`` that are not done yet (all with ``force``)."""
    store = store or Store()
    dataset = get_dataset(dataset_name, data_manifest, store, must_exist=False)
    generator = _generator(dataset)
    artifact = store.open(dataset.synth_spec)
    jobs_all = planned_logs(dataset)
    expected = [job.log_id for job in jobs_all]
    with artifact.lock():
        artifact.update_manifest(expected)
    todo = [job for job in jobs_all if force or not artifact.item_is_done(job.log_id)]
    skipped = [job.log_id for job in jobs_all if job not in todo]

    outcomes: list[tuple[str, str | None]] = []
    bar = tqdm(total=len(todo), desc="synth", unit="log", disable=not progress)
    try:
        calls = (delayed(generate_log)(job, generator, artifact) for job in todo)
        if jobs == 1 or len(todo) <= 1:
            results: Iterator[tuple[str, str | None]] = (call(*args, **kwargs) for call, args, kwargs in calls)
        else:
            results = Parallel(n_jobs=jobs, return_as="generator_unordered")(calls)
        for log_id, error in results:
            outcomes.append((log_id, error))
            if error is not None:
                log.warning("log %s failed: %s", log_id, error)
            bar.update(1)
    finally:
        bar.close()
    with artifact.lock():
        manifest = artifact.update_manifest(expected)
    return SynthResult(
        artifact_path=artifact.path,
        artifact_id=artifact.id,
        status=manifest["status"],
        generated=[log_id for log_id, error in outcomes if error is None],
        skipped=skipped,
        failed={log_id: error for log_id, error in outcomes if error is not None},
        manifest=manifest,
    )


def generate_log(job: LogJob, generator: SynthConfig, artifact: Artifact) -> tuple[str, str | None]:
    """Render one log into the artifact and record it; return ``(log_id, error or None)``. Never raises."""
    started = time.perf_counter()
    log_dir = artifact.path / "sensor" / job.split / job.log_id
    try:
        artifact.remove_temporaries([log_dir, artifact.item_record_path(job.log_id)])
        scene = build_scene(generator, job.split, job.index)
        with atomic_dir(log_dir) as tmp_dir:
            written = write_log(scene, generator, tmp_dir, labelled=job.labelled)
        files = sorted(path for path in log_dir.rglob("*") if path.is_file())
        details = {
            "split": job.split,
            "index": job.index,
            "maneuver": scene.maneuver,
            "num_sweeps": len(scene.lidar_timestamps_ns),
            "num_objects": len(scene.objects),
            "num_annotations": written.num_annotations,
            "seconds": round(time.perf_counter() - started, 3),
        }
        artifact.write_item(job.log_id, "done", files=files, details=details)
        return job.log_id, None
    except PipelineError as error:
        message = f"log {job.log_id}: {error}"
        artifact.write_item(job.log_id, "failed", error=message)
        return job.log_id, message
    except Exception as error:  # a bug: record it with its traceback, keep the other logs
        message = f"log {job.log_id}: unexpected {type(error).__name__}: {error}"
        artifact.write_item(job.log_id, "failed", error=message, details={"traceback": traceback.format_exc()})
        return job.log_id, message


def describe(result: SynthResult) -> str:
    items = result.manifest.get("items", {})
    done = sum(1 for entry in items.values() if entry["status"] == "done")
    lines = [
        f"synth artifact {result.artifact_id}: {result.status} ({done}/{len(items)} logs)",
        f"  path: {result.artifact_path} (an AV2 sensor-dataset root: sensor/<split>/<log_id>/)",
        f"  this run: {len(result.generated)} generated, {len(result.skipped)} already done, {len(result.failed)} failed",
    ]
    lines += [f"  FAILED {error}" for error in result.failed.values()]
    return "\n".join(lines)
