"""The artifact store: versioned, content-addressed stage outputs that resume item by item.

``<store>/<stage>/<id>/`` holds ``manifest.json`` (what made it and what it holds), ``items/<item>.json`` (one
record per item: done with its files, or failed) and the stage's files. The id hashes the stage, its config, its
inputs' identity and its schema version. Item records are the truth, each written by the process that did the
item; the manifest is rebuilt from them under a lock. Every file is written under a temporary name and renamed
into place: a killed run leaves no file that looks finished.

    files.py     atomic writes, JSON, hashes
    records.py   the artifact's identity, item records and manifest
    artifact.py  one artifact's lifecycle
    (here)       the :class:`Store`, a folder of artifacts
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from deflow_pipeline.errors import ConfigError, PipelineError
from deflow_pipeline.store.artifact import Artifact, VerifyReport, stage_artifact, verify_artifact
from deflow_pipeline.store.files import (
    FREE_SPACE_MARGIN_BYTES,
    TMP_MARKER,
    DiskFullError,
    atomic_dir,
    atomic_path,
    atomic_write_text,
    file_sha256,
    json_safe,
    json_text,
    process_alive,
    remove_stage_temporaries,
    remove_stale_temporaries,
    remove_temporaries,
    require_free_space,
    symbolic_links,
    utc_now,
    write_json,
)
from deflow_pipeline.store.records import (
    MANIFEST_SCHEMA_VERSION,
    SAFE_NAME_PATTERN,
    VOLATILE_DETAILS,
    ArtifactSpec,
    ArtifactStatus,
    FileEntry,
    InputArtifact,
    ItemRecord,
    ItemState,
    ItemStatus,
    Manifest,
    file_entry,
    link_problem,
    read_manifest_file,
)

STORE_ENV = "DEFLOW_STORE"
DEFAULT_STORE = Path("artifacts")


def resolve_store_root(root: Path | str | None = None) -> Path:
    """The store root: the given one, else ``$DEFLOW_STORE``, else ./artifacts."""
    if root is None:
        root = os.environ.get(STORE_ENV) or DEFAULT_STORE
    path = Path(root)
    _require_short_enough(path)
    return path


#: Linux's limits on a path and on one of its names (bytes); artifacts add up to this many bytes below the root
#: (``<stage>/<id>/<folder>/.<log_id>.h5.tmp-<writer>``).
PATH_MAX_BYTES, NAME_MAX_BYTES, BELOW_ROOT_BYTES = 4096, 255, 256


def _require_short_enough(root: Path) -> None:
    """A store whose paths the file system refuses is one line now, not ``OSError: File name too long`` deep in a
    stage (or a store that works until the first log with a long id)."""
    too_long = [part for part in root.parts if len(os.fsencode(part)) > NAME_MAX_BYTES]
    if too_long:
        raise ConfigError(f"store {str(root)[:80]}…: its folder name {too_long[0][:40]}… is {len(os.fsencode(too_long[0])):,} bytes; "
                          f"a file system takes names of at most {NAME_MAX_BYTES}")
    length = len(os.fsencode(str(root.absolute())))
    if length + BELOW_ROOT_BYTES > PATH_MAX_BYTES:
        raise ConfigError(f"store {str(root)[:80]}…: its path is {length:,} bytes, and its artifacts' files add up to "
                          f"{BELOW_ROOT_BYTES} below it: past the {PATH_MAX_BYTES:,} a path may have; use a shorter --store")


@dataclass(frozen=True)
class ArtifactSummary:
    stage: str
    id: str
    status: str
    size_bytes: int
    created: str
    description: str
    path: Path
    name: str = ""  # the readable name its config.json gives it (a training's run, an infer's predictor)


def readable_name(artifact_path: Path) -> str:
    """A training's run name or an infer artifact's predictor (its config.json), an evaluation's name (its report.json's
    presentation); "" when it has none."""
    for file, keys in (("config.json", (("train", "name"), ("resolved", "predictor"))), ("report.json", (("presentation", "name"),))):
        try:
            value = json.loads((artifact_path / file).read_text())
            return next(str(value[group][key]) for group, key in keys if (value.get(group) or {}).get(key))
        except (OSError, ValueError, AttributeError, StopIteration):
            continue
    return ""


#: An artifact id (16 hex digits) or the start of one, 4 digits at least.
ID_PREFIX = re.compile(r"[0-9a-f]{4,16}")


def _require_id(text: str, what: str, root: Path) -> None:
    if not ID_PREFIX.fullmatch(str(text)):
        raise ConfigError(f"{what} id {str(text)[:80]!r}: not an artifact id (16 hex digits, or 4 or more of its first) of "
                          f"store {root}; a path names no artifact here")


def _one_of(found: Sequence[str], text: str, what: str, root: Path) -> None:
    if len(found) > 1:
        raise ConfigError(f"{what} id {text} is ambiguous in store {root}: {', '.join(found[:5])}{' …' if len(found) > 5 else ''}; "
                          "give more digits")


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
        links = symbolic_links(path)
        if links:  # a stage writes and deletes inside its artifact: through a link, that would be elsewhere
            more = f" (and {len(links) - 1} more)" if len(links) > 1 else ""
            raise PipelineError(f"{link_problem(links[0])}{more}; nothing was written")
        return Artifact(path, spec)

    def find(self, stage: str, artifact_id: str) -> Path:
        """The artifact of ``stage`` with this id, or with the one id that starts with it (4 hex digits or more, as
        git takes a commit's); an unknown or ambiguous prefix is a ConfigError naming the candidates. Anything else
        (a path: ``../../other/eval/<id>``) is refused: an id never leads out of this store."""
        _require_id(artifact_id, stage, self.root)
        path = self.root / stage / artifact_id
        if (path / "manifest.json").is_file():
            return path
        if (self.root / stage).is_dir():
            found = sorted(entry for entry in (self.root / stage).iterdir()
                           if entry.name.startswith(artifact_id) and (entry / "manifest.json").is_file())
            _one_of([entry.name for entry in found], artifact_id, stage, self.root)
            if found:
                return found[0]
        raise ConfigError(f"{path}: no {stage} artifact with id {artifact_id} in store {self.root}")

    def select(self, artifact_ids: Collection[str], stage: str | None = None) -> list[ArtifactSummary]:
        """The artifacts (of ``stage``, or any) the ids name, by :meth:`find`'s rule (an id, or its one artifact's first 4+
        digits); none given: all of them."""
        rows = [summary for summary in self.list() if stage is None or summary.stage == stage]
        if not artifact_ids:
            return rows
        what = stage or "artifact"
        chosen = []
        for text in artifact_ids:
            _require_id(text, what, self.root)
            found = [row for row in rows if row.path.name == text] or [row for row in rows if row.path.name.startswith(text)]
            _one_of([f"{row.stage} {row.path.name}" for row in found], text, what, self.root)
            if not found:
                raise ConfigError(f"no {f'{stage} ' if stage else ''}artifact with id {text} in store {self.root}")
            chosen += [row for row in found if row not in chosen]
        return chosen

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

    def _data_name(self, preprocess_id: Any, known: dict[str, str]) -> str:
        """A preprocess artifact as DATASET/SPLIT (its id's first 8 digits if it has gone); ``known``: those read."""
        if not isinstance(preprocess_id, str):
            return "-"
        if preprocess_id not in known:
            try:
                dataset = read_manifest_file(self.root / "preprocess" / preprocess_id / "manifest.json").inputs.get("dataset") or {}
                known[preprocess_id] = f"{dataset['name']}/{dataset['split']}"
            except (PipelineError, KeyError, TypeError):
                known[preprocess_id] = preprocess_id[:8]
        return known[preprocess_id]

    def list(self) -> list[ArtifactSummary]:
        summaries: list[ArtifactSummary] = []
        known: dict[str, str] = {}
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
                description = f"train={self._data_name(inputs['train'], known)} val={self._data_name(inputs.get('val'), known)}"
            elif not description and inputs.get("data"):  # infer, eval, pseudolabel: the split they read
                description = self._data_name(inputs["data"], known)
            damaged = manifest.status == ArtifactStatus.COMPLETE and bool(manifest.plainly_damaged(manifest_path.parent))
            summaries.append(ArtifactSummary(
                stage=manifest.stage, id=manifest.id, status="damaged" if damaged else manifest.status, size_bytes=manifest.size_bytes,
                created=manifest.created, description=description, path=manifest_path.parent,
                name=readable_name(manifest_path.parent)))
        return summaries


__all__ = [
    "Artifact", "ArtifactSpec", "ArtifactStatus", "ArtifactSummary", "DEFAULT_STORE", "DiskFullError",
    "FREE_SPACE_MARGIN_BYTES", "FileEntry", "InputArtifact", "ItemRecord", "ItemState", "ItemStatus",
    "MANIFEST_SCHEMA_VERSION", "Manifest", "SAFE_NAME_PATTERN", "STORE_ENV", "Store", "TMP_MARKER", "VOLATILE_DETAILS",
    "VerifyReport", "atomic_dir", "atomic_path", "atomic_write_text", "file_entry", "file_sha256", "json_safe", "json_text",
    "process_alive", "read_manifest_file", "readable_name", "remove_stage_temporaries", "remove_stale_temporaries",
    "remove_temporaries", "require_free_space", "resolve_store_root", "stage_artifact", "verify_artifact", "utc_now",
    "write_json"
]  # fmt: skip
