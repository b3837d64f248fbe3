"""The records on disk: an artifact's identity (ArtifactSpec), ``items/<item>.json`` (ItemRecord) and
``manifest.json`` (Manifest, rebuilt from the records), each a frozen dataclass read and written here."""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat as statmod
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from deflow_pipeline.config import content_hash
from deflow_pipeline.errors import PipelineError
from deflow_pipeline.store.files import _sha256_of, file_sha256

MANIFEST_SCHEMA_VERSION = 1
#: Names that may become file names inside an artifact: no separators, no leading dot, no "..".
SAFE_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")

#: Item details that say how long or where, not what: left out of an artifact's content digest, as is every
#: detail named ``*_s`` (a duration: pseudolabel's ``dufomap_s``, ``cluster_s``), so that no time enters an id.
VOLATILE_DETAILS = frozenset({"seconds", "traceback"})


def is_volatile_detail(key: str) -> bool:
    return key in VOLATILE_DETAILS or key.endswith("_s")

class ItemStatus(StrEnum):
    """An item's outcome: a record says ``done`` or ``failed``; the manifest also sums up ``missing`` (no record, or
    a done record whose files are not there)."""

    DONE = "done"
    FAILED = "failed"
    MISSING = "missing"


class ArtifactStatus(StrEnum):
    """An artifact as its manifest sums it up: every item done and the stage's files written, some item not done
    yet, or some item failed."""

    COMPLETE = "complete"
    INCOMPLETE = "incomplete"
    FAILED = "failed"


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


def file_entry(path: Path, root: Path) -> FileEntry:
    """The record of the file ``path`` as it is now, named relative to ``root``."""
    stat = path.stat()
    return FileEntry(path=path.relative_to(root).as_posix(), size_bytes=stat.st_size,
                     sha256=_sha256_of(str(path), stat.st_size, stat.st_mtime_ns), mtime_ns=stat.st_mtime_ns)


def item_record_file(artifact_path: Path, item: str) -> Path:
    """``items/<item>.json``; an item whose name is no safe file name is filed under a hash of it."""
    if SAFE_NAME_PATTERN.fullmatch(item):
        return artifact_path / "items" / f"{item}.json"
    return artifact_path / "items" / f"_unsafe-{hashlib.sha256(item.encode()).hexdigest()[:16]}.json"


def link_problem(link: Path) -> str:
    """What is wrong with a symbolic link inside an artifact (a file trusted there, a folder written through)."""
    try:
        target = os.readlink(link)
    except OSError:
        target = "?"
    return (f"{link}: a symbolic link (to {target}): an artifact's files are never followed out of it; "
            "remove the link, and the stage's next run writes the file in its place")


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

    def problem(self, root: Path, rehash: bool = False, follow_links: bool = False) -> str | None:
        """Why the file at ``root/path`` is not the one recorded, or None: size and time compared, a file whose time differs
        hashed again (``rehash``: always). A symbolic link on the way is a problem; ``follow_links`` for raw data."""
        path = root / self.path
        problem, stat = self._stat(path, follow_links)
        if stat is None:
            return problem
        if rehash or stat.st_mtime_ns != self.mtime_ns:
            digest = file_sha256(path) if rehash else _sha256_of(str(path), stat.st_size, stat.st_mtime_ns)
            if digest != self.sha256:
                return f"{path}: content changed since it was written (SHA-256 {digest[:12]}…, {self.sha256[:12]}… recorded)"
        return None

    def size_problem(self, root: Path) -> str | None:
        """Why the file is plainly not the one recorded (missing, not a file, another size), or None: what a
        listing of the whole store can afford to check (no file is read)."""
        return self._stat(root / self.path)[0]

    def _stat(self, path: Path, follow_links: bool = False) -> tuple[str | None, os.stat_result | None]:
        """(the plain problem, None) or (None, the file's stat)."""
        try:
            stat = os.stat(path) if follow_links else os.lstat(path)  # one call: lstat says a link as what it is
        except FileNotFoundError:
            return f"{path}: missing", None
        if not follow_links and (link := self._link_on_the_way(path, stat)) is not None:
            return link_problem(link), None
        if not statmod.S_ISREG(stat.st_mode):
            return f"{path}: not a file", None
        if stat.st_size != self.size_bytes:
            return f"{path}: {stat.st_size} bytes, {self.size_bytes} recorded: changed since it was written", None
        return None, stat

    def _link_on_the_way(self, path: Path, lstat: os.stat_result) -> Path | None:
        """The file itself if it is a symbolic link, else the first folder between the artifact and it that is one
        (strings and one lstat a folder: this runs for every file of every listing)."""
        if statmod.S_ISLNK(lstat.st_mode):
            return path
        text = str(path)
        root = text[: len(text) - len(self.path)]
        folders = self.path.split("/")[:-1]
        for depth in range(1, len(folders) + 1):
            folder = root + "/".join(folders[:depth])
            if os.path.islink(folder):
                return Path(folder)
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
        status = ItemStatus(value["status"])  # ValueError for a word that is none
        if status is ItemStatus.MISSING:
            raise ValueError(f"status {status!r}")
        return cls(item=str(value["item"]), status=status, error=value.get("error"),
                   files=tuple(FileEntry.from_json(entry) for entry in value.get("files", [])),
                   details=dict(value.get("details") or {}), finished=str(value.get("finished", "")))


@dataclass(frozen=True)
class ItemState:
    """An item as the manifest sums it up: done (with its details), failed (with its error) or missing."""

    status: ItemStatus
    details: Mapping[str, Any] = field(default_factory=dict)
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        if self.status is ItemStatus.DONE:
            return {"status": ItemStatus.DONE.value, "details": dict(self.details)}
        if self.status is ItemStatus.FAILED:
            return {"status": ItemStatus.FAILED.value, "error": self.error}
        return {"status": ItemStatus.MISSING.value}

    @classmethod
    def from_json(cls, value: Any) -> ItemState:
        return cls(status=ItemStatus(value["status"]), details=dict(value.get("details") or {}), error=value.get("error"))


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

    def items_with(self, status: ItemStatus) -> list[str]:
        return [item for item, state in self.items.items() if state.status == status]

    def content_digest(self) -> str:
        """What the artifact holds, as one hash: its done items and what their records say of them (pairs,
        counts), without times. A consumer's id includes it, so changed data gives a new downstream artifact;
        it does not depend on the code version, so a new commit alone does not."""
        done = {item: {key: value for key, value in state.details.items() if not is_volatile_detail(key)}
                for item, state in self.items.items() if state.status is ItemStatus.DONE}
        return content_hash({"id": self.id, "items": done}, length=16)

    def plainly_damaged(self, root: Path) -> list[str]:
        """The recorded files under ``root`` that are missing or of another size, and the done items whose record is
        gone (no file is read: for listings)."""
        return ([problem for entry in self.files if (problem := entry.size_problem(root))]
                + [f"{item_record_file(root, item)}: missing, though manifest.json calls {item} done"
                   for item in self.unrecorded_done_items(root)])

    def unrecorded_done_items(self, root: Path) -> list[str]:
        """The items this summary calls done whose record file is not there (the records are the truth it sums up:
        deleted, or a folder copied without them). One stat each."""
        return [item for item, state in self.items.items()
                if state.status == ItemStatus.DONE and not item_record_file(root, item).is_file()]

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
            updated=str(value.get("updated", "")), status=ArtifactStatus(value["status"]),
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


def read_manifest_file(path: Path, rebuild: str | None = None) -> Manifest:
    """The manifest at ``path``; a clear error if it is missing or not a manifest, naming ``rebuild`` (the command
    that rebuilds it, when the caller knows it)."""
    try:
        return Manifest.from_json(json.loads(Path(path).read_text()))
    except FileNotFoundError:
        raise PipelineError(f"{path}: no manifest (not an artifact of this store)") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
        stage = Path(path).parent.parent.name  # <store>/<stage>/<id>/manifest.json
        command = f"run `{rebuild}`, which" if rebuild else f"`deflow-pipeline {stage}` with the settings that made it"
        raise PipelineError(f"{path}: unreadable manifest ({type(error).__name__}: {error}); it sums up the item records: "
                            f"{command} rebuilds it") from None


