"""Declared datasets (``data_manifest.yaml``): where each lives, its splits and logs, and shards of a split.

Kinds: ``av2-sensor`` (``<root>/sensor/<split>/<log_id>/``, a relative root read against the manifest's folder);
``synthetic`` (logs ``deflow-pipeline synth`` makes from the entry's ``generator``, in the store's synth artifact);
``osf-h5`` (the authors' per-log files, ``<root>/<split>/<log_id>.h5``: a log's "folder" is its file). A dataset's
identity (what ids hash) is its name, kind, version, split, declared logs and a synthetic dataset's generator id,
never its root: the same data mounted elsewhere gives the same ids.
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from deflow_pipeline.config import StrictModel, format_validation_error, read_yaml_mapping
from deflow_pipeline.errors import ConfigError, PipelineError
from deflow_pipeline.store import SAFE_NAME_PATTERN, ArtifactSpec, ArtifactStatus, Store, read_manifest_file
from deflow_pipeline.synth.config import SYNTH_VERSION, SynthConfig

SYNTH_STAGE = "synth"

DEFAULT_DATA_MANIFEST = Path("data_manifest.yaml")
DATA_MANIFEST_ENV = "DEFLOW_DATA_MANIFEST"

#: Log ids become file names: ASCII letters, digits, '.', '_' and '-', not starting with '.', so none can escape
#: the output folder (``..``, ``/``) or hide in it.
LOG_ID_PATTERN = SAFE_NAME_PATTERN


class _DatasetEntry(StrictModel):

    kind: Literal["av2-sensor", "synthetic", "osf-h5"]
    root: str | None = None
    #: osf-h5 only: the frame of the files' points where a file does not say (their released data: up_lidar).
    points_frame: Literal["ego", "up_lidar"] | None = None
    #: osf-h5 only: an AV2 root (``<av2_root>/sensor/<split>/<log_id>/calibration/``) whose calibration gives the upper
    #: lidar's mounting, for up_lidar files that do not hold it (theirs): their points then move into the ego frame.
    av2_root: str | None = None
    version: str = "1"
    description: str = ""
    splits: list[str] | None = Field(None, min_length=1)
    #: Splits without annotations (AV2's test split): their pairs carry no flow labels.
    unlabelled_splits: list[str] = Field(default_factory=lambda: ["test"])
    #: Optional explicit log lists per split; otherwise every folder of the split is a log.
    logs: dict[str, list[str]] = Field(default_factory=dict)
    #: Synthetic datasets only: the generator's settings (splits are the keys of ``generator.logs``).
    generator: SynthConfig | None = None

    @model_validator(mode="after")
    def _kind_fields(self) -> _DatasetEntry:
        # Split names become folder names (raw data, the store's synth logs) as log ids do: none may escape them.
        named = [*(self.splits or ()), *self.unlabelled_splits, *self.logs, *(self.generator.logs if self.generator else ())]
        unsafe = sorted({split for split in named if not SAFE_NAME_PATTERN.fullmatch(split) or ".." in split})
        if unsafe:
            raise ValueError(f"split name(s) {', '.join(map(repr, unsafe))}: ASCII letters (a-z, A-Z), digits, '.', '_' and "
                             "'-' only, at most 128, not starting with '.' (a split is a folder)")
        if (self.points_frame is not None or self.av2_root is not None) and self.kind != "osf-h5":
            raise ValueError("'points_frame' and 'av2_root' are only for osf-h5 datasets (AV2 sweeps are in the ego frame)")
        if self.kind in ("av2-sensor", "osf-h5"):
            if self.root is None or self.splits is None:
                raise ValueError(f"an {self.kind} dataset needs 'root' and 'splits'")
            if self.generator is not None:
                raise ValueError("'generator' is only for synthetic datasets")
        else:
            if self.generator is None:
                raise ValueError("a synthetic dataset needs 'generator' settings")
            if self.root is not None:
                raise ValueError("a synthetic dataset has no 'root': it lives in the store (deflow-pipeline synth)")
            if self.splits is not None and sorted(self.splits) != sorted(self.generator.logs):
                raise ValueError("'splits' must match the keys of 'generator.logs'")
        return self


class _ManifestFile(StrictModel):

    schema_version: Literal[1] = 1
    datasets: dict[str, _DatasetEntry]


@dataclass(frozen=True)
class LogEntry:
    """One log of a split: its id and its folder (which may not exist or may not be a log)."""

    log_id: str
    log_dir: Path


@dataclass(frozen=True)
class Dataset:
    """A declared dataset. ``root`` is absolute (for synthetic data: the synth artifact in the store)."""

    name: str
    kind: str
    root: Path
    version: str
    splits: tuple[str, ...]
    unlabelled_splits: tuple[str, ...]
    declared_logs: dict[str, tuple[str, ...]]
    manifest_path: Path
    generator: SynthConfig | None = None
    points_frame: str | None = None  # osf-h5: declared for files that do not say
    av2_root: Path | None = None  # osf-h5: where the logs' calibration is, for files without the lidar's mounting

    def require_generator(self) -> SynthConfig:
        """A synthetic dataset's generator settings; for any other dataset, an error naming the manifest."""
        if self.generator is None:
            raise ConfigError(f"{self.manifest_path}: dataset '{self.name}' is {self.kind}, not synthetic")
        return self.generator

    @property
    def synth_spec(self) -> ArtifactSpec:
        """The synth artifact that holds this (synthetic) dataset's logs."""
        config = self.require_generator().model_dump(mode="json")
        if config["num_vegetation"] == 0:  # the key came later: datasets without vegetation keep their ids
            del config["num_vegetation"]
        return ArtifactSpec(
            stage=SYNTH_STAGE,
            config=config,
            inputs={"dataset": {"name": self.name, "version": self.version, "unlabelled": list(self.unlabelled_splits)}},
            schema_version=SYNTH_VERSION,
        )

    def split_dir(self, split: str) -> Path:
        self.check_split(split)
        return self.root / split if self.kind == "osf-h5" else self.root / "sensor" / split

    def check_split(self, split: str) -> None:
        if split not in self.splits:
            raise ConfigError(
                f"{self.manifest_path}: dataset '{self.name}' has no split '{split}' "
                f"(declared: {', '.join(self.splits)})"
            )

    def is_labelled(self, split: str) -> bool:
        return split not in self.unlabelled_splits

    def identity(self, split: str) -> dict[str, Any]:
        """What artifact ids hash for this dataset split: everything but the root."""
        self.check_split(split)
        # osf-h5 adds its declared frame and whether a calibration is declared (they change what the points mean), and
        # the import's version (2: up_lidar points moved into the ego frame by the lidar's mounting); the other kinds
        # keep their ids.
        declared = ({"points_frame": self.points_frame, "osf_import": 2} | ({"av2_calibration": True} if self.av2_root else {})
                    if self.kind == "osf-h5" else {})
        return {
            **declared,
            "name": self.name,
            "kind": self.kind,
            "version": self.version,
            "split": split,
            "labelled": self.is_labelled(split),
            "logs": list(self.declared_logs.get(split, ())) or None,
            "generator": self.synth_spec.artifact_id if self.generator is not None else None,
        }

    def list_logs(self, split: str) -> list[LogEntry]:
        """The split's logs, sorted by id: a declared list as given (a bad entry fails later, as that log's error), else
        every non-hidden folder of the split (of an osf-h5 split, every ``<log_id>.h5``)."""
        split_dir = self.split_dir(split)
        if not split_dir.is_dir():
            raise ConfigError(
                f"{self.manifest_path}: dataset '{self.name}' split '{split}': folder {split_dir} does not exist"
            )
        declared = self.declared_logs.get(split)
        if self.kind == "osf-h5":
            names = sorted(set(declared)) if declared else sorted(
                entry.name[: -len(".h5")] for entry in os.scandir(split_dir)
                if entry.is_file() and entry.name.endswith(".h5") and not entry.name.startswith("."))
            if not names:
                raise ConfigError(f"{self.manifest_path}: dataset '{self.name}' split '{split}': folder {split_dir} holds no "
                                  "<log_id>.h5 file: nothing to import; is the root right?")
            return [LogEntry(log_id=name, log_dir=split_dir / f"{name}.h5") for name in names]
        if declared:
            names = sorted(set(declared))
        else:
            names = sorted(
                entry.name
                for entry in os.scandir(split_dir)
                if entry.is_dir() and not entry.name.startswith(".")
            )
        if not names:  # "complete (0/0 logs)" would pass an empty split off as done
            raise ConfigError(f"{self.manifest_path}: dataset '{self.name}' split '{split}': folder {split_dir} holds no log "
                              "(a folder per log, named by its id): nothing to preprocess; is the root right?")
        return [LogEntry(log_id=name, log_dir=split_dir / name) for name in names]


def resolve_manifest_path(path: Path | str | None) -> Path:
    """The data manifest to use: the given path, else ``$DEFLOW_DATA_MANIFEST``, else ./data_manifest.yaml."""
    if path is None:
        path = os.environ.get(DATA_MANIFEST_ENV) or DEFAULT_DATA_MANIFEST
    return Path(path)


def load_datasets(path: Path | str | None = None, store: Store | None = None) -> dict[str, Dataset]:
    """Read and validate a data manifest; synthetic roots are resolved in ``store`` (default: Store())."""
    manifest_path = resolve_manifest_path(path).resolve()
    if not manifest_path.is_file():
        raise ConfigError(f"{manifest_path}: data manifest not found (set --data-manifest or ${DATA_MANIFEST_ENV})")
    document = read_yaml_mapping(manifest_path)
    try:
        parsed = _ManifestFile.model_validate(document)
    except ValidationError as error:
        raise ConfigError(format_validation_error(error, str(manifest_path))) from None
    store = store or Store()
    datasets = {}
    for name, entry in parsed.datasets.items():
        splits = tuple(entry.splits or (entry.generator.logs if entry.generator else ()))
        unknown = sorted(set(entry.logs) - set(splits))
        if unknown:
            raise ConfigError(f"{manifest_path}: dataset '{name}': logs given for undeclared split(s) {unknown}")
        dataset = Dataset(name=name, kind=entry.kind, root=Path(), version=entry.version, splits=splits,
                          unlabelled_splits=tuple(entry.unlabelled_splits), manifest_path=manifest_path,
                          declared_logs={split: tuple(logs) for split, logs in entry.logs.items()},
                          generator=entry.generator, points_frame=entry.points_frame)
        if entry.generator is not None:
            root = store.root / SYNTH_STAGE / dataset.synth_spec.artifact_id
        else:
            root = Path(entry.root or "")
            if not root.is_absolute():
                root = manifest_path.parent / root
        calibration = None if entry.av2_root is None else Path(os.path.normpath((manifest_path.parent / entry.av2_root).absolute()))
        datasets[name] = dataclasses.replace(dataset, root=Path(os.path.normpath(root.absolute())), av2_root=calibration)
    return datasets


def require_dataset(datasets: dict[str, Dataset], name: str, manifest_path: Path, must_exist: bool = True) -> Dataset:
    """Dataset ``name`` of parsed ``datasets`` (whose data exists, unless ``must_exist`` is False), or a one-line error."""
    if name not in datasets:
        declared = ", ".join(sorted(datasets)) or "none"
        raise ConfigError(f"{Path(manifest_path).resolve()}: dataset '{name}' is not declared (declared: {declared})")
    dataset = datasets[name]
    if must_exist and dataset.generator is not None:
        status = _synth_status(dataset.root)
        if status != ArtifactStatus.COMPLETE:
            state = "has not been generated" if status is None else f"is {status}"
            raise ConfigError(
                f"{dataset.manifest_path}: synthetic dataset '{name}' {state} in {dataset.root.parent.parent}: "
                f"run `deflow-pipeline synth --dataset {name}`"
            )
    elif must_exist and not dataset.root.is_dir():
        raise ConfigError(f"{dataset.manifest_path}: dataset '{name}': root {dataset.root} does not exist")
    return dataset


def _synth_status(root: Path) -> str | None:
    manifest = root / "manifest.json"
    if not manifest.is_file():
        return None
    try:
        return read_manifest_file(manifest).status
    except PipelineError:
        return "unreadable"


@dataclass(frozen=True)
class Shard:
    """Shard ``index`` of ``count`` (0-based): takes every ``count``-th item of a sorted list."""

    index: int = 0
    count: int = 1

    def __post_init__(self) -> None:
        if self.count < 1 or not 0 <= self.index < self.count:
            raise ConfigError(f"shard {self.index}/{self.count}: need 0 <= I < N and N >= 1")

    @classmethod
    def parse(cls, text: str) -> Shard:
        """Parse ``"I/N"``, e.g. ``$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT``."""
        match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
        if match is None:
            raise ConfigError(f"shard '{text}': expected I/N, e.g. 0/4")
        return cls(int(match.group(1)), int(match.group(2)))

    def select(self, items: list[Any]) -> list[Any]:
        """Round-robin over the (already sorted) items: shards are disjoint and together cover all items."""
        return items[self.index :: self.count]

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"
