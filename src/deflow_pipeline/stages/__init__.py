"""The stages and what each declares: its config, the stage runs whose artifacts a config reads, its resolution.

The command line, pipeline files and cluster submission read this one registry; :func:`run_with_inputs` runs a
stage command: the inputs it makes on demand (eval's predictions), then the stage. A stage's implementation (torch,
av2) is imported on first use (:func:`get_stage`); its resolution (``references.RESOLVE``) needs neither, so help,
status, listings and dry runs start without the heavy libraries.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from deflow_pipeline.config import StageConfig
from deflow_pipeline.errors import PipelineError
from deflow_pipeline.kernel import RunOptions, Stage, StageRun, run_stage
from deflow_pipeline.references import PIPELINE_REFERENCE, RESOLVE, Request, evaluated_infer_config
from deflow_pipeline.settings.extras import Needs, require
from deflow_pipeline.specs import EvalConfig, InferConfig, PreprocessConfig, PseudolabelConfig, SynthRequest, TrainConfig
from deflow_pipeline.store import ID_PREFIX, ArtifactSpec
from deflow_pipeline.workspace import Workspace

Resolve = Callable[[Any, Workspace], Request]


@dataclass(frozen=True)
class Upstream:
    """A stage run whose artifact a config reads, as the config names it (a ``DATASET/SPLIT``, a pipeline file,
    a run to evaluate); an input named by artifact id exists or is an error, and is no step of anything."""

    stage: str
    config: StageConfig
    key: str  # names the step in a chain, e.g. "preprocess demo/val", "infer ego-motion"


Inputs = Callable[[Any, Workspace], tuple[Upstream, ...]]


@dataclass(frozen=True)
class StageEntry:
    """One stage as the registry declares it."""

    name: str  # the store folder, the command, the pipeline-file section
    config_type: type[StageConfig]
    implementation: str  # "module:Class", imported on first use
    reads: tuple[str, ...]  # the stages whose artifacts its inputs are
    resolve: Resolve  # what a config reads and makes (``references.RESOLVE``: torch-free, no model loaded)
    inputs: Inputs  # the stage runs a config reads (``reads`` are their stages)
    key: Callable[[Any], str]  # names a step of this stage made from its pipeline-file section
    needs: Callable[[Any], tuple[Needs, ...]] = lambda config: ()  # the optional packages its settings need


def _train_needs(config: TrainConfig) -> tuple[Needs, ...]:
    return ((Needs("tracking.tensorboard: true", "tracking", "tensorboard"),) if config.tracking.tensorboard else ()) + (
        (Needs("tracking.wandb: true", "tracking", "wandb"),) if config.tracking.wandb else ())


def _pseudolabel_needs(config: PseudolabelConfig) -> tuple[Needs, ...]:
    return (Needs("the pseudolabel stage (DUFOMap)", "seflow", "dufomap"), Needs("the pseudolabel stage (HDBSCAN)", "seflow", "hdbscan"))


def _preprocessed(reference: str | None) -> tuple[Upstream, ...]:
    """The preprocess run that makes ``DATASET/SPLIT`` with default settings (what such a reference means)."""
    if reference is None or ID_PREFIX.fullmatch(reference) or reference.count("/") != 1:
        return ()
    dataset, split = reference.split("/")
    return (Upstream("preprocess", PreprocessConfig(dataset=dataset, split=split), f"preprocess {reference}"),)


def _trained(reference: str | None) -> tuple[Upstream, ...]:
    """The training a pipeline-file reference names (``pipelines/demo.yaml``, ``...:last``), read from that file."""
    match = PIPELINE_REFERENCE.fullmatch(reference) if reference else None
    return (Upstream("train", TrainConfig.load(Path(match["path"])), f"train {match['path']}"),) if match else ()


def _preprocess_key(config: PreprocessConfig) -> str:
    default = PreprocessConfig(dataset=config.dataset, split=config.split)
    return f"preprocess {config.dataset}/{config.split}" + ("" if config == default else f" ({config.config_hash()[:8]})")


def _synth_inputs(config: SynthRequest, workspace: Workspace) -> tuple[Upstream, ...]:
    return ()


def _preprocess_inputs(config: PreprocessConfig, workspace: Workspace) -> tuple[Upstream, ...]:
    """A synthetic dataset's logs come from its synth artifact."""
    if workspace.dataset(config.dataset, must_exist=False).generator is None:
        return ()
    return (Upstream("synth", SynthRequest(dataset=config.dataset), f"synth {config.dataset}"),)


def _pseudolabel_inputs(config: PseudolabelConfig, workspace: Workspace) -> tuple[Upstream, ...]:
    return _preprocessed(config.data)


def _train_inputs(config: TrainConfig, workspace: Workspace) -> tuple[Upstream, ...]:
    """Its data; a SeFlow run's default pseudo-labels of its train data; the model it fine-tunes, if a pipeline
    file names it."""
    labels = ((Upstream("pseudolabel", PseudolabelConfig(data=config.train_data), "pseudolabel"),)
              if config.loss == "seflow" and config.pseudolabels is None else ())
    return _preprocessed(config.train_data) + _preprocessed(config.val_data) + labels + _trained(config.init_from)


def _infer_inputs(config: InferConfig, workspace: Workspace) -> tuple[Upstream, ...]:
    return _preprocessed(config.data) + _trained(config.checkpoint)


def _eval_inputs(config: EvalConfig, workspace: Workspace) -> tuple[Upstream, ...]:
    """Its data, and each run's predictions: made by eval's own command when missing, reused when done."""
    return _preprocessed(config.data) + tuple(
        Upstream("infer", evaluated_infer_config(config.data, run, config), f"infer {run}") for run in config.all_runs)


#: In the order a pipeline runs them.
STAGES: dict[str, StageEntry] = {entry.name: entry for entry in (
    StageEntry("synth", SynthRequest, "deflow_pipeline.stages.synth:SynthStage", (), RESOLVE["synth"],
               _synth_inputs, lambda config: f"synth {config.dataset}"),
    StageEntry("preprocess", PreprocessConfig, "deflow_pipeline.stages.preprocess:PreprocessStage", ("synth",),
               RESOLVE["preprocess"], _preprocess_inputs, _preprocess_key),
    StageEntry("pseudolabel", PseudolabelConfig, "deflow_pipeline.stages.pseudolabel:PseudolabelStage", ("preprocess",),
               RESOLVE["pseudolabel"], _pseudolabel_inputs, lambda config: "pseudolabel", _pseudolabel_needs),
    StageEntry("train", TrainConfig, "deflow_pipeline.stages.train:TrainStage", ("preprocess", "pseudolabel", "train"),
               RESOLVE["train"], _train_inputs, lambda config: "train", _train_needs),
    StageEntry("infer", InferConfig, "deflow_pipeline.stages.infer:InferStage", ("preprocess", "train"), RESOLVE["infer"],
               _infer_inputs, lambda config: "infer"),
    StageEntry("eval", EvalConfig, "deflow_pipeline.stages.eval:EvalStage", ("preprocess", "infer"), RESOLVE["eval"],
               _eval_inputs, lambda config: "eval"),
)}  # fmt: skip
STAGE_NAMES = tuple(STAGES)


def get_stage(name: str) -> Stage[Any, Any]:
    """The implementation of stage ``name`` (one of :data:`STAGE_NAMES`)."""
    module, cls = STAGES[name].implementation.split(":")
    stage: Stage[Any, Any] = getattr(importlib.import_module(module), cls)()
    return stage


def artifact_spec(name: str, config: StageConfig, workspace: Workspace) -> ArtifactSpec:
    """The artifact stage ``name`` makes from ``config``: what a dry run prints, what a pipeline chains on."""
    return STAGES[name].resolve(config, workspace).spec


def stage_graph() -> str:
    """The registry as text (docs/architecture.md shows it, and a test holds the two equal): each stage and the
    stages whose artifacts it reads."""
    width = max(len(name) for name in STAGES)
    return "\n".join(f"{name:<{width}}  <- {', '.join(entry.reads) or '(raw data, the data manifest)'}"
                     for name, entry in STAGES.items())


def preflight(name: str, config: StageConfig, what: str | None = None) -> None:
    """Refuse a run of stage ``name`` whose settings need a package that is not installed, before anything is
    opened, written or queued (``settings.extras``)."""
    require(what or name, STAGES[name].needs(config))


def run_with_inputs(name: str, config: StageConfig, workspace: Workspace, options: RunOptions) -> StageRun:
    """Run stage ``name`` for ``config`` after the inputs it makes on demand (eval's predictions, with the same options but
    never ``force``: forcing an evaluation redoes it, not the predictions), resolving the config once for every step;
    a failed input stops here, naming it."""
    preflight(name, config)
    from deflow_pipeline.devices import check_device  # (torch: not imported before a stage runs)

    check_device(options.device)  # before any artifact is opened: a missing GPU leaves nothing half-made
    request = STAGES[name].resolve(config, workspace)
    for predictions in request.predictions:
        made = run_stage(get_stage("infer"), predictions.config, workspace, replace(options, force=False), predictions)
        if made.failed or made.interrupted:
            problems = "; ".join(made.failed.values()) or "interrupted"
            raise PipelineError(f"{made.artifact_path}: infer {predictions.config.checkpoint} for {name} is {made.status}: {problems}")
    return run_stage(get_stage(name), config, workspace, options, request)


def evaluate(config: EvalConfig, workspace: Workspace | None = None, options: RunOptions = RunOptions()) -> StageRun:
    """Evaluate every run on this shard's logs (predicting first what is not predicted yet); write the summary
    and report when all logs are done. (Here, not in the eval module: it runs eval's inputs through the registry.)"""
    return run_with_inputs("eval", config, workspace or Workspace.at(), options)


__all__ = ["STAGES", "STAGE_NAMES", "StageEntry", "Upstream", "artifact_spec", "evaluate", "get_stage", "preflight",
           "run_with_inputs", "stage_graph"]
