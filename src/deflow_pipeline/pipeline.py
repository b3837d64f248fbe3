"""A pipeline file as a chain of stage runs: which artifacts it makes, in which order, each after what it reads.

A pipeline file (``pipelines/*.yaml``) has a section per stage; its chain is each section's config preceded by the
stage runs it reads, as the registry declares them (``deflow_pipeline.stages``: ``Upstream``), recursively: synth of
the synthetic datasets read, preprocess of every ``DATASET/SPLIT`` read (default settings), the pseudo-labels of a
SeFlow run, the training a pipeline-file reference names, and infer of every run eval evaluates. Two steps of the
same stage and config are one. Nothing here runs: ``pipeline`` runs the chain here, ``submit pipeline``
(``deflow_pipeline.slurm``) as SLURM jobs chained by ``afterok``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from deflow_pipeline.config import (
    KNOWN_SECTIONS,
    StageConfig,
    content_hash,
    identity_changes,
    merge_settings,
    read_yaml_mapping,
    run_label,
)
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.references import PIPELINE_REFERENCE
from deflow_pipeline.stages import STAGES, Upstream, artifact_spec
from deflow_pipeline.store import atomic_write_text
from deflow_pipeline.workspace import Workspace

#: The stages a pipeline file may have sections for, in the order they run (synth has none: its settings are
#: the data manifest's).
PIPELINE_STAGES = tuple(name for name in STAGES if name != "synth")


@dataclass(frozen=True)
class PipelineStep:
    """One stage run of a chain: its config, and the keys of the steps whose artifacts it reads."""

    key: str  # e.g. "synth demo", "preprocess demo/train", "train", "infer ego-motion"
    stage: str
    config: StageConfig
    needs: tuple[str, ...] = ()


def pipeline_steps(path: Path, workspace: Workspace) -> list[PipelineStep]:
    """The chain of ``path``'s sections, upstream first (see the module docstring)."""
    document = read_yaml_mapping(path)
    named = [stage for stage in PIPELINE_STAGES if document.get(stage)]
    if not named:
        raise ConfigError(f"{path}: no stage section ({', '.join(PIPELINE_STAGES)}): nothing to run")
    chain = _Chain(workspace)
    for stage in named:
        config = STAGES[stage].config_type.load(path)
        chain.add(Upstream(stage, config, STAGES[stage].key(config)))
    return chain.steps


def with_settings(path: Path, settings: Sequence[str], folder: Path) -> Path:
    """Pipeline file ``path`` with each ``SECTION.KEY=VALUE`` of ``settings`` applied to its section, written to ``folder``
    as a file named by its content. A reference to ``path`` itself (``runs: [pipelines/demo.yaml]``) names the new file,
    so the infer and eval sections read the training the settings made; a section that names its runs and gives no name
    gets the one the same ``--set`` gives on a stage command (``demo train.learning_rate=2e-4`` → ``demo learning_rate=2e-4``)."""
    if not settings:
        return path
    document = read_yaml_mapping(path)
    by_section: dict[str, list[str]] = {}
    for setting in settings:
        section, dot, _ = setting.partition("=")[0].strip().partition(".")
        if not dot or section not in KNOWN_SECTIONS:
            raise ConfigError(f"--set {setting!r}: a pipeline's setting names its section, SECTION.KEY=VALUE (e.g. "
                              f"train.learning_rate=2e-4); a pipeline file has sections {', '.join(sorted(KNOWN_SECTIONS))}")
        if not isinstance(document.get(section), dict):
            raise ConfigError(f"--set {setting!r}: {path} has no {section!r} section to set it in")
        by_section.setdefault(section, []).append(setting.strip()[len(section) + 1:])
    own = path.resolve()
    derived = _renamed(document, lambda other: Path(other).resolve() == own, _SELF)  # the new name hashes the rest
    for section in [name for name in derived if name in KNOWN_SECTIONS and isinstance(derived[name], dict)]:
        changes = by_section.get(section, [])
        values = merge_settings(derived[section], changes)
        if section not in STAGES:  # the cluster's resources: checked where the file is read for them
            derived[section] = values
            continue
        config_type = STAGES[section].config_type
        if "name" in config_type.model_fields and document[section].get("name") is None and values.get("name") is None:
            values["name"] = run_label(path.stem, identity_changes(changes, document[section], config_type.not_in_identity),
                                       values.get("init_from"))
        if changes:
            config_type.build(values, f"{path} [{section}] with --set {' '.join(settings)}")  # its errors name the file
        derived[section] = values
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{path.stem}-{content_hash(derived, 8)}.yaml"
    derived = _renamed(derived, lambda other: other == _SELF, str(target))
    atomic_write_text(target, f"# {path} with --set {' '.join(settings)}\n" + yaml.safe_dump(derived, sort_keys=False))
    return target


_SELF = "<this pipeline file>.yaml"  # a pipeline reference, until the new file has its name


def _renamed(value: Any, is_old: Callable[[str], bool], new: str) -> Any:
    """``value`` with the file of each pipeline reference ``is_old`` accepts replaced by ``new`` (``:best``/``:last`` kept)."""
    if isinstance(value, dict):
        return {key: _renamed(entry, is_old, new) for key, entry in value.items()}
    if isinstance(value, list):
        return [_renamed(entry, is_old, new) for entry in value]
    match = PIPELINE_REFERENCE.fullmatch(value) if isinstance(value, str) else None
    return new + value[len(match["path"]):] if match and is_old(match["path"]) else value


def planned_steps(steps: list[PipelineStep], workspace: Workspace) -> list[str]:
    """A line per step for a dry run: its artifact id and state where its inputs exist, else what it waits for."""
    lines = []
    for step in steps:
        try:
            spec = artifact_spec(step.stage, step.config, workspace)
        except ConfigError:  # its inputs are made by an earlier step
            lines.append(f"== {step.key}: after {', '.join(step.needs)} (its id is known once they are made)")
            continue
        manifest = workspace.store.manifest(spec.stage, spec.artifact_id)
        lines.append(f"== {step.key}: {spec.stage} artifact {spec.artifact_id} ({manifest.status if manifest else 'not made yet'})")
    return lines


class _Chain:
    """Steps in the order they can run, one per (stage, config)."""

    def __init__(self, workspace: Workspace) -> None:
        self.workspace = workspace
        self.steps: list[PipelineStep] = []
        self._keys: dict[tuple[str, str], str] = {}  # (stage, config hash) -> the step's key

    def add(self, run: Upstream) -> str:
        """Add ``run`` after what it reads (each once); return its step's key."""
        identity = (run.stage, run.config.config_hash())
        if identity in self._keys:
            return self._keys[identity]
        needs = tuple(dict.fromkeys(self.add(upstream) for upstream in STAGES[run.stage].inputs(run.config, self.workspace)))
        key = run.key if run.key not in {step.key for step in self.steps} else f"{run.key} ({identity[1][:8]})"
        self._keys[identity] = key
        self.steps.append(PipelineStep(key, run.stage, run.config, needs))
        return key


__all__ = ["PIPELINE_STAGES", "PipelineStep", "pipeline_steps", "planned_steps", "with_settings"]
