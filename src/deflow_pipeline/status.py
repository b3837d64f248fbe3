"""``deflow-pipeline status``: per artifact, which items are done, failed (with their error) or missing,
grouped by the shards of its latest cluster submission, and the state of that submission's jobs."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deflow_pipeline.contracts.checkpoint_header import read_checkpoint_header
from deflow_pipeline.contracts.metrics_log import read_metrics
from deflow_pipeline.datasets import Shard
from deflow_pipeline.errors import InputError
from deflow_pipeline.metrics.selection import best_validation
from deflow_pipeline.slurm import queue_states, read_submissions
from deflow_pipeline.store import ArtifactStatus, ItemStatus, read_manifest_file, readable_name


@dataclass(frozen=True)
class TrainingProgress:
    """Where a train artifact's run stands, from its files: last.pt's step, metrics.jsonl's validations, its record."""

    done: bool  # the model item is recorded done
    step: int | None  # the steps last.pt holds (None: no last.pt yet)
    last_bytes: int
    best_metric: str
    best: dict[str, Any] | None  # the validation best.pt was saved at

    @property
    def state(self) -> str:
        """The word the listing shows: complete, or "resumable at step N" when a last.pt can carry a run on
        (after a stop, a kill or a failure alike), else the manifest's own."""
        if self.done:
            return "complete"
        return f"resumable at step {self.step}" if self.step is not None else ""

    def summary(self) -> str:
        """Steps and the best validation, e.g. "180 steps; best EPE 3-Way Average 0.1858 at step 160"."""
        parts = [f"{self.step} steps" if self.step is not None else "no checkpoint yet"]
        if self.best is not None and self.best.get(self.best_metric) is not None:
            parts.append(f"best {self.best_metric} {float(self.best[self.best_metric]):.4f} at step {self.best['step']}")
        return "; ".join(parts)


def training_progress(artifact_path: Path) -> TrainingProgress | None:
    """A train artifact's progress (None for another stage's artifact or an unreadable one)."""
    manifest_path = artifact_path / "manifest.json"
    try:
        manifest = read_manifest_file(manifest_path)
        metric = str(json.loads((artifact_path / "config.json").read_text())["train"]["best_metric"])
    except (InputError, OSError, ValueError, KeyError, TypeError):
        return None
    if manifest.stage != "train":
        return None
    last = artifact_path / "checkpoints" / "last.pt"
    step, size = None, 0
    if last.is_file():
        try:
            step, size = read_checkpoint_header(last).training_step, last.stat().st_size
        except InputError:  # cut short by a kill: the run redoes it
            pass
    done = any(state.status is ItemStatus.DONE for state in manifest.items.values())
    return TrainingProgress(done, step, size, metric, best_validation(read_metrics(artifact_path), metric))


def evaluation_details(artifact_path: Path) -> str:
    """An evaluation's runs, from its metrics.json, first said INCOMPLETE when it read inputs that were not
    (``--allow-incomplete``); "-" before it has metrics."""
    try:  # its JSON, not EvalSummary: a listing starts without pandas
        value = json.loads((artifact_path / "metrics.json").read_text())
        runs, incomplete = [str(run["name"]) for run in value["runs"]], [str(entry) for entry in value.get("incomplete_inputs") or ()]
    except (OSError, ValueError, KeyError, TypeError):
        return "-"
    return (f"INCOMPLETE inputs ({'; '.join(incomplete)}): " if incomplete else "") + "runs " + ", ".join(runs)


def status_report(artifact_path: Path, query_slurm: bool = True) -> str:
    """Per shard (of the latest submission, else one), which items are done, failed (with the error) or missing."""
    manifest = read_manifest_file(artifact_path / "manifest.json")
    items = manifest.items
    submissions = read_submissions(artifact_path)
    shards = submissions[-1]["shards"] if submissions else 1
    counts = {state: len(manifest.items_with(state)) for state in ItemStatus}
    name = readable_name(artifact_path)
    # The manifest's word is from its last run: a file deleted or cut short since then is said here, not hidden.
    damaged = manifest.plainly_damaged(artifact_path)
    state = "damaged" if damaged and manifest.status is ArtifactStatus.COMPLETE else manifest.status
    lines = [f"{manifest.stage} {manifest.id}{f' ({name})' if name else ''}: {state} ({counts[ItemStatus.DONE]} done, {counts[ItemStatus.FAILED]} failed, "
             f"{counts[ItemStatus.MISSING]} missing of {len(items)}) {artifact_path}"]
    if damaged:
        lines.append(f"  damaged: {len(damaged)} file(s) missing or changed since recorded, first {damaged[0]}; "
                     f"run `deflow-pipeline verify {manifest.id}`, then its stage again, which redoes them")
    progress = training_progress(artifact_path)
    if progress is not None:
        lines.append(f"  training: {progress.summary()}"
                     + ("" if progress.done or progress.step is None else
                        f"; resumable at step {progress.step} (last.pt, {progress.last_bytes / 2**20:.0f} MiB): run the same "
                        "train command again to go on"))
    names = sorted(items)
    for index in range(shards):
        mine = Shard(index, shards).select(names)
        states = {state: [name for name in mine if items[name].status is state] for state in ItemStatus}
        verdict = "done" if len(states[ItemStatus.DONE]) == len(mine) else ("FAILED" if states[ItemStatus.FAILED] else "missing")
        label = f"  shard {index}/{shards}: " if shards > 1 else "  "
        lines.append(f"{label}{verdict}: {len(states[ItemStatus.DONE])} done, {len(states[ItemStatus.FAILED])} failed, {len(states[ItemStatus.MISSING])} missing")
        lines += [f"      failed  {name}: {items[name].error}" for name in states[ItemStatus.FAILED]]
        lines += [f"      missing {name}" for name in states[ItemStatus.MISSING][:5]]
        if len(states[ItemStatus.MISSING]) > 5:
            lines.append(f"      ... and {len(states[ItemStatus.MISSING]) - 5} more missing")
    if submissions:
        last = submissions[-1]
        jobs = last.get("job_ids", {})
        live = queue_states(list(jobs.values())) if (query_slurm and jobs) else {}
        described = ", ".join(f"{role} {job}: {live.get(job, 'not queued')}" for role, job in jobs.items()) or "dry run"
        lines.append(f"  last submission {last['submitted']}: {described}")
    return "\n".join(lines)


__all__ = ["TrainingProgress", "evaluation_details", "status_report", "training_progress"]
