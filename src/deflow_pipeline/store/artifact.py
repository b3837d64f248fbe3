"""One artifact's lifecycle: open it, record its items (each by the process that did it), rebuild its
manifest under a lock, verify its files, and stage a complete one onto node-local disk."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import json
import os
import platform
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deflow_pipeline.errors import PipelineError
from deflow_pipeline.store.files import FREE_SPACE_MARGIN_BYTES, atomic_dir, symbolic_links, utc_now, write_json
from deflow_pipeline.store.records import (
    ArtifactSpec,
    ArtifactStatus,
    FileEntry,
    ItemRecord,
    ItemState,
    ItemStatus,
    Manifest,
    file_entry,
    item_record_file,
    link_problem,
    read_manifest_file,
)
from deflow_pipeline.version import code_version


@dataclass(frozen=True)
class VerifyReport:
    """What :meth:`Artifact.verify` found: the damaged files (none: all as recorded) and how much it hashed."""

    path: Path
    problems: tuple[str, ...]
    bytes_hashed: int


class Artifact:
    """One stage output folder. Create with :meth:`Store.open` (or :meth:`Store.existing`)."""

    def __init__(self, path: Path, spec: ArtifactSpec) -> None:
        self.path = path
        self.spec = spec

    @property
    def id(self) -> str:
        return self.spec.artifact_id

    @property
    def manifest_path(self) -> Path:
        return self.path / "manifest.json"

    def item_record_path(self, item: str) -> Path:
        """``items/<item>.json`` (:func:`item_record_file`)."""
        return item_record_file(self.path, item)

    # -- items -------------------------------------------------------------------------------------------

    def read_item(self, item: str) -> ItemRecord | None:
        """The item's record; None when there is none, it is unreadable, or it is another item's (a record copied
        over this one): the item is then redone, never taken as done."""
        record = _read_record(self.item_record_path(item))
        return record if record is not None and record.item == item else None

    def item_is_done(self, item: str) -> bool:
        """Done means: recorded done, with its files, each there as recorded (size, else hash)."""
        return self._is_done(self.read_item(item))

    def _is_done(self, record: ItemRecord | None) -> bool:
        # Every stage's item writes at least one file: a done record that lists none was edited, not written.
        return (record is not None and record.status == ItemStatus.DONE and bool(record.files)
                and all(entry.is_present(self.path) for entry in record.files))

    @contextlib.contextmanager
    def item_lock(self, item: str, wait: bool = True) -> Iterator[None]:
        """Hold the item's writer lock: one process writes an item at a time (shards, identical runs).

        ``wait`` False: a :class:`PipelineError` saying which process holds it, instead of waiting.
        """
        path = self.item_record_path(item).with_suffix(".lock")
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a+") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.seek(0)
                holder = handle.read().strip() or "another process"
                if not wait:
                    raise PipelineError(f"{self.path}: {item} is being written by {holder}; wait for it to end or stop it") from None
                fcntl.flock(handle, fcntl.LOCK_EX)
            handle.seek(0)
            handle.truncate()
            handle.write(f"process {os.getpid()} on {platform.node()} since {utc_now()}\n")
            handle.flush()
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def write_item(self, item: str, status: ItemStatus, *, files: list[Path] | tuple[Path, ...] = (), error: str | None = None,
                   details: Mapping[str, Any] | None = None) -> ItemRecord:
        """Record an item's outcome; ``files`` (absolute, inside the artifact) must already be in place."""
        record = ItemRecord(item=item, status=status, error=error, files=tuple(self._file_entry(path) for path in files),
                            details=dict(details or {}), finished=utc_now())
        write_json(self.item_record_path(item), record.to_json())
        return record

    def _file_entry(self, path: Path) -> FileEntry:
        return file_entry(path, self.path)

    def item_records(self) -> dict[str, ItemRecord]:
        records = {}
        items_dir = self.path / "items"
        if items_dir.is_dir():
            for path in sorted(items_dir.glob("*.json")):
                record = _read_record(path)
                if record is not None and self.item_record_path(record.item) == path:  # not a record copied over another
                    records[record.item] = record
        return records

    # -- manifest ----------------------------------------------------------------------------------------

    def read_manifest(self) -> Manifest | None:
        if not self.manifest_path.is_file():
            return None
        return read_manifest_file(self.manifest_path)

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """An exclusive lock on the artifact, for the read-modify-write of its manifest.

        In a store this process cannot write (a cluster's read-only dataset store) there is nothing to
        guard: reading a finished artifact takes no lock, and a write would fail with its own clear error.
        """
        try:
            handle = open(self.path / ".lock", "a")
        except OSError as error:
            if error.errno not in (errno.EROFS, errno.EACCES, errno.EPERM):
                raise
            yield
            return
        with handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def update_manifest(
        self, expected_items: Sequence[str], extra_files: Sequence[Path] | None = None, write: bool = True,
        finalized: bool = True, stage_entries: Sequence[FileEntry] | None = None,
    ) -> Manifest:
        """Rebuild manifest.json from the item records (under :meth:`lock`). ``extra_files``: the stage's own files (None:
        the previous ones, or ``stage_entries``); ``write=False`` only returns it; ``finalized=False``: the stage's files
        could not be written, so the artifact is not complete."""
        try:
            previous = self.read_manifest()
        except PipelineError:  # a damaged summary: rebuilt from the records, which are the truth
            previous = None
        records = self.item_records()
        items: dict[str, ItemState] = {}
        for item in expected_items:
            record = records.get(item)
            if record is None or (record.status == ItemStatus.DONE and not self._is_done(record)):
                items[item] = ItemState(ItemStatus.MISSING)
            elif record.status == ItemStatus.DONE:
                items[item] = ItemState(ItemStatus.DONE, details=record.details)
            else:
                items[item] = ItemState(ItemStatus.FAILED, error=record.error)
        statuses = {state.status for state in items.values()}
        status = (ArtifactStatus.FAILED if ItemStatus.FAILED in statuses else
                  ArtifactStatus.INCOMPLETE if ItemStatus.MISSING in statuses else ArtifactStatus.COMPLETE)
        if status is ArtifactStatus.COMPLETE and not finalized:
            status = ArtifactStatus.INCOMPLETE
        files = [entry for item, state in items.items() if state.status == ItemStatus.DONE for entry in records[item].files]
        if stage_entries is not None:
            stage_files = list(stage_entries)
        elif extra_files is None:
            # Kept even when one went missing (a report deleted by hand): then the artifact is not complete,
            # and its stage's next run writes the file again.
            stage_files = list(previous.stage_files) if previous else []
        else:
            stage_files = [self._file_entry(path) for path in extra_files]
        if status is ArtifactStatus.COMPLETE and any(entry.problem(self.path) for entry in stage_files):
            status = ArtifactStatus.INCOMPLETE
        files.extend(stage_files)
        manifest = Manifest(
            stage=self.spec.stage, id=self.id, schema_version=self.spec.schema_version, config=self.spec.config,
            inputs=self.spec.inputs, code_version=code_version(), created=previous.created if previous else utc_now(),
            updated=utc_now(), status=status, items=items, files=tuple(sorted(files, key=lambda entry: entry.path)),
            stage_files=tuple(stage_files), size_bytes=sum(entry.size_bytes for entry in files))
        if not write:
            return manifest
        if previous is not None and _content(previous) == _content(manifest):
            return previous  # nothing changed: nothing written (a finished artifact needs no write access)
        write_json(self.manifest_path, manifest.to_json())
        return manifest

    def stage_files_intact(self) -> bool:
        """Whether every stage file the manifest lists is still there as recorded (a report deleted by hand is not)."""
        try:
            manifest = self.read_manifest()
        except PipelineError:
            return False
        return manifest is not None and all(entry.problem(self.path) is None for entry in manifest.stage_files)

def verify_artifact(artifact: Artifact, expected_items: Sequence[str] | None = None,
                    content_problem: Callable[[Path], str | None] | None = None) -> VerifyReport:
    """Hash every recorded file again (bit rot, edits that kept size and time) and say what is bad; ``content_problem``:
    what the caller's formats make wrong beyond the hash. A done item with a bad file is recorded failed and a bad stage
    file dropped from the manifest, so the stage's next run redoes them. The verdict is the files' alone: a symbolic link
    anywhere inside is damage, and an item an earlier verify recorded damaged is still damaged until its stage redoes it.
    Call under the artifact's lock."""
    links = symbolic_links(artifact.path)
    problems = [link_problem(link) for link in links]
    hashed = 0
    for item, record in artifact.item_records().items():
        if record.status == ItemStatus.FAILED and (earlier := record.details.get("damaged")):
            problems += [f"{problem} (found by an earlier verify; the stage's next run redoes {item})" for problem in earlier
                         if not any(problem.startswith(f"{link}:") for link in links)]
        if record.status != ItemStatus.DONE:
            continue
        hashed += sum(entry.size_bytes for entry in record.files)
        bad = [problem for entry in record.files if (problem := _entry_problem(artifact.path, entry, content_problem))]
        if not record.files:
            bad = [f"{item}: recorded done but lists no file"]
        if bad:
            problems += bad
            artifact.write_item(item, ItemStatus.FAILED, error=f"verify found {len(bad)} damaged file(s), first {bad[0]}; "
                                                  "the next run of the stage redoes this item", details={"damaged": bad})
    try:
        manifest = artifact.read_manifest()
    except PipelineError as error:
        manifest, problems = None, [*problems, str(error)]
    if manifest is not None:
        # The records are the truth the manifest sums up: a done item without its record (the records deleted, a
        # folder copied without them) is not done, whatever the summary says.
        problems += [f"{artifact.item_record_path(item)}: missing, though manifest.json calls {item} done; the stage's "
                     "next run redoes it" for item in manifest.unrecorded_done_items(artifact.path)]
        hashed += sum(entry.size_bytes for entry in manifest.stage_files)
        checked = [(entry, _entry_problem(artifact.path, entry, content_problem)) for entry in manifest.stage_files]
        problems += [problem for _, problem in checked if problem]
        items = list(expected_items) if expected_items is not None else list(manifest.items)
        # A bad stage file keeps its record without a time, so every later check hashes it and finds it bad:
        # the artifact is incomplete until its stage writes the file again.
        entries = [dataclasses.replace(entry, mtime_ns=None) if problem else entry for entry, problem in checked]
        artifact.update_manifest(items, stage_entries=entries)
    return VerifyReport(artifact.path, tuple(dict.fromkeys(problems)), hashed)  # a linked file is one problem, not two


def _entry_problem(root: Path, entry: FileEntry, content_problem: Callable[[Path], str | None] | None) -> str | None:
    problem = entry.problem(root, rehash=True)
    if problem is None and content_problem is not None:
        problem = content_problem(root / entry.path)
    return problem


def _content(manifest: Manifest) -> dict[str, Any]:
    """What a manifest says, without when and by which code it was last summed up."""
    value = manifest.to_json()
    for key in ("updated", "code_version"):
        value.pop(key)
    return value


def _read_record(path: Path) -> ItemRecord | None:
    """An item record, or None when there is none or it is unreadable (the item is then redone)."""
    try:
        return ItemRecord.from_json(json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


#: The folder of ``--stage-data DIR`` that copies go into: never ``DIR/<stage>/<id>``, which in a store (a
#: mistyped path, another store's root) is an artifact a copy would replace without its item records.
STAGED_FOLDER = "deflow-staged"


def stage_artifact(source: Path, staging_root: Path) -> Path:
    """Copy a complete artifact to ``staging_root/deflow-staged/<stage>/<id>/`` (node-local disk) once and return the
    copy: shared cluster filesystems are slow for many small reads. The first process of a node copies under a lock,
    the others reuse it; a copy that does not match the source's manifest is made again."""
    source = Path(source)
    manifest_text = (source / "manifest.json").read_text()
    manifest = read_manifest_file(source / "manifest.json")
    if manifest.status != ArtifactStatus.COMPLETE:
        raise PipelineError(f"{source}: only a complete artifact can be staged (it is {manifest.status})")
    destination = Path(staging_root) / STAGED_FOLDER / source.parent.name / source.name
    if destination.resolve() == source.resolve():
        raise PipelineError(f"{source}: --stage-data {staging_root} would copy the artifact onto itself")
    destination.parent.mkdir(parents=True, exist_ok=True)

    def matches() -> bool:
        if not (destination / "manifest.json").is_file() or (destination / "manifest.json").read_text() != manifest_text:
            return False
        return all(entry.is_present(destination) for entry in manifest.files)

    with open(destination.parent / f".{source.name}.lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        if not matches():
            # a node's local disk is often small: say so before copying, not with a half copy hours into the job
            needed = sum(entry.size_bytes for entry in manifest.files) + FREE_SPACE_MARGIN_BYTES
            if (free := shutil.disk_usage(destination.parent).free) < needed:
                raise PipelineError(f"--stage-data {staging_root}: {free / 2**30:.1f} GiB free, and {source} needs "
                                    f"{needed / 2**30:.1f} GiB: stage to a larger node-local folder, or train without --stage-data")
            with atomic_dir(destination) as tmp:
                for entry in manifest.files:
                    (tmp / entry.path).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(source / entry.path, tmp / entry.path)
                (tmp / "manifest.json").write_text(manifest_text)
    return destination


