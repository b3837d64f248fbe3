"""The stages and what each declares: its config, the stages whose artifacts it reads, and how the id of the
artifact a config makes is found. The command line, pipeline files and cluster submission all read this one
registry.

Importing a stage's implementation loads what it needs (torch, av2); the registry imports it on first use
(:func:`get_stage`), so that help, status, listings and the dry runs of the stages whose ids need no model
load neither. infer's and eval's ids hash what a checkpoint file records (its model settings), which only
torch reads, and a fine-tuning config's checkpoint is checked against its model: those dry runs load the
implementation.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from deflow_pipeline.config import StageConfig
from deflow_pipeline.kernel import Stage
from deflow_pipeline.references import (
    preprocess_artifact_spec,
    pseudolabel_artifact_spec,
    synth_artifact_spec,
    train_artifact_spec,
)
from deflow_pipeline.specs import (
    EvalConfig,
    InferConfig,
    PreprocessConfig,
    PseudolabelConfig,
    SynthRequest,
    TrainConfig,
)
from deflow_pipeline.store import ArtifactSpec
from deflow_pipeline.workspace import Workspace

Identify = Callable[[Any, Workspace], ArtifactSpec]


@dataclass(frozen=True)
class StageEntry:
    """One stage as the registry declares it."""

    name: str  # the store folder, the command, the pipeline-file section
    config_type: type[StageConfig]
    implementation: str  # "module:Class", imported on first use
    reads: tuple[str, ...]  # the stages whose artifacts its inputs are
    identify: Identify | None  # the artifact a config makes, without the implementation; None: ask it


def _train_spec(config: TrainConfig, workspace: Workspace) -> ArtifactSpec:
    # A fine-tuning config's checkpoint is checked against its model settings, which torch reads: the stage does it.
    return train_artifact_spec(config, workspace) if config.init_from is None else get_stage("train").spec(config, workspace)


#: In the order a pipeline runs them.
STAGES: dict[str, StageEntry] = {entry.name: entry for entry in (
    StageEntry("synth", SynthRequest, "deflow_pipeline.stages.synth:SynthStage", (), synth_artifact_spec),
    StageEntry("preprocess", PreprocessConfig, "deflow_pipeline.stages.preprocess:PreprocessStage", ("synth",), preprocess_artifact_spec),
    StageEntry("pseudolabel", PseudolabelConfig, "deflow_pipeline.stages.pseudolabel:PseudolabelStage", ("preprocess",), pseudolabel_artifact_spec),
    StageEntry("train", TrainConfig, "deflow_pipeline.stages.train:TrainStage", ("preprocess", "pseudolabel", "train"), _train_spec),
    StageEntry("infer", InferConfig, "deflow_pipeline.stages.infer:InferStage", ("preprocess", "train"), None),
    StageEntry("eval", EvalConfig, "deflow_pipeline.stages.eval:EvalStage", ("preprocess", "train", "infer"), None),
)}  # fmt: skip
STAGE_NAMES = tuple(STAGES)


def get_stage(name: str) -> Stage[Any, Any]:
    """The implementation of stage ``name`` (one of :data:`STAGE_NAMES`)."""
    module, cls = STAGES[name].implementation.split(":")
    stage: Stage[Any, Any] = getattr(importlib.import_module(module), cls)()
    return stage


def artifact_spec(name: str, config: StageConfig, workspace: Workspace) -> ArtifactSpec:
    """The artifact stage ``name`` makes from ``config``: what a dry run prints."""
    identify = STAGES[name].identify
    return identify(config, workspace) if identify is not None else get_stage(name).spec(config, workspace)


__all__ = ["STAGES", "STAGE_NAMES", "StageEntry", "artifact_spec", "get_stage"]
