"""A pipeline file as a chain of stage runs: which artifacts it makes, in which order, each after what it reads.

A pipeline file (``pipelines/*.yaml``) has a section per stage. The chain it implies:

- ``synth`` of every synthetic dataset a preprocess step reads;
- ``preprocess`` of its own section, and of every ``DATASET/SPLIT`` that train, infer or eval read (with
  default settings, which is what such a reference means), each once;
- ``pseudolabel`` of its own section, or (without one) of a SeFlow run's train data with default settings,
  after the preprocessing of its data;
- ``train``, after the preprocessing of its train and val data (and the pseudo-labels of a SeFlow run);
- ``infer``, after its data, and after ``train`` when its checkpoint names a pipeline file;
- ``eval``, after its data, ``train`` (when a run names a pipeline file) and ``infer`` (the same predictions).

Nothing here runs or submits: ``deflow-pipeline submit pipeline`` (``deflow_pipeline.slurm``) turns the chain
into SLURM jobs chained by ``afterok``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from deflow_pipeline.config import StageConfig, read_yaml_mapping
from deflow_pipeline.errors import ConfigError
from deflow_pipeline.references import ARTIFACT_ID
from deflow_pipeline.specs import EvalConfig, InferConfig, PreprocessConfig, PseudolabelConfig, SynthRequest, TrainConfig
from deflow_pipeline.workspace import Workspace

#: The stages a pipeline file may have sections for, in the order they run.
PIPELINE_STAGES = ("preprocess", "pseudolabel", "train", "infer", "eval")


@dataclass(frozen=True)
class PipelineStep:
    """One stage run of a chain: its config, and the keys of the steps whose artifacts it reads."""

    key: str  # e.g. "synth demo", "preprocess demo/train", "train"
    stage: str
    config: StageConfig
    needs: tuple[str, ...] = ()


def pipeline_steps(path: Path, workspace: Workspace) -> list[PipelineStep]:
    """The chain of ``path``'s sections, upstream first (see the module docstring)."""
    document = read_yaml_mapping(path)
    named = [stage for stage in PIPELINE_STAGES if document.get(stage)]
    if not named:
        raise ConfigError(f"{path}: no stage section ({', '.join(PIPELINE_STAGES)}): nothing to run")
    configs = {
        "preprocess": PreprocessConfig.load(path) if "preprocess" in named else None,
        "pseudolabel": PseudolabelConfig.load(path) if "pseudolabel" in named else None,
        "train": TrainConfig.load(path) if "train" in named else None,
        "infer": InferConfig.load(path) if "infer" in named else None,
        "eval": EvalConfig.load(path) if "eval" in named else None,
    }
    preprocessing: dict[str, PreprocessConfig] = {}

    def data_step(reference: str | None) -> tuple[str, ...]:
        """The preprocess step that makes ``reference`` (none for an artifact id: it exists or it is an error)."""
        if reference is None or ARTIFACT_ID.fullmatch(reference) or reference.count("/") != 1:
            return ()
        dataset, split = reference.split("/")
        return (_add_preprocess(preprocessing, PreprocessConfig(dataset=dataset, split=split)),)

    own = configs["preprocess"]
    if isinstance(own, PreprocessConfig):
        _add_preprocess(preprocessing, own)
    later: list[PipelineStep] = []
    train = configs["train"]
    labelling = configs["pseudolabel"]
    self_supervised = isinstance(train, TrainConfig) and train.loss == "seflow" and train.pseudolabels is None
    if labelling is None and self_supervised:
        assert isinstance(train, TrainConfig)
        labelling = PseudolabelConfig(data=train.train_data)
    if isinstance(labelling, PseudolabelConfig):
        later.append(PipelineStep("pseudolabel", "pseudolabel", labelling, data_step(labelling.data)))
    if isinstance(train, TrainConfig):
        labels = ("pseudolabel",) if self_supervised else ()
        later.append(PipelineStep("train", "train", train, data_step(train.train_data) + data_step(train.val_data) + labels))
    infer = configs["infer"]
    if isinstance(infer, InferConfig):
        model = ("train",) if train is not None and _names_a_pipeline(infer.checkpoint) else ()
        later.append(PipelineStep("infer", "infer", infer, data_step(infer.data) + model))
    evaluation = configs["eval"]
    if isinstance(evaluation, EvalConfig):
        model = ("train",) if train is not None and any(_names_a_pipeline(run) for run in evaluation.runs) else ()
        later.append(PipelineStep("eval", "eval", evaluation, data_step(evaluation.data) + model + (("infer",) if infer else ())))

    steps: list[PipelineStep] = []
    generated: set[str] = set()
    for key, config in preprocessing.items():
        dataset = workspace.dataset(config.dataset, must_exist=False)
        needs: tuple[str, ...] = ()
        if dataset.generator is not None:
            needs = (f"synth {config.dataset}",)
            if config.dataset not in generated:
                generated.add(config.dataset)
                steps.append(PipelineStep(needs[0], "synth", SynthRequest(dataset=config.dataset)))
        steps.append(PipelineStep(key, "preprocess", config, needs))
    return steps + later


def _add_preprocess(preprocessing: dict[str, PreprocessConfig], config: PreprocessConfig) -> str:
    """Add a preprocess run once (the same settings are the same artifact); return its key."""
    default = PreprocessConfig(dataset=config.dataset, split=config.split)
    key = f"preprocess {config.dataset}/{config.split}" + ("" if config == default else f" ({config.config_hash()[:8]})")
    preprocessing.setdefault(key, config)
    return key


def _names_a_pipeline(reference: str) -> bool:
    return reference.partition(":")[0].endswith((".yaml", ".yml"))


__all__ = ["PIPELINE_STAGES", "PipelineStep", "pipeline_steps"]
