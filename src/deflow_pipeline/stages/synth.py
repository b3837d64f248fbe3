"""The synth stage: a synthetic dataset's logs in the AV2 sensor layout, in its store artifact ``<store>/synth/<id>/``
(the dataset root, its id the generator settings', so preprocess finds it from ``data_manifest.yaml`` alone). Each
log is an item, generated in a temporary folder and renamed into place when complete.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deflow_pipeline.datasets import Dataset
from deflow_pipeline.kernel import ItemResult, RunOptions, Stage, StageRun, Target, run_stage
from deflow_pipeline.references import Request, resolve_synth
from deflow_pipeline.specs import SynthRequest
from deflow_pipeline.store import Manifest, atomic_dir, remove_temporaries
from deflow_pipeline.synth.config import SynthConfig
from deflow_pipeline.synth.scene import build_scene, log_id_for
from deflow_pipeline.synth.writer import write_log
from deflow_pipeline.workspace import Workspace


@dataclass(frozen=True)
class LogJob:
    split: str
    index: int
    log_id: str
    labelled: bool


@dataclass(frozen=True)
class SynthPlan:
    generator: SynthConfig
    jobs: dict[str, LogJob]  # by log id


def planned_logs(dataset: Dataset) -> list[LogJob]:
    """Every log the generator settings ask for, in split then index order."""
    generator = dataset.require_generator()
    return [
        LogJob(split, index, log_id_for(generator.seed, split, index), dataset.is_labelled(split))
        for split, count in sorted(generator.logs.items())
        for index in range(count)
    ]


class SynthStage(Stage[SynthRequest, SynthPlan]):
    name = "synth"
    config_type = SynthRequest
    parallel = True

    resolve = staticmethod(resolve_synth)

    def open(self, request: Request, workspace: Workspace) -> Target[SynthPlan]:
        dataset = workspace.dataset(request.config.dataset, must_exist=False)
        jobs = planned_logs(dataset)
        artifact = workspace.store.open(request.spec)
        return Target(artifact, tuple(job.log_id for job in jobs), SynthPlan(dataset.require_generator(), {job.log_id: job for job in jobs}))

    def command_arguments(self, config: SynthRequest, config_file: Path) -> list[str]:
        return ["--dataset", config.dataset]  # its settings live in the data manifest, not in a config file

    def run_item(self, target: Target[SynthPlan], item: str) -> ItemResult:
        started = time.perf_counter()
        job, generator, artifact = target.context.jobs[item], target.context.generator, target.artifact
        log_dir = artifact.path / "sensor" / job.split / job.log_id
        remove_temporaries([log_dir, artifact.item_record_path(job.log_id)])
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

    def summarize(self, target: Target[SynthPlan], manifest: Manifest) -> tuple[str, list[str], dict[str, Any]]:
        return "", [f"dataset root: {target.artifact.path} (an AV2 sensor-dataset root: sensor/<split>/<log_id>/)"], {}


def synth(dataset: str, workspace: Workspace | None = None, options: RunOptions = RunOptions()) -> StageRun:
    """Generate the logs of synthetic dataset ``dataset`` that are not done yet (all with ``force``)."""
    return run_stage(SynthStage(), SynthRequest(dataset=dataset), workspace or Workspace.at(), options)


__all__ = ["SynthRequest", "SynthStage", "planned_logs", "synth"]
