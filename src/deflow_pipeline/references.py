"""References: the strings configs and the command line use to name data and predictors, and what they resolve to.

Data (``train_data``, ``--data``):

- a preprocess artifact id (16 hex digits);
- ``DATASET/SPLIT``: the complete preprocess artifact of that split with default preprocess settings.

An input must be complete and its files as recorded: an incomplete or failed artifact is refused with the
command that completes it (unless the workspace allows incomplete inputs, ``--allow-incomplete``), and a
file changed since it was recorded is refused with its name (``deflow-pipeline verify`` marks such items,
and the producing stage then redoes them).

Predictors (``--checkpoint``, ``runs``):

- ``ego-motion``: the baseline (zero residual flow);
- a train artifact id, optionally ``ID:best`` (default) or ``ID:last``: that run's checkpoint;
- a pipeline file with a ``train`` section (``pipelines/demo.yaml``, optionally ``...yaml:last``): the run that
  section makes, so a pipeline file can name its own model before it is trained;
- a path to a checkpoint file in this project's format (``import-checkpoint`` converts the authors').
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.specs import (
    EGO_MOTION,
    RUN_CONFIG_FILE,
    PreprocessConfig,
    PseudolabelConfig,
    SynthRequest,
    TrainConfig,
    preprocess_spec,
    pseudolabel_spec,
    train_spec,
)
from deflow_pipeline.store import ArtifactSpec, InputArtifact, file_sha256, read_manifest_file
from deflow_pipeline.workspace import Workspace

ARTIFACT_ID = re.compile(r"[0-9a-f]{16}")
_TRAIN_REFERENCE = re.compile(r"^(?P<id>[0-9a-f]{16})(?::(?P<which>best|last))?$")
PIPELINE_REFERENCE = re.compile(r"^(?P<path>.+\.ya?ml)(?::(?P<which>best|last))?$")


def find_preprocessed(dataset_name: str, split: str, workspace: Workspace) -> InputArtifact:
    """The preprocess artifact of a dataset split with default settings, checked as every input is."""
    config = PreprocessConfig(dataset=dataset_name, split=split)
    spec = preprocess_spec(config, workspace.dataset(dataset_name))
    path = workspace.store.root / "preprocess" / spec.artifact_id
    command = f"deflow-pipeline preprocess --dataset {dataset_name} --split {split}"
    if not (path / "manifest.json").is_file():
        raise ConfigError(f"{path}: the preprocess artifact of {dataset_name}/{split} does not exist: run `{command}` first")
    return checked_input(path, workspace, command)


def checked_input(path: Path, workspace: Workspace, command: str) -> InputArtifact:
    """The artifact at ``path`` as an input: complete (unless allowed otherwise) and with intact files."""
    manifest = read_manifest_file(path / "manifest.json", rebuild=command)
    if manifest.status != "complete" and not workspace.allow_incomplete:
        counts = ", ".join(f"{len(manifest.items_with(state))} {state}" for state in ("done", "failed", "missing")
                           if manifest.items_with(state))
        failed = manifest.items_with("failed")
        reason = f"; first failure: {manifest.items[failed[0]].error}" if failed else ""
        raise ConfigError(f"{path}: the {manifest.stage} artifact is {manifest.status} ({counts}){reason}. "
                          f"Complete it with `{command}` (or pass --allow-incomplete to use it as it is)")
    artifact = InputArtifact(path, manifest)
    damaged = artifact.damaged_files()
    if damaged:
        raise InputError(path, f"{len(damaged)} file(s) changed since they were recorded, first {damaged[0]}. "
                               f"Run `deflow-pipeline verify {artifact.id}`, then `{command}` to redo them")
    # The manifest sums up the item records, which are the truth: a manifest that says otherwise (edited by hand)
    # would enter every downstream id through its digest.
    manifest_stat, records = (path / "manifest.json").stat(), path / "items"
    key = (str(path), manifest_stat.st_mtime_ns, manifest_stat.st_size, records.stat().st_mtime_ns if records.is_dir() else -1)
    if key not in workspace.records_match:
        rebuilt = workspace.store.existing(path).update_manifest(list(manifest.items), write=False)
        workspace.records_match[key] = ({item: state.to_json() for item, state in rebuilt.items.items()}
                                        == {item: state.to_json() for item, state in manifest.items.items()})
    if not workspace.records_match[key]:
        raise InputError(path / "manifest.json", "does not match the artifact's item records (edited by hand?): run "
                                                 f"`{command}`, which rebuilds it from them")
    return artifact


def resolve_data(reference: str, workspace: Workspace) -> InputArtifact:
    """A preprocess artifact by id, or by DATASET/SPLIT with default preprocess settings."""
    if ARTIFACT_ID.fullmatch(reference):
        path = workspace.store.find("preprocess", reference)
        manifest = read_manifest_file(path / "manifest.json")
        dataset = manifest.inputs.get("dataset") or {}
        command = (f"deflow-pipeline preprocess --dataset {dataset.get('name')} --split {dataset.get('split')}"
                   f" (with the settings in {path / 'manifest.json'})")
        return checked_input(path, workspace, command)
    if reference.count("/") == 1:
        dataset, split = reference.split("/")
        return find_preprocessed(dataset, split, workspace)
    raise ConfigError(f"data {reference!r}: give a preprocess artifact id or DATASET/SPLIT, e.g. demo/train")


def resolve_pseudolabels(config: TrainConfig, train: InputArtifact, workspace: Workspace) -> InputArtifact | None:
    """A SeFlow run's pseudo-labels of its train data: the artifact ``pseudolabels`` names, or the one the default
    pseudolabel settings make from ``train``; None for other losses."""
    if config.loss != "seflow":
        return None
    command = f"deflow-pipeline pseudolabel --data {config.train_data}"
    if config.pseudolabels is None:
        path = workspace.store.root / "pseudolabel" / pseudolabel_spec(PseudolabelConfig(data=train.id), train).artifact_id
        if workspace.store.manifest("pseudolabel", path.name) is None:
            raise ConfigError(f"{path}: loss seflow needs the pseudo-labels of {config.train_data}, which do not exist: "
                              f"run `{command}` first (or give pseudolabels: <artifact id>)")
    else:
        if not ARTIFACT_ID.fullmatch(config.pseudolabels):
            raise ConfigError(f"pseudolabels {config.pseudolabels!r}: give a pseudolabel artifact id (16 hex digits) or nothing")
        path = workspace.store.find("pseudolabel", config.pseudolabels)
    found = checked_input(path, workspace, command)
    if found.manifest.inputs.get("data") != train.id:
        raise ConfigError(f"{path}: these pseudo-labels were made from preprocess artifact {found.manifest.inputs.get('data')}, "
                          f"not from train_data {train.id}")
    return found


def synth_artifact_spec(config: SynthRequest, workspace: Workspace) -> ArtifactSpec:
    """The synth artifact that holds a synthetic dataset's logs."""
    return workspace.dataset(config.dataset, must_exist=False).synth_spec


def preprocess_artifact_spec(config: PreprocessConfig, workspace: Workspace) -> ArtifactSpec:
    """The preprocess artifact ``config`` makes of its dataset split."""
    return preprocess_spec(config, workspace.dataset(config.dataset))


def pseudolabel_artifact_spec(config: PseudolabelConfig, workspace: Workspace) -> ArtifactSpec:
    """The pseudolabel artifact ``config`` makes of its (complete) preprocess artifact."""
    return pseudolabel_spec(config, resolve_data(config.data, workspace))


def train_artifact_spec(config: TrainConfig, workspace: Workspace) -> ArtifactSpec:
    """The train artifact ``config`` makes (its data must be preprocessed already; a fine-tuning config's
    checkpoint must exist: its SHA-256 is part of the id)."""
    train = resolve_data(config.train_data, workspace)
    val = resolve_data(config.val_data, workspace) if config.val_data else None
    init_path = resolve_checkpoint(config.init_from, workspace).path if config.init_from else None
    init = file_sha256(init_path) if init_path is not None else None
    return train_spec(config, train, val, resolve_pseudolabels(config, train, workspace), init)


def train_artifact_id(config: TrainConfig, workspace: Workspace) -> str:
    """The id of the train artifact ``config`` makes (:func:`train_artifact_spec`)."""
    return train_artifact_spec(config, workspace).artifact_id


@dataclass(frozen=True)
class CheckpointReference:
    """What a predictor reference names, found without loading a model (``predictor.resolve_predictor`` loads it)."""

    path: Path | None  # the checkpoint file; None: the ego-motion baseline
    label: str  # names it in tables: "ego-motion", "demo:best" (the run's name), "0944158d22772b7a:best", a file name
    train_artifact: Path | None  # the train artifact the reference named, if it named one
    named: bool = False  # the label is the run's readable name (else an id or a file name)


def resolve_checkpoint(reference: str, workspace: Workspace | None = None) -> CheckpointReference:
    """The checkpoint a reference names (see the module docstring), with a clear error if there is none."""
    reference = str(reference).strip()
    workspace = workspace or Workspace.at()
    if reference == EGO_MOTION:
        return CheckpointReference(None, EGO_MOTION, None)
    pipeline_match = PIPELINE_REFERENCE.fullmatch(reference)
    if pipeline_match:
        config = TrainConfig.load(Path(pipeline_match["path"]))
        reference = train_artifact_id(config, workspace) + (f":{pipeline_match['which']}" if pipeline_match["which"] else "")
    train_match = _TRAIN_REFERENCE.fullmatch(reference)
    if not train_match:
        path = Path(reference)
        if not path.is_file():
            raise ConfigError(
                f"checkpoint {reference!r}: no such file; give {EGO_MOTION!r}, a train artifact id (ID, ID:best, "
                "ID:last), a pipeline file with a train section, or a checkpoint path"
            )
        return CheckpointReference(path, path.name, None)
    train_artifact = workspace.store.find("train", train_match["id"])
    which = train_match["which"] or "best"
    path = train_artifact / "checkpoints" / f"{which}.pt"
    if not path.is_file():
        raise ConfigError(f"{path}: train artifact {train_match['id']} has no {which} checkpoint yet (train it first)")
    config_file = train_artifact / "config.json"
    trained = checked_input(train_artifact, workspace, f"deflow-pipeline train --config <its pipeline file> (its config: {config_file})")
    recorded = [entry for entry in trained.manifest.files if entry.path == f"checkpoints/{which}.pt"]
    if recorded and (problem := recorded[0].problem(train_artifact)):  # an incomplete run's checkpoint is not recorded
        raise InputError(path, f"{problem}: run `deflow-pipeline verify {train_match['id']}` and train again")
    name = run_name(train_artifact)
    return CheckpointReference(path, f"{name or train_match['id']}:{which}", train_artifact, named=name is not None)


def run_name(train_artifact: Path) -> str | None:
    """The readable name a train artifact's config gives its run (``TrainConfig.name``), if any."""
    try:
        value = json.loads((train_artifact / RUN_CONFIG_FILE).read_text())["train"].get("name")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return str(value) if value else None


__all__ = [
    "ARTIFACT_ID",
    "PIPELINE_REFERENCE",
    "CheckpointReference",
    "checked_input",
    "find_preprocessed",
    "preprocess_artifact_spec",
    "pseudolabel_artifact_spec",
    "resolve_checkpoint",
    "run_name",
    "resolve_data",
    "synth_artifact_spec",
    "train_artifact_id",
    "train_artifact_spec",
]
