"""A pipeline file as a chain of stage runs: which artifacts it makes, in which order, each after what it reads.

A pipeline file (``pipelines/*.yaml``) has a section per stage; its chain is each section's config preceded by the
stage runs it reads, as the registry declares them (``deflow_pipeline.stages``: ``Upstream``), recursively: synth of
the synthetic datasets read, preprocess of every ``DATASET/SPLIT`` read (default settings), the pseudo-labels of a
SeFlow run, the training a pipeline-file reference names, and infer of every run eval evaluates. Two steps of the
same stage and config are one. Nothing here runs: ``pipeline`` runs the chain here, ``submit pipeline``
(``deflow_pipeline.slurm``) as SLURM jobs chained by ``afterok``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from deflow_pipeline.config import StageConfig, read_yaml_mapping
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.stages import STAGES, Upstream, artifact_spec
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


__all__ = ["PIPELINE_STAGES", "PipelineStep", "pipeline_steps", "planned_steps"]
