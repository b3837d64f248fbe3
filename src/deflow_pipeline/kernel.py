"""The stage kernel: the one way every stage runs its items, and the interface each stage offers it.

:func:`run_stage` opens the artifact and lists its items (:func:`open_target`), takes this shard's items not done
yet, runs each guarded (here or in ``jobs`` worker processes; a failed item records its error and never stops the
others; each record is written by the process that did it), rebuilds the manifest under the artifact's lock, lets
the stage write its own files when complete, and returns a :class:`StageRun` (:func:`describe` prints it). So every
guarantee about resuming, recording or locking is written once; a stage supplies what differs (:class:`Stage`).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys
import threading
import time
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Generic, TypeVar

from joblib import Parallel, delayed

from deflow_pipeline.config import StageConfig
from deflow_pipeline.datasets import Shard
from deflow_pipeline.errors import PipelineError
from deflow_pipeline.progress import DEFAULT_INTERVAL_S, Progress, ProgressMode
from deflow_pipeline.store import (
    Artifact,
    ArtifactStatus,
    ItemStatus,
    Manifest,
    process_alive,
    remove_stage_temporaries,
    remove_stale_temporaries,
)
from deflow_pipeline.workspace import Workspace

if TYPE_CHECKING:  # the kernel runs any stage: which inputs a config names is the references' business
    from deflow_pipeline.references import Request

log = logging.getLogger(__name__)

#: The exit code of a run a signal stopped after saving its state (EX_TEMPFAIL): run it again to resume.
EXIT_INTERRUPTED = 75
C = TypeVar("C", bound=StageConfig)
X = TypeVar("X")
#: What one item's work returns: the files it wrote (absolute, inside the artifact) and details to record.
ItemResult = tuple[list[Path], dict[str, Any]]
ItemWork = Callable[[str], ItemResult]


@dataclass(frozen=True)
class RunOptions:
    """How to run a stage, never what it makes: no option changes an artifact id. Each stage reads those that concern it
    (``jobs``: synth, preprocess; ``device``, ``batch_size``: infer, eval; the others: train)."""

    shard: Shard = field(default_factory=Shard)
    jobs: int = 1
    force: bool = False
    progress: ProgressMode = "off"  # a bar (terminal), a line every progress_interval_s (log file), or nothing
    progress_interval_s: float = DEFAULT_INTERVAL_S
    finalize_only: bool = False  # run no item: merge what the shards wrote (a cluster array's last job)
    device: str = "auto"
    batch_size: int = 1  # pairs per forward pass (infer, eval)
    workers: int | None = None  # train: DataLoader workers; None: 0 on CPU, 4 on GPU
    compile: bool = False
    collective_timeout_s: float | None = None  # train, several processes: a collective's timeout (None: PyTorch's)
    stage_data: Path | None = None  # train: copy the preprocess artifacts to this node-local folder first
    announce: bool = False  # train: print the run's plan (effective batch split, steps) to stderr


@dataclass(frozen=True)
class Target(Generic[X]):
    """An opened artifact: its items, whether this process records them, and what the stage resolved."""

    artifact: Artifact
    items: tuple[str, ...]
    context: X
    #: False in a process that works on items without recording them (a DDP rank other than 0).
    records: bool = True


class ItemInterrupted(Exception):
    """Raised by an item's work when a signal asks to stop (preemption): the item stays not done, the run
    reports ``interrupted``, and running the same command again resumes it."""


@dataclass(frozen=True)
class StageRun:
    """What one run of a stage did. ``status`` is the whole artifact's (all shards); the lists are this run's."""

    stage: str
    artifact_id: str
    artifact_path: Path
    status: ArtifactStatus
    manifest: Manifest
    processed: tuple[str, ...] = ()
    skipped: tuple[str, ...] = ()
    failed: Mapping[str, str] = field(default_factory=dict)
    interrupted: bool = False
    seconds: float = 0.0  # the whole run
    seconds_items: float = 0.0  # of which: doing this run's items
    seconds_finalize: float = 0.0  # of which: the stage's own files (index, submission, report)
    item_noun: str = "log"
    headline: str = ""  # the stage's count after the item count, e.g. "144 pairs"
    notes: tuple[str, ...] = ()  # the stage's own lines (a submission, metrics)
    details: Mapping[str, Any] = field(default_factory=dict)  # the stage's own results, for Python callers


class Stage(ABC, Generic[C, X]):
    """What a stage supplies to the kernel. Stage objects hold no state: one per process is enough."""

    #: The stage name: the store folder, the CLI command, the pipeline-file section.
    name: ClassVar[str]
    #: The config type.
    config_type: ClassVar[type[StageConfig]]
    #: What an item is, in messages.
    item_noun: ClassVar[str] = "log"
    #: Items may run in separate worker processes (``jobs`` > 1): the work must then be picklable.
    parallel: ClassVar[bool] = False
    #: Every process of a multi-process job (DDP) works on the same item, rank 0 records it; a cluster runs
    #: the stage as one job of several tasks, not as an array over shards of its items.
    distributed: ClassVar[bool] = False
    #: Write the stage's own files even when some items failed or are missing (preprocess: the index of
    #: the done logs); other stages write them only for a complete artifact.
    finalize_incomplete: ClassVar[bool] = False
    #: What the progress bar counts (see :meth:`item_weight`).
    progress_unit: ClassVar[str] = "log"

    #: What a config reads and makes, found once and torch-free: the stage's ``references.RESOLVE`` entry.
    resolve: ClassVar[staticmethod[[Any, Workspace], Request]]

    @abstractmethod
    def open(self, request: Request, workspace: Workspace) -> Target[X]:
        """Open the artifact ``request`` names and what its items need, cheaply (no model on a device): also used to
        plan cluster jobs."""

    def command_arguments(self, config: C, config_file: Path) -> list[str]:
        """The command-line arguments that make a job run ``config`` (written to ``config_file``)."""
        return ["--config", str(config_file)]

    def run_item(self, target: Target[X], item: str) -> ItemResult:
        """Do one item: write its files (atomically) and return them with the details to record.

        A stage whose items need set-up first (a model on a device) overrides :meth:`prepare` instead.
        """
        raise NotImplementedError(f"stage {self.name}: items run through prepare()")

    @contextlib.contextmanager
    def prepare(self, target: Target[X], options: RunOptions, todo: Sequence[str]) -> Iterator[ItemWork]:
        """Set up what running items needs (a device, a process group) and yield the work for one item.

        Called for every run, also when ``todo`` is empty (a stage may have inputs to bring up to date first).
        """
        yield functools.partial(self.run_item, target)

    def is_finalized(self, target: Target[X], manifest: Manifest) -> bool:
        """Whether the stage's own files are there (what a cluster finalizer job would write)."""
        return True

    def finalize(self, target: Target[X], manifest: Manifest) -> Sequence[Path] | None:
        """Write the stage's own files from its items' results; return them (None: keep the previous ones)."""
        return None

    def item_weight(self, target: Target[X], item: str) -> int:
        """An item's share of the progress bar (pairs of a log, say); 1 by default."""
        return 1

    def summarize(self, target: Target[X], manifest: Manifest) -> tuple[str, list[str], dict[str, Any]]:
        """The stage's headline count, its own lines and its own results, for :class:`StageRun`."""
        return "", [], {}


def open_target(stage: Stage[C, X], config: C, workspace: Workspace, request: Request | None = None) -> Target[X]:
    """Open the artifact ``config`` makes (``request``: its resolution, when the caller has it) and list its items in
    its manifest (as a run would)."""
    target = stage.open(request or stage.resolve(config, workspace), workspace)
    if target.records:
        with target.artifact.lock():
            target.artifact.update_manifest(target.items)
    return target


def run_stage(stage: Stage[C, X], config: C, workspace: Workspace, options: RunOptions = RunOptions(),
              request: Request | None = None) -> StageRun:
    """Run this shard's items of ``stage`` that are not done yet (all of them with ``force``), then finalize;
    ``request``: the config's resolution, when the caller has it."""
    started = time.perf_counter()
    target = open_target(stage, config, workspace, request)
    artifact = target.artifact
    if target.records and os.access(artifact.path, os.W_OK):  # what killed runs left, also beside done items
        removed = remove_stale_temporaries(artifact.path)
        if removed:
            log.info("%s %s: removed %d temporary file(s) of killed runs", stage.name, artifact.path, removed)
    mine = [] if options.finalize_only else options.shard.select(list(target.items))
    todo = [item for item in mine if options.force or not artifact.item_is_done(item)]
    log.info("%s %s: %d %s(s) in shard %s, %d to do", stage.name, artifact.path, len(mine), stage.item_noun,
             options.shard, len(todo))
    outcomes: list[_Outcome] = []
    stopped: ItemInterrupted | None = None
    items_started = items_ended = time.perf_counter()
    try:
        with stage.prepare(target, options, todo) as work:
            items_started = time.perf_counter()
            if todo:
                outcomes = _run_items(stage, target, work, todo, options)
            items_ended = time.perf_counter()
    except ItemInterrupted as stop:
        log.warning("%s %s: %s; run the same command again to resume", stage.name, artifact.path, stop)
        stopped, items_ended = stop, time.perf_counter()
    finalize_started = time.perf_counter()
    manifest = _finish(stage, target, changed=bool(outcomes))
    finalize_seconds = time.perf_counter() - finalize_started
    headline, notes, details = stage.summarize(target, manifest)
    return StageRun(
        stage=stage.name, artifact_id=artifact.id, artifact_path=artifact.path, status=manifest.status, manifest=manifest,
        processed=tuple(o.item for o in outcomes if o.error is None and not o.skipped),
        skipped=tuple(item for item in mine if item not in todo) + tuple(o.item for o in outcomes if o.skipped),
        failed={o.item: o.error for o in outcomes if o.error is not None}, interrupted=stopped is not None,
        seconds=time.perf_counter() - started, seconds_items=items_ended - items_started, seconds_finalize=finalize_seconds,
        item_noun=stage.item_noun, headline=headline, notes=tuple(notes) + ((str(stopped),) if stopped is not None else ()),
        details=details)


def _finish(stage: Stage[C, X], target: Target[X], changed: bool) -> Manifest:
    """Sum up the records into the manifest; write the stage's files when they are due. Complete means: every
    item done and the stage's files written."""
    artifact = target.artifact
    if not target.records:  # another process records: sum up what it wrote, write nothing
        return artifact.update_manifest(target.items, write=False)
    with artifact.lock():
        intact = artifact.stage_files_intact()
        manifest = artifact.update_manifest(target.items, write=False)
        items_done = len(manifest.items_with(ItemStatus.DONE)) == len(manifest.items)
        due = items_done or stage.finalize_incomplete
        if due and (changed or not intact or not stage.is_finalized(target, manifest)):
            if not os.access(artifact.path, os.W_OK):  # a redraw (eval's report) on a read-only store: say so
                raise PipelineError(f"{artifact.path}: the {stage.name} artifact's own files are to be written again, and "
                                    "this store cannot be written here (read-only); run the stage where it can")
            remove_stage_temporaries(artifact.path)
            try:
                files = stage.finalize(target, manifest)
            except BaseException:
                # Not complete without its files. If even this cannot be written, the first error is the one to see.
                with contextlib.suppress(OSError, PipelineError):
                    artifact.update_manifest(target.items, extra_files=[], finalized=False)
                raise
            return artifact.update_manifest(target.items, extra_files=None if files is None else list(files))
        return artifact.update_manifest(target.items)


@dataclass(frozen=True)
class _Outcome:
    item: str
    error: str | None = None  # None: done by this run
    skipped: bool = False  # done by another process while this one waited for the item


def job_count(stage: str, requested: int, items: int) -> int:
    """Worker processes: as asked, but never more than the cores here (a warning says so: each is a process of
    the stage's full memory) nor than the items to do."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if requested > cores:
        message = f"{stage}: --jobs {requested} is more than the {cores} core(s) here; using {cores}"
        log.warning(message)
        print(message, file=sys.stderr, flush=True)
    return max(1, min(requested, cores, items))


def _run_items(stage: Stage[C, X], target: Target[X], work: ItemWork, todo: list[str], options: RunOptions) -> list[_Outcome]:
    """Each item guarded, with one progress bar; in ``options.jobs`` processes where the stage allows it."""
    jobs = job_count(stage.name, options.jobs, len(todo)) if stage.parallel else 1
    weights = {item: stage.item_weight(target, item) for item in todo}
    outcomes: list[_Outcome] = []
    # A distributed stage's one item reports its own progress (training steps): no second bar over items.
    mode = "off" if stage.distributed else options.progress
    with Progress(sum(weights.values()), stage.name, stage.progress_unit, mode, options.progress_interval_s) as bar:
        if not target.records:  # a process that does not record: errors propagate to its launcher
            for item in todo:
                work(item)
                outcomes.append(_Outcome(item))
                bar.update(weights[item])
            return outcomes
        if not os.access(target.artifact.path, os.W_OK):
            asked = (f"--force redoes {len(todo)} {stage.item_noun}(s)" if options.force
                     else f"{len(todo)} {stage.item_noun}(s) are not done")
            raise PipelineError(f"{target.artifact.path}: {asked}, first {todo[0]}, and this store cannot be written "
                                "here (read-only); run the stage where it can")
        guard = functools.partial(guarded, target.artifact, stage.item_noun, work=work, force=options.force,
                                  wait=not stage.distributed, parent_pid=os.getpid())
        results: Iterator[_Outcome]
        if jobs == 1 or len(todo) <= 1:
            results = (guard(item) for item in todo)
        else:
            results = Parallel(n_jobs=jobs, return_as="generator_unordered")(delayed(guard)(item) for item in todo)
        for outcome in results:
            outcomes.append(outcome)
            if outcome.error is not None:
                log.warning("%s failed: %s", outcome.item, outcome.error)
            bar.update(weights[outcome.item])
    return outcomes


def guarded(artifact: Artifact, noun: str, item: str, work: ItemWork, force: bool = False, wait: bool = True,
            parent_pid: int | None = None) -> _Outcome:
    """Do one item under its writer lock and record the outcome; never raises but :class:`ItemInterrupted`. A second
    process waits for the lock (``wait`` False: says who holds it) and then skips an item done meanwhile, unless ``force``."""
    if parent_pid is not None and parent_pid != os.getpid():
        _exit_with_parent(parent_pid)
    with contextlib.ExitStack() as held:
        try:
            held.enter_context(artifact.item_lock(item, wait=wait))
        except PipelineError as busy:  # another process holds it and we do not wait: its record is not ours to write
            return _Outcome(item, f"{noun} {item}: {busy}")
        done_before = artifact.item_is_done(item)
        try:
            if not force and done_before:
                return _Outcome(item, skipped=True)
            files, details = work(item)
            artifact.write_item(item, ItemStatus.DONE, files=files, details=details)
            return _Outcome(item)
        except ItemInterrupted:
            raise
        except PipelineError as error:  # bad input: the message names the file
            message = _record_failure(artifact, item, f"{noun} {item}: {error}", {}, done_before)
        except Exception as error:  # a bug: record it with its traceback, keep the other items
            message = _record_failure(artifact, item, f"{noun} {item}: unexpected {type(error).__name__}: {error}",
                                      {"traceback": traceback.format_exc()}, done_before)
    return _Outcome(item, message)


def _record_failure(artifact: Artifact, item: str, message: str, details: dict[str, Any], done_before: bool) -> str:
    """Record a failed item, unless it was done before this (forced) run and its files are still the ones
    recorded: a forced run replaces an item only with a new result, so a complete artifact stays complete when a
    redo fails (the run still reports the failure and exits 1). Returns the message to report."""
    if done_before and artifact.item_is_done(item):  # the work failed before it replaced any of the item's files
        return f"{message}; the previous result is kept (--force replaces an item only when its new run succeeds)"
    artifact.write_item(item, ItemStatus.FAILED, error=message, details=details)
    return message


_watching_parent = False


def _exit_with_parent(parent_pid: int) -> None:
    """In a worker process: end it when the run that started it (``parent_pid``, recorded before the workers
    were made) dies: a killed run must not leave workers writing. The pid is the one recorded, not the worker's
    parent now: a worker whose run was killed before its first item is already reparented (to PID 1 or a
    subreaper), and watching that would watch forever."""
    global _watching_parent
    if _watching_parent:
        return
    _watching_parent = True

    def watch() -> None:
        while process_alive(parent_pid):
            time.sleep(0.5)
        os._exit(70)  # the run is gone: stop now; what this worker was writing stays a temporary

    if not process_alive(parent_pid):
        os._exit(70)
    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def describe(run: StageRun) -> str:
    """The summary of a run that every stage prints: the artifact's state, this run's counts, the stage's lines."""
    done = len(run.manifest.items_with(ItemStatus.DONE))
    headline = f", {run.headline}" if run.headline else ""
    state = "interrupted (run again to resume)" if run.interrupted else run.status
    lines = [
        f"{run.stage} artifact {run.artifact_id}: {state} ({done}/{len(run.manifest.items)} {run.item_noun}s done{headline})",
        f"  path: {run.artifact_path}",
        f"  this run: {len(run.processed)} processed, {len(run.skipped)} already done, {len(run.failed)} failed"
        f" ({run.seconds:.1f} s)",
    ]
    lines += [f"  {note}" for note in run.notes]
    lines += [f"  FAILED {error}" for error in run.failed.values()]
    return "\n".join(lines)


__all__ = [
    "EXIT_INTERRUPTED", "ItemInterrupted", "RunOptions", "Stage", "StageRun", "Target", "describe", "open_target", "run_stage"
]  # fmt: skip
