"""The synth stage: write a synthetic dataset's logs, in the AV2 sensor layout, into its store artifact.

The artifact ``<store>/synth/<id>/`` *is* the dataset root (``sensor/<split>/<log_id>/``); its id hashes the
dataset's generator settings, so preprocess finds it from ``data_manifest.yaml`` alone. Each log is one item:
generated into a temporary folder and renamed into place when complete, so a killed run never leaves a log
that looks finished, and a re-run generates only the missing logs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deflow_pipeline.datasets import Dataset, get_dataset
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.runner import guarded, run_all
from deflow_pipeline.store import Artifact, Store, atomic_dir
from deflow_pipeline.synth.config import SynthConfig
from deflow_pipeline.synth.scene import build_scene, log_id_for
from deflow_pipeline.synth.writer import write_log

STAGE = "synth"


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

    outcomes = run_all(generate_log, [(job, generator, artifact) for job in todo], jobs, progress, "synth")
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
    return guarded(artifact, job.log_id, lambda: _generate_log(job, generator, artifact))


def _generate_log(job: LogJob, generator: SynthConfig, artifact: Artifact) -> tuple[list[Path], dict[str, Any]]:
    started = time.perf_counter()
    log_dir = artifact.path / "sensor" / job.split / job.log_id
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
    return files, details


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
