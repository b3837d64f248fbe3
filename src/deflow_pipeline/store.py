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
import datetime as dt
import fcntl
import hashlib
import json
import os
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

ItemStatus = Literal["done", "failed"]
ArtifactStatus = Literal["complete", "incomplete", "failed"]


def utc_now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def resolve_store_root(root: Path | str | None = None) -> Path:
    """The store root: the given one, else ``$DEFLOW_STORE``, else ./artifacts."""
    if root is None:
        root = os.environ.get(STORE_ENV) or DEFAULT_STORE
    return Path(root)


@contextlib.contextmanager
def atomic_path(final_path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``final_path``; on success fsync it and rename it into place.

    On any error the temporary file is removed and ``final_path`` is left as it was.
    """
    final_path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = final_path.with_name(f".{final_path.name}{TMP_MARKER}{uuid.uuid4().hex[:8]}")
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp_path, final_path)
    finally:
        tmp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(final_dir: Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``final_dir``; on success it replaces ``final_dir`` whole."""
    final_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = final_dir.with_name(f".{final_dir.name}{TMP_MARKER}{uuid.uuid4().hex[:8]}")
    try:
        yield tmp_dir
        if final_dir.exists():
            shutil.rmtree(final_dir)
        os.replace(tmp_dir, final_dir)
    finally:
        if tmp_dir.exists():
            shutil.rmtree(tmp_dir)


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: Path, value: Any) -> None:
    atomic_write_text(path, json.dumps(value, indent=2, sort_keys=True) + "\n")


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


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
    """A file of an artifact, relative to its folder, with the size and SHA-256 it had when recorded."""

    path: str
    size_bytes: int
    sha256: str

    def to_json(self) -> dict[str, Any]:
        return {"path": self.path, "size_bytes": self.size_bytes, "sha256": self.sha256}

    @classmethod
    def from_json(cls, value: Any) -> FileEntry:
        return cls(path=str(value["path"]), size_bytes=int(value["size_bytes"]), sha256=str(value["sha256"]))

    def is_present(self, root: Path) -> bool:
        """There, with its recorded size (hashing every file on every check would cost a re-read of the artifact)."""
        path = root / self.path
        return path.is_file() and path.stat().st_size == self.size_bytes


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


def read_manifest_file(path: Path) -> Manifest:
    """The manifest at ``path``; a clear error if it is missing or not a manifest."""
    try:
        return Manifest.from_json(json.loads(Path(path).read_text()))
    except FileNotFoundError:
        raise PipelineError(f"{path}: no manifest (not an artifact of this store)") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        raise PipelineError(f"{path}: unreadable manifest ({type(error).__name__}: {error})") from None


class Artifact:
    """One stage output folder. Create with :meth:`Store.open`."""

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
        """Done means: recorded done, and every file it recorded is there with its recorded size."""
        record = self.read_item(item)
        return record is not None and record.status == "done" and all(entry.is_present(self.path) for entry in record.files)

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
        return FileEntry(path=path.relative_to(self.path).as_posix(), size_bytes=path.stat().st_size, sha256=file_sha256(path))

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
        """An exclusive lock on the artifact, for the read-modify-write of its manifest."""
        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.path / ".lock", "w") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def update_manifest(
        self, expected_items: Sequence[str], extra_files: Sequence[Path] | None = None, write: bool = True
    ) -> Manifest:
        """Rebuild manifest.json from the item records. Call under :meth:`lock`.

        ``extra_files`` are the stage's own files beside the items (an index, a report); None keeps the
        previous ones that are still there with their recorded size. ``write=False`` only returns it (for a
        process that reads an artifact another process records).
        """
        previous = self.read_manifest()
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
        files = [entry for item, state in items.items() if state.status == "done" for entry in records[item].files]
        if extra_files is None:
            stage_files = [entry for entry in (previous.stage_files if previous else ()) if entry.is_present(self.path)]
        else:
            stage_files = [self._file_entry(path) for path in extra_files]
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
        if write:
            write_json(self.manifest_path, manifest.to_json())
        return manifest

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
        path.mkdir(parents=True, exist_ok=True)
        return Artifact(path, spec)

    def find(self, stage: str, artifact_id: str) -> Path:
        path = self.root / stage / artifact_id
        if not (path / "manifest.json").is_file():
            raise ConfigError(f"{path}: no {stage} artifact with id {artifact_id} in store {self.root}")
        return path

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
    "ItemRecord",
    "ItemState",
    "Manifest",
    "Store",
    "atomic_path",
    "canonical_json",
    "write_json",
]
