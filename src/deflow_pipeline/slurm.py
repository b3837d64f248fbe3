"""Stages as SLURM jobs: sbatch scripts written from templates, submitted with ``sbatch``, judged by manifests.

SLURM schedules; the store decides what is left. ``submit`` opens the stage's artifact (a local run's id), submits
the shards with logs missing or failed as an array (``--shard $SLURM_ARRAY_TASK_ID/N``, N fixed per artifact), then
a finalizer (``afterok``) that merges them; a batch submitted again redoes only what is not done. Training is one
job whose tasks are the DDP ranks; it requeues itself when preempted. Scripts, logs and a record of each submission
live under the artifact's ``slurm/``. A submission is checked first as a node would: a time limit within the
partition's, a partition that exists, an effective batch the ranks divide.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from pydantic import Field, field_validator, model_validator

from deflow_pipeline.config import StageConfig, StrictModel, content_hash, read_yaml_mapping
from deflow_pipeline.datasets import Shard
from deflow_pipeline.errors import ConfigError, NotMadeYet, PipelineError
from deflow_pipeline.kernel import Stage, Target, open_target
from deflow_pipeline.pipeline import pipeline_steps
from deflow_pipeline.stages import get_stage, preflight
from deflow_pipeline.store import Artifact, ArtifactStatus, atomic_write_text, utc_now
from deflow_pipeline.workspace import Workspace

SUBMISSIONS_FILE = "submissions.jsonl"


class JobResources(StrictModel):
    """What one job (or one array task) asks SLURM for. None: the cluster's default."""

    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    time: str | None = Field(None, description="wall-clock limit, e.g. 04:00:00")
    cpus_per_task: int | None = Field(None, ge=1)
    mem: str | None = Field(None, description="memory per node, e.g. 16G")
    nodes: int = Field(1, ge=1, description="train only")
    tasks_per_node: int | None = Field(None, ge=1, description="train: DDP ranks per node (default: gpus_per_node, else 1)")
    gpus_per_node: int = Field(0, ge=0)
    shards: int = Field(1, ge=1, description="array tasks over the logs (preprocess, infer, eval)")
    array_parallelism: int | None = Field(None, ge=1, description="at most this many array tasks at once (%N)")
    extra_sbatch: list[str] = Field(default_factory=list, description="more sbatch options, e.g. --constraint=a100")
    setup: list[str] = Field(default_factory=list, description="shell lines run first in these jobs, after slurm.setup "
                                                               "(e.g. module load cuda); slurm.defaults' come before a stage's own")

    def sbatch_lines(self, finalizer: bool = False) -> list[str]:
        options: dict[str, str | int | None] = {"partition": self.partition, "account": self.account, "qos": self.qos,
                                                "time": self.time, "mem": self.mem}
        if not finalizer:  # a finalizer merges files: one CPU, but the stage's memory (it loads what the stage loads)
            options["cpus-per-task"] = self.cpus_per_task
        lines = [f"#SBATCH --{name}={value}" for name, value in options.items() if value is not None]
        if not finalizer:
            lines += [f"#SBATCH {option}" for option in self.extra_sbatch]
        return lines

    def array_lines(self) -> list[str]:
        """An array task's options: the above, and its GPUs (one task per shard, one node)."""
        return self.sbatch_lines() + ([f"#SBATCH --gpus-per-node={self.gpus_per_node}"] if self.gpus_per_node else [])


#: What each stage's jobs ask for when the pipeline file does not say (slurm.defaults, then slurm.<stage>, come above).
STAGE_RESOURCES: dict[str, dict[str, Any]] = {
    "synth": {"shards": 4, "cpus_per_task": 4, "mem": "8G"}, "preprocess": {"shards": 16, "cpus_per_task": 4, "mem": "8G"},
    "pseudolabel": {"shards": 16, "cpus_per_task": 2, "mem": "8G"}, "infer": {"shards": 8, "cpus_per_task": 4, "mem": "16G"},
    "eval": {"shards": 8, "cpus_per_task": 4, "mem": "16G"}, "train": {"gpus_per_node": 1, "cpus_per_task": 8, "mem": "32G"},
}


class SlurmConfig(StageConfig):
    """The ``slurm`` section of a pipeline file: resources per stage and how jobs start. Not part of any id."""

    section = "slurm"

    setup: list[str] = Field(default_factory=list, description="shell lines run first in every job (module load, venv)")
    python: str | None = Field(None, description="the interpreter jobs run; default: the one submitting")
    stage_data_to: str | None = Field(None, description="train: copy the data to this node-local folder, e.g. $TMPDIR")
    signal_seconds: int = Field(300, ge=10, description="train: USR1 this long before the time limit (save, requeue)")
    defaults: JobResources = Field(default_factory=JobResources, description="what every stage's jobs ask for unless its own "
                                   "section says otherwise (partition, account, qos, setup lines): above the built-in defaults below")
    synth: JobResources = Field(default_factory=lambda: JobResources(**STAGE_RESOURCES["synth"]))
    preprocess: JobResources = Field(default_factory=lambda: JobResources(**STAGE_RESOURCES["preprocess"]))
    pseudolabel: JobResources = Field(default_factory=lambda: JobResources(**STAGE_RESOURCES["pseudolabel"]))
    infer: JobResources = Field(default_factory=lambda: JobResources(**STAGE_RESOURCES["infer"]))
    eval: JobResources = Field(default_factory=lambda: JobResources(**STAGE_RESOURCES["eval"]))
    train: JobResources = Field(default_factory=lambda: JobResources(**STAGE_RESOURCES["train"]))

    @model_validator(mode="before")
    @classmethod
    def _defaults_under_stages(cls, values: Any) -> Any:
        """Each stage's resources: the built-in ones, then ``defaults``, then its own section (its setup lines after
        the defaults')."""
        defaults = values.get("defaults") if isinstance(values, dict) else None
        if not isinstance(defaults, dict) or not defaults:
            return values
        merged = dict(values)
        for stage, built_in in STAGE_RESOURCES.items():
            own = values.get(stage) or {}
            if isinstance(own, dict):
                lines = [defaults.get("setup") or [], own.get("setup") or []]  # not lists: refused as they are, below
                setup = lines[0] + lines[1] if all(isinstance(part, list) for part in lines) else own.get("setup", defaults.get("setup"))
                merged[stage] = {**built_in, **defaults, **own, "setup": setup}
        return merged

    @field_validator("stage_data_to")
    @classmethod
    def _one_shell_word(cls, value: str | None) -> str | None:
        if value is not None and any(char in value for char in '"`\\'):
            raise ValueError('is put in double quotes in the job script: no ", ` or \\ in it')
        return value

    @classmethod
    def from_file(cls, path: Path) -> SlurmConfig:
        """The ``slurm`` section of pipeline file ``path``; a file without one is refused (its jobs would run
        with SLURM's defaults: no time limit of ours, any partition)."""
        if not isinstance(read_yaml_mapping(path).get(cls.section), dict):
            raise ConfigError(f"{path}: no 'slurm' section to say what the jobs ask for (partition, time, GPUs); add one "
                              "(pipelines/cluster.yaml shows every key) or give --slurm-config FILE")
        return cls.load(path)

    def ranks(self) -> int:
        """DDP ranks of a training job: its SLURM tasks over all nodes."""
        return self.train.nodes * (self.train.tasks_per_node or max(self.train.gpus_per_node, 1))


#: sbatch's --time formats: minutes, MM:SS, HH:MM:SS, D-HH, D-HH:MM, D-HH:MM:SS.
_TIME = re.compile(r"^(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?$")


def time_limit_s(text: str) -> int | None:
    """Seconds of a SLURM time limit (None: not one of sbatch's formats); "infinite"/"UNLIMITED" is -1."""
    if text.strip().lower() in ("infinite", "unlimited"):
        return -1
    match = _TIME.fullmatch(text.strip())
    if match is None:
        return None
    days, first, second, third = match.groups()
    if days is not None:  # D-HH[:MM[:SS]]
        return int(days) * 86400 + int(first) * 3600 + int(second or 0) * 60 + int(third or 0)
    if third is not None:
        return int(first) * 3600 + int(second) * 60 + int(third)
    if second is not None:
        return int(first) * 60 + int(second)
    return int(first) * 60


def check_submission(stage_name: str, config: StageConfig, slurm: SlurmConfig) -> None:
    """Refuse what the node would refuse after queueing: a job without a time limit or with one SLURM cannot read,
    a partition SLURM does not have or whose limit is shorter, a training whose effective batch the job's ranks
    do not divide."""
    job: JobResources = getattr(slurm, stage_name)
    where = f"slurm.{stage_name}"
    if job.time is None:
        raise ConfigError(f"{where}.time is not set: the job would get the partition's default limit, which its "
                          "checkpoints and requeue cannot plan for; set it, e.g. time: \"04:00:00\"")
    seconds = time_limit_s(job.time)
    if seconds is None or seconds == 0:
        raise ConfigError(f"{where}.time {job.time!r} is not a SLURM time limit (minutes, HH:MM:SS or D-HH:MM:SS)")
    if job.partition is not None and shutil.which("sinfo") is not None:
        shown = subprocess.run(["sinfo", "-h", "-p", job.partition, "-o", "%l"], capture_output=True, text=True)
        limits = [time_limit_s(line) for line in shown.stdout.split()] if shown.returncode == 0 else []
        if not limits and (shown.returncode == 0 or "partition" in shown.stderr.lower()):
            raise ConfigError(f"{where}.partition {job.partition!r}: SLURM has no such partition (sinfo lists the ones it has)")
        longest = max((limit for limit in limits if limit is not None), default=-1)
        if longest != -1 and seconds > longest:
            raise ConfigError(f"{where}.time {job.time} is longer than partition {job.partition}'s limit "
                              f"({shown.stdout.split()[0]}): SLURM would leave the job pending")
    if stage_name == "train":
        config.accumulation_for(slurm.ranks())  # type: ignore[attr-defined]


class StepState(StrEnum):
    """A step of a submitted chain: its artifact complete (nothing submitted), its jobs submitted, or submitted
    before its inputs exist (it resolves its artifact when it starts)."""

    COMPLETE = "complete"
    SUBMITTED = "submitted"
    DEFERRED = "deferred"

@dataclass(frozen=True)
class Submission:
    stage: str
    artifact_path: Path
    shards: int
    array_indices: list[int] = field(default_factory=list)
    job_ids: dict[str, str] = field(default_factory=dict)  # role ("array", "finalize", "train") -> SLURM job id
    scripts: list[Path] = field(default_factory=list)
    dry_run: bool = False
    distributed: bool = False  # one job whose tasks are the ranks (train), not an array over shards
    deferred: bool = False  # submitted before its inputs exist: the jobs resolve the artifact when they start

    def describe(self) -> str:
        verb = "would submit" if self.dry_run else "submitted"
        lines = [f"{self.stage} artifact {self.artifact_path.name}: {self.artifact_path}" if not self.deferred else
                 f"{self.stage} artifact: its id is known once its inputs are made (its jobs resolve it when they start)"]
        if self.distributed:
            lines.append(f"  {verb} the {self.stage} job {self.job_ids.get(self.stage, '')}".rstrip() if self.scripts
                         else "  trained already: nothing submitted")
        elif self.array_indices:
            lines.append(f"  {verb} shards {_ranges(self.array_indices)} of {self.shards} (array job "
                         f"{self.job_ids.get('array', '-')}), then the finalizer (job {self.job_ids.get('finalize', '-')})")
        elif self.scripts:
            lines.append(f"  every shard is done; {verb} the finalizer only (job {self.job_ids.get('finalize', '-')})")
        else:
            lines.append("  every shard is done and the artifact is complete: nothing submitted")
        lines += [f"  script: {path}" for path in self.scripts]
        if self.dry_run and self.scripts:
            lines.append(f"  (a dry run: these scripts are in the temporary folder {self.scripts[0].parent}, left for you to read; "
                         "delete it when done. Nothing was queued or written to the store.)")
        return "\n".join(lines)


def submit(
    stage_name: str, config: StageConfig, slurm: SlurmConfig, workspace: Workspace, device: str = "auto", dry_run: bool = False,
    after: list[str] | tuple[str, ...] = (),
) -> Submission:
    """Submit what is left of ``stage_name``'s artifact for ``config``: an array over its shards and a finalizer,
    or (a distributed stage: train) one job whose tasks are its ranks. ``after``: job ids it must wait for
    (``afterok``). Raises ConfigError when the artifact cannot be opened yet (an input is missing or incomplete).
    A dry run writes its scripts to a temporary folder and reads the store, never writes it (an artifact the
    planning had to create, still empty, is removed again)."""
    preflight(stage_name, config)  # the node would fail after queueing: fail here, before anything is written
    check_submission(stage_name, config, slurm)
    stage = get_stage(stage_name)
    try:
        request = stage.resolve(config, workspace)
    except NotMadeYet:
        if not dry_run:  # nothing would make them: a chain does (submit pipeline)
            raise
        scripts = Path(tempfile.mkdtemp(prefix=f"deflow-{stage.name}-dry-run-"))
        return submit_deferred(stage_name, config, slurm, workspace, scripts, device, dry_run, after)
    target = stage.open(request, workspace) if dry_run else open_target(stage, config, workspace, request)
    artifact = target.artifact
    fresh = dry_run and not any(artifact.path.iterdir())
    try:
        if stage.distributed:
            shards, todo = 1, list[int]()
            done = all(artifact.item_is_done(item) for item in target.items)
        else:
            shards, todo = _shards_to_do(target, slurm, stage.name)
            manifest = artifact.read_manifest()
            done = not todo and manifest is not None and manifest.status == ArtifactStatus.COMPLETE and stage.is_finalized(target, manifest)
        if done:
            return Submission(stage.name, artifact.path, shards, dry_run=dry_run, distributed=stage.distributed)
        scratch = Path(tempfile.mkdtemp(prefix=f"deflow-{stage.name}-dry-run-")) if dry_run else None
        folder, stamp = _slurm_folder(scratch, logs_inside=False) if scratch else _slurm_folder(artifact.path)
        if stage.distributed:
            submission = _distributed_jobs(stage, config, slurm, workspace, device, dry_run, after, folder, stamp, artifact.path, artifact.id)
        else:
            submission = _array_jobs(stage, config, slurm, workspace, dry_run, after, folder, stamp, artifact.path, artifact.id, shards, todo)
        if not dry_run:
            _record(artifact.path, submission)
        return submission
    finally:
        if fresh:  # the artifact's folder, and its stage's and the store's if they are empty now
            for made in (artifact.path, artifact.path.parent, workspace.store.root):
                if made.is_dir() and not any(made.iterdir()):
                    made.rmdir()


def _shards_to_do(target: Target[Any], slurm: SlurmConfig, stage_name: str) -> tuple[int, list[int]]:
    """The artifact's shard count (the first submission's, else the slurm section's) and the shards with a log
    not done."""
    artifact, logs = target.artifact, list(target.items)
    shards = _shard_count(artifact, getattr(slurm, stage_name).shards)
    return shards, [index for index in range(shards) if any(not artifact.item_is_done(log) for log in Shard(index, shards).select(logs))]


def submit_deferred(
    stage_name: str, config: StageConfig, slurm: SlurmConfig, workspace: Workspace, folder: Path, device: str = "auto",
    dry_run: bool = False, after: list[str] | tuple[str, ...] = (),
) -> Submission:
    """Submit ``stage_name`` for ``config`` before its inputs exist: every shard (or the training), after the
    jobs ``after``. Each job resolves the artifact itself when it starts; scripts and logs go to ``folder``."""
    check_submission(stage_name, config, slurm)
    stage = get_stage(stage_name)
    _, stamp = _slurm_folder(folder, logs_inside=False)
    name = f"{stage.name}-{content_hash(config.identity(), 8)}"
    # Several deferred steps of one stage share the chain's folder and second (two splits' preprocessing, each
    # run's predictions): the config's hash keeps their scripts and config files apart.
    stamp = f"{stamp}-{name[-8:]}"
    if stage.distributed:
        submission = _distributed_jobs(stage, config, slurm, workspace, device, dry_run, after, folder, stamp, folder, name)
    else:
        shards = getattr(slurm, stage.name).shards
        submission = _array_jobs(stage, config, slurm, workspace, dry_run, after, folder, stamp, folder, name, shards, list(range(shards)))
    return dataclasses.replace(submission, deferred=True)


def _array_jobs(
    stage: Stage[Any, Any], config: StageConfig, slurm: SlurmConfig, workspace: Workspace, dry_run: bool, after: Sequence[str],
    folder: Path, stamp: str, where: Path, name: str, shards: int, todo: list[int],
) -> Submission:
    """Write and submit the array over shards ``todo`` (if any), then the finalizer (afterok)."""
    resources_: JobResources = getattr(slurm, stage.name)
    config_file = folder / f"{stamp}-{stage.name}-config.yaml"
    atomic_write_text(config_file, yaml.safe_dump({config.section: config.to_dict()}, sort_keys=True))
    command = _command(slurm, workspace, stage.name, stage.command_arguments(config, config_file.resolve())
                       + (["--jobs", '"${SLURM_CPUS_PER_TASK:-1}"'] if stage.parallel else []))
    values = {"stage": stage.name, "shards": str(shards), "job_name": f"deflow-{stage.name}-{name[-8:]}",
              "log_dir": str((folder / "logs").resolve()), "setup": "\n".join([*slurm.setup, *resources_.setup]),
              "workdir": shlex.quote(str(Path.cwd())),
              "command": command}
    scripts, job_ids = [], {}
    dependency = _dependency(after)
    if todo:
        array = _ranges(todo) + (f"%{resources_.array_parallelism}" if resources_.array_parallelism else "")
        script = folder / f"{stamp}-{stage.name}-array.sbatch"
        _write_script(script, "array.sbatch", {**values, "array": array, "sbatch_options": "\n".join(resources_.array_lines())})
        scripts.append(script)
        if not dry_run:
            job_ids["array"] = _sbatch(script, dependency)
            dependency = _dependency([job_ids["array"]])
    finalize = folder / f"{stamp}-{stage.name}-finalize.sbatch"
    finalizer_options = resources_.sbatch_lines(finalizer=True) + ["#SBATCH --cpus-per-task=1"]
    _write_script(finalize, "finalize.sbatch", {**values, "sbatch_options": "\n".join(finalizer_options)})
    scripts.append(finalize)
    if not dry_run:
        job_ids["finalize"] = _sbatch(finalize, dependency)
    return Submission(stage.name, where, shards, todo, job_ids, scripts, dry_run)


def _distributed_jobs(
    stage: Stage[Any, Any], config: StageConfig, slurm: SlurmConfig, workspace: Workspace, device: str, dry_run: bool,
    after: Sequence[str], folder: Path, stamp: str, where: Path, name: str,
) -> Submission:
    """Write and submit a training as one job (several nodes possible); it requeues itself when preempted."""
    job: JobResources = getattr(slurm, stage.name)
    tasks = job.tasks_per_node or max(job.gpus_per_node, 1)
    config_file = folder / f"{stamp}-{stage.name}-config.yaml"
    atomic_write_text(config_file, yaml.safe_dump({config.section: config.to_dict()}, sort_keys=True))
    arguments = [*stage.command_arguments(config, config_file.resolve()), "--device", device]
    setup = [*slurm.setup, *job.setup]
    if slurm.stage_data_to:  # expanded by the job's shell, on the node: quoted, and a variable it names must be set there
        arguments += ["--stage-data", f'"{slurm.stage_data_to}"']
        setup += [f': "${{{name}:?is not set on this node, and slurm.stage_data_to names it}}"'
                  for name in re.findall(r"\$\{?(\w+)", slurm.stage_data_to)]
    options = job.sbatch_lines() + [f"#SBATCH --nodes={job.nodes}", f"#SBATCH --ntasks-per-node={tasks}"]
    if job.gpus_per_node:
        options.append(f"#SBATCH --gpus-per-node={job.gpus_per_node}")
    script = folder / f"{stamp}-{stage.name}.sbatch"
    _write_script(script, "train.sbatch", {
        "job_name": f"deflow-{stage.name}-{name[-8:]}", "log_dir": str((folder / "logs").resolve()),
        "nodes": str(job.nodes), "tasks_per_node": str(tasks), "signal_seconds": str(slurm.signal_seconds),
        "sbatch_options": "\n".join(options), "setup": "\n".join(setup), "workdir": shlex.quote(str(Path.cwd())),
        # srun's tasks get the job's CPUs per task (Slurm 22.05+ no longer passes --cpus-per-task on to srun)
        "srun_options": f" --cpus-per-task={job.cpus_per_task}" if job.cpus_per_task else "",
        "command": _command(slurm, workspace, stage.name, arguments)})
    job_ids = {} if dry_run else {stage.name: _sbatch(script, _dependency(after))}
    return Submission(stage.name, where, 1, [], job_ids, [script], dry_run, distributed=True)


def _dependency(after: Sequence[str]) -> list[str]:
    """sbatch options to start after every job of ``after`` succeeded, and to be cancelled if one fails
    (else a dependent job would wait forever with DependencyNeverSatisfied)."""
    return [f"--dependency=afterok:{':'.join(after)}", "--kill-on-invalid-dep=yes"] if after else []


@dataclass(frozen=True)
class PipelineSubmission:
    """What ``submit pipeline`` did for each step of a pipeline file's chain."""

    config_path: Path
    folder: Path  # <store>/pipelines/<name>/: the chain's record, and the scripts of steps submitted before their inputs
    steps: list[dict[str, Any]]
    dry_run: bool

    def describe(self) -> str:
        verb = "would submit" if self.dry_run else "submitted"
        lines = [f"pipeline {self.config_path}: {len(self.steps)} steps (record: {self.folder / SUBMISSIONS_FILE})"]
        for step in self.steps:
            jobs = ", ".join(f"{role} {job}" for role, job in step["job_ids"].items())
            after = f" after {', '.join(step['after'])}" if step["after"] else ""
            where = step["artifact"] or "its id is known once its inputs are made"
            state = {StepState.COMPLETE: "complete, nothing submitted", StepState.SUBMITTED: f"{verb} ({jobs or 'dry run'}){after}",
                     StepState.DEFERRED: f"{verb} before its inputs exist ({jobs or 'dry run'}){after}"}[StepState(step["state"])]
            lines.append(f"  {step['key']}: {state}; {where}")
            if self.dry_run:
                lines += [f"    script: {path}" for path in step["scripts"]]
        if self.dry_run:
            folders = sorted({str(self.folder), *(str(Path(path).parent) for step in self.steps for path in step["scripts"])})
            lines.append(f"(a dry run: the record and the scripts above are in {len(folders)} temporary folder(s), "
                         f"{', '.join(folders)}, left for you to read; delete them when done. Nothing was queued or written to the store.)")
        return "\n".join(lines)


def submit_pipeline(config_path: Path, slurm: SlurmConfig, workspace: Workspace, device: str = "auto", dry_run: bool = False) -> PipelineSubmission:
    """Submit every step of ``config_path``'s chain that is not complete, each after the jobs of the steps it reads. A
    step whose inputs are complete is submitted as ``submit`` would (its shards not done); one whose inputs are still to
    be made is submitted whole and resolves its artifact when it starts. After a failure the same command resumes."""
    config_path = Path(config_path)
    steps = pipeline_steps(config_path, workspace)
    for step in steps:  # every step's packages, then resources: nothing is queued for a chain that would fail on a node
        preflight(step.stage, step.config, step.key)
    for step in steps:
        check_submission(step.stage, step.config, slurm)
    name = f"{config_path.stem}-{content_hash(str(config_path.resolve()), 8)}"
    folder = (Path(tempfile.mkdtemp(prefix=f"deflow-pipeline-dry-run-{name}-")) if dry_run
              else workspace.store.root / "pipelines" / name)
    folder.mkdir(parents=True, exist_ok=True)
    last_jobs: dict[str, list[str]] = {}  # step key -> the job ids a dependent step waits for
    pending: set[str] = set()  # steps with something submitted (their artifacts are not complete yet)
    records = []
    for step in steps:
        after = sorted({job for need in step.needs for job in last_jobs.get(need, [])})
        waits = any(need in pending for need in step.needs)
        if waits:
            submission, state = submit_deferred(step.stage, step.config, slurm, workspace, folder, device, dry_run, after), StepState.DEFERRED
        else:
            submission = submit(step.stage, step.config, slurm, workspace, device, dry_run, after)
            state = StepState.SUBMITTED if submission.scripts else StepState.COMPLETE
        if state is not StepState.COMPLETE:
            pending.add(step.key)
            final = submission.job_ids.get("finalize") or submission.job_ids.get(step.stage)
            last_jobs[step.key] = [final] if final else []
        records.append({"key": step.key, "stage": step.stage, "state": state, "after": after, "job_ids": submission.job_ids,
                        "artifact": None if state is StepState.DEFERRED else str(submission.artifact_path),
                        "scripts": [str(path) for path in submission.scripts]})
    result = PipelineSubmission(config_path, folder, records, dry_run)
    with open(folder / SUBMISSIONS_FILE, "a") as handle:
        handle.write(json.dumps({"submitted": utc_now(), "config": str(config_path.resolve()), "dry_run": dry_run,
                                 "steps": records}, sort_keys=True) + "\n")
    return result


def pipeline_status(store_root: Path, query_slurm: bool = True) -> list[str]:
    """The latest chain submitted for each pipeline file, each step with the state SLURM gives its jobs."""
    lines = []
    for record_path in sorted((store_root / "pipelines").glob(f"*/{SUBMISSIONS_FILE}")):
        entries = [json.loads(line) for line in record_path.read_text().splitlines() if line.strip()]
        latest = next((entry for entry in reversed(entries) if not entry["dry_run"]), None)
        if latest is None:
            continue
        jobs = [job for step in latest["steps"] for job in step["job_ids"].values()]
        states = queue_states(jobs) if jobs and query_slurm else {}
        lines.append(f"pipeline {latest['config']} (submitted {latest['submitted']}):")
        for step in latest["steps"]:
            if step["state"] == StepState.COMPLETE:
                lines.append(f"  {step['key']}: complete")
                continue
            unknown = "not queued (ended: see its artifact)" if query_slurm else "(SLURM not asked)"
            shown = ", ".join(f"{role} {job} {states.get(job, unknown)}" for role, job in step["job_ids"].items())
            lines.append(f"  {step['key']}: {shown}" + (f" (after {', '.join(step['after'])})" if step["after"] else ""))
    return lines


def read_submissions(artifact_path: Path) -> list[dict[str, Any]]:
    """Every submission recorded for an artifact (``slurm/submissions.jsonl``), oldest first."""
    path = artifact_path / "slurm" / SUBMISSIONS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def queue_states(job_ids: list[str]) -> dict[str, str]:
    """Job id → state for jobs SLURM still knows (pending, running, or recently ended)."""
    if shutil.which("squeue") is None:
        return {}
    done = subprocess.run(["squeue", "-h", "-j", ",".join(job_ids), "-o", "%i %T"], capture_output=True, text=True)
    states: dict[str, str] = {}
    for line in done.stdout.splitlines():
        job, _, state = line.partition(" ")
        base = job.split("_")[0]
        states[base] = state if base not in states else f"{states[base]}, {state}"
    return states


# -- helpers ---------------------------------------------------------------------------------------------


def _shard_count(artifact: Artifact, configured: int) -> int:
    """An artifact keeps the shard count it was first submitted with: shards then always hold the same logs."""
    previous = [entry["shards"] for entry in read_submissions(artifact.path)]
    return previous[0] if previous else configured


def _slurm_folder(path: Path, logs_inside: bool = True) -> tuple[Path, str]:
    """An artifact's ``slurm/`` folder (or ``path`` itself) with its ``logs/``, and a time stamp for file names."""
    folder = path / "slurm" if logs_inside else path
    (folder / "logs").mkdir(parents=True, exist_ok=True)
    return folder, utc_now().replace(":", "").replace("+0000", "Z")


def _command(slurm: SlurmConfig, workspace: Workspace, stage: str, arguments: list[str]) -> str:
    python = slurm.python or sys.executable
    parts = [shlex.quote(python), "-m", "deflow_pipeline", "--store", shlex.quote(str(workspace.store.root.resolve())),
             "--data-manifest", shlex.quote(str(workspace.data_manifest.resolve())), stage]
    # Arguments are ours (paths, flags, a few shell expansions meant for the job): quote only plain paths.
    parts += [argument if (argument.startswith(("-", '"')) or "$" in argument) else shlex.quote(argument) for argument in arguments]
    return " ".join(parts)


def _write_script(path: Path, template: str, values: dict[str, str]) -> None:
    text = (resources.files("deflow_pipeline") / "slurm_templates" / template).read_text()
    for name, value in values.items():
        text = text.replace("{{" + name + "}}", value)
    if "{{" in text:
        raise PipelineError(f"template {template}: unfilled placeholder near {text[text.index('{{'):][:40]!r}")
    atomic_write_text(path, text)
    path.chmod(0o755)


def _sbatch(script: Path, options: list[str] | tuple[str, ...] = ()) -> str:
    if shutil.which("sbatch") is None:
        raise PipelineError("sbatch not found: submit from a SLURM login node (or set PATH and SLURM_CONF)")
    done = subprocess.run(["sbatch", "--parsable", *options, str(script)], capture_output=True, text=True)
    if done.returncode != 0:
        raise PipelineError(f"{script}: sbatch refused it: {done.stderr.strip() or done.stdout.strip()}")
    return done.stdout.strip().split(";")[0]


def _record(artifact_path: Path, submission: Submission) -> None:
    entry = {"submitted": utc_now(), "stage": submission.stage, "shards": submission.shards,
             "array_indices": submission.array_indices, "job_ids": submission.job_ids,
             "scripts": [str(p) for p in submission.scripts], "dry_run": submission.dry_run,
             "distributed": submission.distributed}
    with open(artifact_path / "slurm" / SUBMISSIONS_FILE, "a") as handle:
        handle.write(json.dumps(entry, sort_keys=True) + "\n")


def _ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5] → "0-2,5" (sbatch --array syntax)."""
    parts, start = [], None
    for k, value in enumerate(indices):
        if start is None:
            start = value
        if k + 1 == len(indices) or indices[k + 1] != value + 1:
            parts.append(str(start) if start == value else f"{start}-{value}")
            start = None
    return ",".join(parts)


__all__ = ["JobResources", "PipelineSubmission", "SlurmConfig", "Submission", "pipeline_status", "queue_states",
           "read_submissions", "submit", "submit_deferred", "submit_pipeline"]
