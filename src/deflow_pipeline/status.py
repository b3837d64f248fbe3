"""``deflow-pipeline status``: per artifact, which items are done, failed (with their error) or missing,
grouped by the shards of its latest cluster submission, and the state of that submission's jobs."""

from __future__ import annotations

from pathlib import Path

from deflow_pipeline.datasets import Shard
from deflow_pipeline.slurm import queue_states, read_submissions
from deflow_pipeline.store import ArtifactStatus, ItemStatus, read_manifest_file, readable_name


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


__all__ = ["status_report"]
