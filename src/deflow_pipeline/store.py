"""The artifact store: versioned, content-addressed stage outputs that resume item by item.

Layout::

    <store>/<stage>/<id>/
        manifest.json        what made it (config, inputs, code and schema versions) and what it holds
        items/<item>.json    one record per item (per log for preprocess): done with its files, or failed
        ...                  the stage's files

The id hashes the stage, its config, the identity of its inputs and its schema version, so the same
request gives the same folder and any change gives a new one. Item records are the source of truth and
each is written by the process that did the item, so parallel workers and cluster shards never share a
file; ``manifest.json`` is a summary rebuilt from them under a lock. Every file is written under a
temporary name and renamed into place when complete: a killed run leaves no file that looks finished.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import errno
import fcntl
import functools
import hashlib
import json
import math
import os
import platform
import re
import shutil
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from deflow_pipeline.config import canonical_json, content_hash
from deflow_pipeline.errors import ConfigError, PipelineError
from deflow_pipeline.version import code_version

STORE_ENV = "DEFLOW_STORE"
DEFAULT_STORE = Path("artifacts")
MANIFEST_SCHEMA_VERSION = 1
TMP_MARKER = ".tmp-"
#: Names that may become file names inside an artifact: no separators, no leading dot, no "..".
SAFE_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")

#: Item details that say how long or where, not what: left out of an artifact's content digest.
VOLATILE_DETAILS = frozenset({"seconds", "traceback"})

ItemStatus = Literal["done", "failed"]
ArtifactStatus = Literal["complete", "incomplete", "failed"]


def utc_now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def resolve_store_root(root: Path | str | None = None) -> Path:
    """The store root: the given one, else ``$DEFLOW_STORE``, else ./artifacts."""
    if root is None:
        root = os.environ.get(STORE_ENV) or DEFAULT_STORE
    return Path(root)


class DiskFullError(PipelineError):
    """No space left where a file is written: say where, and that a re-run after freeing space resumes."""

    def __init__(self, path: Path, detail: str = "") -> None:
        super().__init__(f"no space left on the device of {Path(path).parent} while writing {path}{detail}; "
                         "free some space and run the same command again (finished items are kept)")


#: Room kept free beyond a writer's estimate (metadata, the manifest, other processes).
FREE_SPACE_MARGIN_BYTES = 16 << 20


def require_free_space(path: Path, needed_bytes: int) -> None:
    """Refuse to start writing ``path`` unless its filesystem has ``needed_bytes`` free.

    For writers that cannot fail cleanly on a full disk (HDF5 may crash the process): check before.
    """
    folder = Path(path).parent
    while not folder.exists():
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    if free < needed_bytes:
        raise DiskFullError(path, f" ({free / 2**20:.1f} MiB free, about {needed_bytes / 2**20:.1f} MiB needed)")


def _remove_quietly(path: Path) -> None:
    # Best effort, on the way out of an error: a failure to clean up (a read-only store) must not hide
    # the error that got us here. What is left is a temporary no stage trusts; the item's next run removes it.
    with contextlib.suppress(OSError):
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(final_path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``final_path``; on success fsync it and rename it into place.

    On any error the temporary file is removed and ``final_path`` is left as it was; a full disk is a
    :class:`DiskFullError` that names the file.
    """
    tmp_path = final_path.with_name(f".{final_path.name}{TMP_MARKER}{uuid.uuid4().hex[:8]}")
    try:
        final_path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp_path
        with open(tmp_path, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp_path, final_path)
    except OSError as error:
        _raise_clearly(error, final_path)
        raise
    finally:
        _remove_quietly(tmp_path)


@contextlib.contextmanager
def atomic_dir(final_dir: Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``final_dir``; on success it replaces ``final_dir`` whole."""
    tmp_dir = final_dir.with_name(f".{final_dir.name}{TMP_MARKER}{uuid.uuid4().hex[:8]}")
    try:
        final_dir.parent.mkdir(parents=True, exist_ok=True)
        yield tmp_dir
        if final_dir.exists():
            shutil.rmtree(final_dir)
        os.replace(tmp_dir, final_dir)
    except OSError as error:
        _raise_clearly(error, final_dir)
        raise
    finally:
        _remove_quietly(tmp_dir)


def _raise_clearly(error: OSError, path: Path) -> None:
    """A full disk or a store that cannot be written is the user's to fix: one line that names the file."""
    if error.errno == errno.ENOSPC:
        raise DiskFullError(path) from None
    if error.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        raise PipelineError(f"{path}: cannot be written ({error.strerror}): this store is read-only here; run where "
                            "it can be written, or use another --store") from None


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinite float as None: strict JSON (browsers, jq) has no NaN."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    return value


def json_text(value: Any, indent: int | None = 2) -> str:
    """Strict JSON with sorted keys (NaN and inf as null)."""
    return json.dumps(json_safe(value), indent=indent, sort_keys=True, allow_nan=False)


def write_json(path: Path, value: Any) -> None:
    atomic_write_text(path, json_text(value) + "\n")


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@functools.lru_cache(maxsize=4096)
def _sha256_of(path: str, size_bytes: int, mtime_ns: int) -> str:
    """A file's hash, hashed once per process for one (size, modification time)."""
    return file_sha256(Path(path))


@dataclass(frozen=True)
class ArtifactSpec:
    """What identifies an artifact: stage, config, inputs and the schema version of what it writes."""

    stage: str
    config: dict[str, Any]
    inputs: dict[str, Any]
    schema_version: int

    @property
    def artifact_id(self) -> str:
        return content_hash(
            {
                "stage": self.stage,
                "config": self.config,
                "inputs": self.inputs,
                "schema_version": self.schema_version,
            }
        )


# -- the records on disk: items/<item>.json and manifest.json ----------------------------------------------


@dataclass(frozen=True)
class FileEntry:
    """A file of an artifact, relative to its folder, with the size, SHA-256 and modification time it had
    when recorded."""

    path: str
    size_bytes: int
    sha256: str
    mtime_ns: int | None = None  # None: recorded by a version that kept no time (always re-hashed)

    def to_json(self) -> dict[str, Any]:
        value: dict[str, Any] = {"path": self.path, "size_bytes": self.size_bytes, "sha256": self.sha256}
        if self.mtime_ns is not None:
            value["mtime_ns"] = self.mtime_ns
        return value

    @classmethod
    def from_json(cls, value: Any) -> FileEntry:
        mtime = value.get("mtime_ns")
        return cls(path=str(value["path"]), size_bytes=int(value["size_bytes"]), sha256=str(value["sha256"]),
                   mtime_ns=int(mtime) if mtime is not None else None)

    def problem(self, root: Path, rehash: bool = False) -> str | None:
        """Why the file at ``root/path`` is not the one recorded, or None if it is.

        Cheap when nothing changed: the size and modification time are compared, and only a file whose time
        differs (changed in place, copied, touched) is hashed again (``rehash``: always, for silent bit rot).
        """
        path = root / self.path
        try:
            stat = path.stat()
        except FileNotFoundError:
            return f"{path}: missing"
        if not path.is_file():
            return f"{path}: not a file"
        if stat.st_size != self.size_bytes:
            return f"{path}: {stat.st_size} bytes, {self.size_bytes} recorded: changed since it was written"
        if rehash or stat.st_mtime_ns != self.mtime_ns:
            digest = file_sha256(path) if rehash else _sha256_of(str(path), stat.st_size, stat.st_mtime_ns)
            if digest != self.sha256:
                return f"{path}: content changed since it was written (SHA-256 {digest[:12]}…, {self.sha256[:12]}… recorded)"
        return None

    def is_present(self, root: Path) -> bool:
        """There as recorded (see :meth:`problem`)."""
        return self.problem(root) is None


@dataclass(frozen=True)
class ItemRecord:
    """``items/<item>.json``: one item's outcome, written by the process that did it."""

    item: str
    status: ItemStatus
    error: str | None = None
    files: tuple[FileEntry, ...] = ()
    details: Mapping[str, Any] = field(default_factory=dict)
    finished: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"item": self.item, "status": self.status, "error": self.error,
                "files": [entry.to_json() for entry in self.files], "details": dict(self.details), "finished": self.finished}

    @classmethod
    def from_json(cls, value: Any) -> ItemRecord:
        """Raises KeyError, TypeError or ValueError for a record that is not one."""
        status = value["status"]
        if status not in ("done", "failed"):
            raise ValueError(f"status {status!r}")
        return cls(item=str(value["item"]), status=status, error=value.get("error"),
                   files=tuple(FileEntry.from_json(entry) for entry in value.get("files", [])),
                   details=dict(value.get("details") or {}), finished=str(value.get("finished", "")))


@dataclass(frozen=True)
class ItemState:
    """An item as the manifest sums it up: done (with its details), failed (with its error) or missing."""

    status: Literal["done", "failed", "missing"]
    details: Mapping[str, Any] = field(default_factory=dict)
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        if self.status == "done":
            return {"status": "done", "details": dict(self.details)}
        if self.status == "failed":
            return {"status": "failed", "error": self.error}
        return {"status": "missing"}

    @classmethod
    def from_json(cls, value: Any) -> ItemState:
        return cls(status=value["status"], details=dict(value.get("details") or {}), error=value.get("error"))


@dataclass(frozen=True)
class Manifest:
    """``manifest.json``: what made an artifact and what it holds, rebuilt from the item records."""

    stage: str
    id: str
    schema_version: int
    config: Mapping[str, Any]
    inputs: Mapping[str, Any]
    code_version: Mapping[str, Any]
    created: str
    updated: str
    status: ArtifactStatus
    items: Mapping[str, ItemState]
    files: tuple[FileEntry, ...]
    stage_files: tuple[FileEntry, ...]
    size_bytes: int
    manifest_schema_version: int = MANIFEST_SCHEMA_VERSION

    def items_with(self, status: str) -> list[str]:
        return [item for item, state in self.items.items() if state.status == status]

    def content_digest(self) -> str:
        """What the artifact holds, as one hash: its done items and what their records say of them (pairs,
        counts), without times. A consumer's id includes it, so changed data gives a new downstream artifact;
        it does not depend on the code version, so a new commit alone does not."""
        done = {item: {key: value for key, value in state.details.items() if key not in VOLATILE_DETAILS}
                for item, state in self.items.items() if state.status == "done"}
        return content_hash({"id": self.id, "items": done}, length=16)

    def has_stage_file(self, path: str) -> bool:
        return any(entry.path == path for entry in self.stage_files)

    def to_json(self) -> dict[str, Any]:
        return {
            "manifest_schema_version": self.manifest_schema_version,
            "stage": self.stage,
            "id": self.id,
            "schema_version": self.schema_version,
            "config": dict(self.config),
            "inputs": dict(self.inputs),
            "code_version": dict(self.code_version),
            "created": self.created,
            "updated": self.updated,
            "status": self.status,
            "items": {item: state.to_json() for item, state in self.items.items()},
            "files": [entry.to_json() for entry in self.files],
            "stage_files": [entry.to_json() for entry in self.stage_files],
            "size_bytes": self.size_bytes,
        }

    @classmethod
    def from_json(cls, value: Any) -> Manifest:
        """Raises KeyError, TypeError or ValueError for a document that is not a manifest."""
        return cls(
            stage=str(value["stage"]), id=str(value["id"]), schema_version=int(value["schema_version"]),
            config=dict(value.get("config") or {}), inputs=dict(value.get("inputs") or {}),
            code_version=dict(value.get("code_version") or {}), created=str(value.get("created", "")),
            updated=str(value.get("updated", "")), status=value["status"],
            items={str(k): ItemState.from_json(v) for k, v in (value.get("items") or {}).items()},
            files=tuple(FileEntry.from_json(e) for e in value.get("files", [])),
            stage_files=tuple(FileEntry.from_json(e) for e in value.get("stage_files", [])),
            size_bytes=int(value.get("size_bytes", 0)),
            manifest_schema_version=int(value.get("manifest_schema_version", MANIFEST_SCHEMA_VERSION)),
        )


@dataclass(frozen=True)
class InputArtifact:
    """An artifact a stage reads, as found when the stage started: where it is and what its manifest said."""

    path: Path
    manifest: Manifest

    @property
    def id(self) -> str:
        return self.path.name

    @property
    def digest(self) -> str:
        return self.manifest.content_digest()

    def damaged_files(self) -> list[str]:
        """The recorded files that are not as recorded (cheap: sizes and times, hashes where a time differs)."""
        return [problem for entry in self.manifest.files if (problem := entry.problem(self.path))]


def read_manifest_file(path: Path) -> Manifest:
    """The manifest at ``path``; a clear error if it is missing or not a manifest."""
    try:
        return Manifest.from_json(json.loads(Path(path).read_text()))
    except FileNotFoundError:
        raise PipelineError(f"{path}: no manifest (not an artifact of this store)") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise PipelineError(f"{path}: unreadable manifest ({type(error).__name__}: {error})") from None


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
        """``items/<item>.json``; an item whose name is no safe file name is filed under a hash of it."""
        if SAFE_NAME_PATTERN.fullmatch(item):
            return self.path / "items" / f"{item}.json"
        return self.path / "items" / f"_unsafe-{hashlib.sha256(item.encode()).hexdigest()[:16]}.json"

    # -- items -------------------------------------------------------------------------------------------

    def read_item(self, item: str) -> ItemRecord | None:
        return _read_record(self.item_record_path(item))

    def item_is_done(self, item: str) -> bool:
        """Done means: recorded done, and every file it recorded is there as recorded (size, else hash)."""
        record = self.read_item(item)
        return record is not None and record.status == "done" and all(entry.is_present(self.path) for entry in record.files)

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

    def write_item(
        self,
        item: str,
        status: ItemStatus,
        *,
        files: list[Path] | tuple[Path, ...] = (),
        error: str | None = None,
        details: Mapping[str, Any] | None = None,
    ) -> ItemRecord:
        """Record an item's outcome; ``files`` (absolute, inside the artifact) must already be in place."""
        record = ItemRecord(item=item, status=status, error=error, files=tuple(self._file_entry(path) for path in files),
                            details=dict(details or {}), finished=utc_now())
        write_json(self.item_record_path(item), record.to_json())
        return record

    def _file_entry(self, path: Path) -> FileEntry:
        stat = path.stat()
        return FileEntry(path=path.relative_to(self.path).as_posix(), size_bytes=stat.st_size,
                         sha256=_sha256_of(str(path), stat.st_size, stat.st_mtime_ns), mtime_ns=stat.st_mtime_ns)

    def item_records(self) -> dict[str, ItemRecord]:
        records = {}
        items_dir = self.path / "items"
        if items_dir.is_dir():
            for path in sorted(items_dir.glob("*.json")):
                record = _read_record(path)
                if record is not None:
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
        """Rebuild manifest.json from the item records. Call under :meth:`lock`.

        ``extra_files`` are the stage's own files beside the items (an index, a report); None keeps the
        previous ones (``stage_entries``: these records of them, as they are). ``write=False`` only returns it (for a process that
        reads an artifact another process records). ``finalized=False``: the stage's own files could not be
        written, so the artifact is not complete even when every item is done.
        """
        try:
            previous = self.read_manifest()
        except PipelineError:  # a damaged summary: rebuilt from the records, which are the truth
            previous = None
        records = self.item_records()
        items: dict[str, ItemState] = {}
        for item in expected_items:
            record = records.get(item)
            if record is None or (record.status == "done" and not all(e.is_present(self.path) for e in record.files)):
                items[item] = ItemState("missing")
            elif record.status == "done":
                items[item] = ItemState("done", details=record.details)
            else:
                items[item] = ItemState("failed", error=record.error)
        statuses = {state.status for state in items.values()}
        status: ArtifactStatus = "failed" if "failed" in statuses else ("incomplete" if "missing" in statuses else "complete")
        if status == "complete" and not finalized:
            status = "incomplete"
        files = [entry for item, state in items.items() if state.status == "done" for entry in records[item].files]
        if stage_entries is not None:
            stage_files = list(stage_entries)
        elif extra_files is None:
            # Kept even when one went missing (a report deleted by hand): then the artifact is not complete,
            # and its stage's next run writes the file again.
            stage_files = list(previous.stage_files) if previous else []
        else:
            stage_files = [self._file_entry(path) for path in extra_files]
        if status == "complete" and any(entry.problem(self.path) for entry in stage_files):
            status = "incomplete"
        files.extend(stage_files)
        manifest = Manifest(
            stage=self.spec.stage,
            id=self.id,
            schema_version=self.spec.schema_version,
            config=self.spec.config,
            inputs=self.spec.inputs,
            code_version=code_version(),
            created=previous.created if previous else utc_now(),
            updated=utc_now(),
            status=status,
            items=items,
            files=tuple(sorted(files, key=lambda entry: entry.path)),
            stage_files=tuple(stage_files),
            size_bytes=sum(entry.size_bytes for entry in files),
        )
        if not write:
            return manifest
        if previous is not None and _content(previous) == _content(manifest):
            return previous  # nothing changed: nothing written (a finished artifact needs no write access)
        write_json(self.manifest_path, manifest.to_json())
        return manifest

    def verify(self, expected_items: Sequence[str] | None = None) -> VerifyReport:
        """Hash every recorded file again (silent bit rot, edits that kept size and time); say what is bad.

        A done item with a bad file is recorded failed, so that the next run of its stage redoes it; a stage
        file (index, report, submission) that is bad is dropped from the manifest, so the next run writes it
        again. Call under :meth:`lock`.
        """
        problems: list[str] = []
        hashed = 0
        for item, record in self.item_records().items():
            if record.status != "done":
                continue
            hashed += sum(entry.size_bytes for entry in record.files)
            bad = [problem for entry in record.files if (problem := entry.problem(self.path, rehash=True))]
            if bad:
                problems += bad
                self.write_item(item, "failed", error=f"verify found {len(bad)} damaged file(s), first {bad[0]}; "
                                                      "the next run of the stage redoes this item", details={"damaged": bad})
        try:
            manifest = self.read_manifest()
        except PipelineError as error:
            manifest, problems = None, [*problems, str(error)]
        if manifest is not None:
            hashed += sum(entry.size_bytes for entry in manifest.stage_files)
            checked = [(entry, entry.problem(self.path, rehash=True)) for entry in manifest.stage_files]
            problems += [problem for _, problem in checked if problem]
            items = list(expected_items) if expected_items is not None else list(manifest.items)
            # A bad stage file keeps its record without a time, so every later check hashes it and finds it bad:
            # the artifact is incomplete until its stage writes the file again.
            entries = [dataclasses.replace(entry, mtime_ns=None) if problem else entry for entry, problem in checked]
            self.update_manifest(items, stage_entries=entries)
        return VerifyReport(self.path, tuple(problems), hashed)

    def stage_files_intact(self) -> bool:
        """Whether every stage file the manifest lists is still there as recorded (a report deleted by hand is not)."""
        try:
            manifest = self.read_manifest()
        except PipelineError:
            return False
        return manifest is not None and all(entry.problem(self.path) is None for entry in manifest.stage_files)

    def remove_stage_temporaries(self) -> int:
        """Delete the temporaries of stage files (``.<name>.tmp-*`` in the artifact's folder) a killed run left.

        Call under :meth:`lock`: stage files are written under it, so none of these is being written now.
        """
        removed = 0
        for path in self.path.glob(f".*{TMP_MARKER}*"):
            _remove_quietly(path)
            removed += 1
        return removed

    def remove_temporaries(self, final_paths: list[Path]) -> int:
        """Delete the temporaries a killed run left for these final paths; return how many.

        Only an item's own paths are cleaned, by the process that is about to redo that item, so a
        cluster shard never deletes the file another shard is writing.
        """
        removed = 0
        for final_path in final_paths:
            for path in final_path.parent.glob(f".{final_path.name}{TMP_MARKER}*"):
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink(missing_ok=True)
                removed += 1
        return removed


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


def stage_artifact(source: Path, staging_root: Path) -> Path:
    """Copy a complete artifact to ``staging_root/<stage>/<id>/`` (node-local disk) once; return the copy.

    Shared cluster filesystems are slow for many small random reads; a training job reads its data from a
    node-local copy instead. Processes of one node share the copy: the first makes it under a lock, the
    others wait and reuse it; a copy whose files do not match the source's manifest is made again.
    """
    source = Path(source)
    manifest_text = (source / "manifest.json").read_text()
    manifest = read_manifest_file(source / "manifest.json")
    if manifest.status != "complete":
        raise PipelineError(f"{source}: only a complete artifact can be staged (it is {manifest.status})")
    destination = Path(staging_root) / source.parent.name / source.name
    destination.parent.mkdir(parents=True, exist_ok=True)

    def matches() -> bool:
        if not (destination / "manifest.json").is_file() or (destination / "manifest.json").read_text() != manifest_text:
            return False
        return all(entry.is_present(destination) for entry in manifest.files)

    with open(destination.parent / f".{source.name}.lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        if not matches():
            with atomic_dir(destination) as tmp:
                for entry in manifest.files:
                    (tmp / entry.path).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(source / entry.path, tmp / entry.path)
                (tmp / "manifest.json").write_text(manifest_text)
    return destination


@dataclass(frozen=True)
class ArtifactSummary:
    stage: str
    id: str
    status: str
    size_bytes: int
    created: str
    description: str
    path: Path


class Store:
    """A folder of artifacts, ``<root>/<stage>/<id>/``."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = resolve_store_root(root)

    def open(self, spec: ArtifactSpec) -> Artifact:
        path = self.root / spec.stage / spec.artifact_id
        if not path.is_dir():
            try:
                path.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise PipelineError(f"{path}: cannot create the {spec.stage} artifact ({error.strerror}); "
                                    "this store is not writable here: run where it is, or use another --store") from None
        return Artifact(path, spec)

    def find(self, stage: str, artifact_id: str) -> Path:
        path = self.root / stage / artifact_id
        if not (path / "manifest.json").is_file():
            raise ConfigError(f"{path}: no {stage} artifact with id {artifact_id} in store {self.root}")
        return path

    def existing(self, path: Path) -> Artifact:
        """The artifact at ``path`` (``<store>/<stage>/<id>/``), from its manifest."""
        manifest = read_manifest_file(path / "manifest.json")
        spec = ArtifactSpec(manifest.stage, dict(manifest.config), dict(manifest.inputs), manifest.schema_version)
        if spec.artifact_id != path.name:
            raise PipelineError(f"{path}: its manifest describes artifact {spec.artifact_id}, not {path.name}")
        return Artifact(path, spec)

    def manifest(self, stage: str, artifact_id: str) -> Manifest | None:
        """The manifest of ``<stage>/<id>``, or None if there is no such artifact."""
        path = self.root / stage / artifact_id / "manifest.json"
        return read_manifest_file(path) if path.is_file() else None

    def list(self) -> list[ArtifactSummary]:
        summaries = []
        if not self.root.is_dir():
            return summaries
        for manifest_path in sorted(self.root.glob("*/*/manifest.json")):
            try:
                manifest = read_manifest_file(manifest_path)
            except PipelineError:
                summaries.append(
                    ArtifactSummary(
                        manifest_path.parent.parent.name, manifest_path.parent.name, "unreadable", 0, "", "",
                        manifest_path.parent,
                    )
                )
                continue
            inputs = manifest.inputs
            dataset = inputs.get("dataset") or {}
            description = "/".join(str(dataset[key]) for key in ("name", "split") if key in dataset)
            if not description and inputs.get("train"):
                description = f"train={inputs['train']} val={inputs.get('val')}"
            summaries.append(
                ArtifactSummary(
                    stage=manifest.stage,
                    id=manifest.id,
                    status=manifest.status,
                    size_bytes=manifest.size_bytes,
                    created=manifest.created,
                    description=description,
                    path=manifest_path.parent,
                )
            )
        return summaries


__all__ = [
    "Artifact",
    "ArtifactSpec",
    "ArtifactSummary",
    "FileEntry",
    "InputArtifact",
    "ItemRecord",
    "ItemState",
    "Manifest",
    "Store",
    "atomic_path",
    "canonical_json",
    "write_json",
]
