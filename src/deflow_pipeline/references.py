"""References: the strings configs and the command line use to name data and predictors, and what they resolve to.

Data (``train_data``, ``--data``): a preprocess artifact id (or its first 4+ digits), or ``DATASET/SPLIT``, the
preprocess artifact of that split with default settings. An input must be complete (unless ``--allow-incomplete``)
and its files as recorded; a refusal names the command that mends it.

Predictors (``--checkpoint``, ``runs``): ``ego-motion`` (zero residual flow); a train artifact id, ``ID:best``
(default) or ``ID:last``; a pipeline file with a ``train`` section (``pipelines/demo.yaml[:last]``), the run that
section makes; a checkpoint file in this project's format (``import-checkpoint`` converts the authors').

Here too, because a pipeline-file reference needs it: each stage's resolution (:data:`RESOLVE`), the artifact a
config makes and the inputs it reads, found once, without torch and without opening a model.
"""

from __future__ import annotations

import contextvars
import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from deflow_pipeline.config import format_validation_error
from deflow_pipeline.contracts.checkpoint_header import UP_LIDAR_IN_EGO_M, read_checkpoint_header
from deflow_pipeline.contracts.mask_archive import check_mask_file
from deflow_pipeline.errors import ConfigError, InputError, NotMadeYet, PipelineError
from deflow_pipeline.model.config import DeltaFlowConfig, ModelConfig, parse_model_config
from deflow_pipeline.settings.training import Subset
from deflow_pipeline.specs import (
    EGO_MOTION,
    RUN_CONFIG_FILE,
    EvalConfig,
    InferConfig,
    PreprocessConfig,
    PseudolabelConfig,
    SynthRequest,
    TrainConfig,
    eval_spec,
    infer_spec,
    preprocess_spec,
    pseudolabel_spec,
    train_spec,
)
from deflow_pipeline.store import (
    ID_PREFIX,
    ArtifactSpec,
    ArtifactStatus,
    InputArtifact,
    ItemStatus,
    file_sha256,
    read_manifest_file,
)
from deflow_pipeline.workspace import Workspace

_TRAIN_REFERENCE = re.compile(r"^(?P<id>[0-9a-f]{4,16})(?::(?P<which>best|last))?$")  # an id or its start
PIPELINE_REFERENCE = re.compile(r"^(?P<path>.+\.ya?ml)(?::(?P<which>best|last))?$")


def find_preprocessed(dataset_name: str, split: str, workspace: Workspace) -> InputArtifact:
    """The preprocess artifact of a dataset split with default settings, checked as every input is."""
    config = PreprocessConfig(dataset=dataset_name, split=split)
    # The id needs the manifest's entry, not its data: later stages read the store alone, the raw data may be gone.
    spec = preprocess_spec(config, workspace.dataset(dataset_name, must_exist=False))
    path = workspace.store.root / "preprocess" / spec.artifact_id
    command = f"deflow-pipeline preprocess --dataset {dataset_name} --split {split}"
    if not (path / "manifest.json").is_file():
        raise NotMadeYet(f"{path}: the preprocess artifact of {dataset_name}/{split} does not exist: run `{command}` first")
    return checked_input(path, workspace, command)


def checked_input(path: Path, workspace: Workspace, command: str) -> InputArtifact:
    """The artifact at ``path`` as an input: complete (unless allowed otherwise) and with intact files."""
    manifest = read_manifest_file(path / "manifest.json", rebuild=command)
    if manifest.status != ArtifactStatus.COMPLETE and not workspace.allow_incomplete:
        counts = ", ".join(f"{len(manifest.items_with(state))} {state}" for state in ItemStatus
                           if manifest.items_with(state))
        failed = manifest.items_with(ItemStatus.FAILED)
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
    rebuilt = workspace.store.existing(path).update_manifest(list(manifest.items), write=False)
    if {item: state.to_json() for item, state in rebuilt.items.items()} != {item: state.to_json() for item, state in manifest.items.items()}:
        raise InputError(path / "manifest.json", "does not match the artifact's item records (edited by hand?): run "
                                                 f"`{command}`, which rebuilds it from them")
    return artifact


def resolve_data(reference: str, workspace: Workspace) -> InputArtifact:
    """A preprocess artifact by id (or its first digits, 4 at least), or by DATASET/SPLIT with default settings."""
    if ID_PREFIX.fullmatch(reference):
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


def data_points_frame(data: InputArtifact) -> str:
    """The frame of a preprocess artifact's points, from its logs' records: ``ego`` (AV2 and synthetic logs,
    ego-frame imports) or ``up_lidar`` (an import of the authors' released files); one frame per artifact."""
    frames = {str(state.details.get("points_frame", "ego")) for state in data.manifest.items.values()
              if state.status == ItemStatus.DONE}
    if len(frames) > 1:
        raise InputError(data.path / "manifest.json", f"its logs' points are in different frames ({', '.join(sorted(frames))}): "
                                                      "declare the files of each frame as a dataset of their own")
    return frames.pop() if frames else "ego"


def points_offset_m(checkpoint_frame: str, data_frame: str) -> tuple[float, float, float]:
    """What to subtract from the data's points before a model whose weights expect ``checkpoint_frame``: the
    upper lidar sits at ``UP_LIDAR_IN_EGO_M`` in the ego frame (the authors' frame quirk is a shift of the origin)."""
    if checkpoint_frame == data_frame:
        return (0.0, 0.0, 0.0)
    sign = 1.0 if checkpoint_frame == "up_lidar" else -1.0
    return (sign * UP_LIDAR_IN_EGO_M[0], sign * UP_LIDAR_IN_EGO_M[1], sign * UP_LIDAR_IN_EGO_M[2])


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
        if not ID_PREFIX.fullmatch(config.pseudolabels):
            raise ConfigError(f"pseudolabels {config.pseudolabels!r}: give a pseudolabel artifact id (or its first 4+ hex digits) or nothing")
        path = workspace.store.find("pseudolabel", config.pseudolabels)
    found = checked_input(path, workspace, command)
    if found.manifest.inputs.get("data") != train.id:
        raise ConfigError(f"{path}: these pseudo-labels were made from preprocess artifact {found.manifest.inputs.get('data')}, "
                          f"not from train_data {train.id}")
    return found


# -- one resolution per stage: what a config reads and makes, found once, without torch ----------------------------


@dataclass(frozen=True)
class Request:
    """A stage's config resolved once: the artifact it makes (``spec``), the artifacts it reads (found and checked,
    by role: ``data``, ``train``, ``val``, ``pseudolabels``), the predictors it names (described from their
    checkpoints' headers) and, for eval, the requests of the predictions it makes first. A stage opens its artifact
    from it (``kernel.Stage.open``); nothing resolves the same config again."""

    config: Any
    spec: ArtifactSpec
    inputs: dict[str, InputArtifact] = field(default_factory=dict)
    predictors: tuple[PredictorReference, ...] = ()
    predictions: tuple[Request, ...] = ()

    @property
    def path(self) -> Path:
        """Where the artifact is (or will be), relative to the store's root."""
        return Path(self.spec.stage) / self.spec.artifact_id


def resolve_synth(config: SynthRequest, workspace: Workspace) -> Request:
    """The synth artifact that holds a synthetic dataset's logs."""
    return Request(config, workspace.dataset(config.dataset, must_exist=False).synth_spec)


def resolve_preprocess(config: PreprocessConfig, workspace: Workspace) -> Request:
    """The preprocess artifact ``config`` makes of its dataset split."""
    return Request(config, preprocess_spec(config, workspace.dataset(config.dataset)))


def resolve_pseudolabel(config: PseudolabelConfig, workspace: Workspace) -> Request:
    """The pseudolabel artifact ``config`` makes of its (complete) preprocess artifact."""
    data = resolve_data(config.data, workspace)
    return Request(config, pseudolabel_spec(config, data), {"data": data})


def resolve_train(config: TrainConfig, workspace: Workspace) -> Request:
    """The train artifact ``config`` makes (its data must be preprocessed already; a fine-tuning config's
    checkpoint must exist and fit its model: its SHA-256 is part of the id)."""
    train = resolve_data(config.train_data, workspace)
    val = resolve_data(config.val_data, workspace) if config.val_data else None
    # An id's first digits name the artifact its whole id names: the same run, the same id.
    config = config.model_copy(update={key: found.id for key, given, found in (("train_data", config.train_data, train),
                                                                               ("val_data", config.val_data, val))
                                       if found is not None and given != found.id and ID_PREFIX.fullmatch(str(given))})
    if val is not None and data_points_frame(val) != data_points_frame(train):
        raise ConfigError(f"val_data {config.val_data!r} holds points in the {data_points_frame(val)} frame, train_data "
                          f"{config.train_data!r} in the {data_points_frame(train)} frame: validate on data of the training's frame")
    init = init_checkpoint(config, train, workspace)
    labels = resolve_pseudolabels(config, train, workspace)
    inputs = {"train": train} | ({"val": val} if val is not None else {}) | ({"pseudolabels": labels} if labels is not None else {})
    return Request(config, train_spec(config, train, val, labels, init.identity["sha256"] if init else None), inputs,
                   (init,) if init is not None else ())


def resolve_infer(config: InferConfig, workspace: Workspace, data: InputArtifact | None = None,
                  predictor: PredictorReference | None = None) -> Request:
    """The predictions ``config`` makes: of one predictor (by what it is, not how it was named) on one artifact;
    ``data`` and ``predictor``: already resolved (an evaluation's runs share its data)."""
    if config.mask_file is not None and not config.full_flow:
        raise ConfigError("infer: mask_file needs full_flow: true (the official masks cover ground points too)")
    masks = check_mask_file(Path(config.mask_file)) if config.mask_file is not None else None
    data = data or resolve_data(config.data, workspace)
    predictor = predictor or describe_predictor(config.checkpoint, workspace, data_points_frame(data))
    spec = infer_spec(config, data, predictor.identity, file_sha256(masks) if masks is not None else None)
    return Request(config, spec, {"data": data}, (predictor,))


def evaluated_infer_config(data: str, run: str, config: EvalConfig) -> InferConfig:
    """The predictions eval reads for one of its runs (the registry's on-demand input): infer's default settings on
    the pairs it scores (the official subset's alone: at AV2 scale a fifth of the inference)."""
    subset = Subset.ALL if config.annotations is not None else config.subset
    return InferConfig(data=data, checkpoint=run, subset=subset)


def resolve_eval(config: EvalConfig, workspace: Workspace) -> Request:
    """The evaluation ``config`` makes, of each run's predictions and each submission. Every reference (the data,
    each run) is resolved before any is refused: what is wrong is told at once, not one problem per try."""
    problems: list[PipelineError] = []
    data: InputArtifact | None = None
    try:
        data = resolve_data(config.data, workspace)
    except PipelineError as error:
        problems.append(error)
    predictors = []
    for reference in config.all_runs:
        try:
            predictors.append(describe_predictor(reference, workspace, data_points_frame(data) if data else "ego"))
        except PipelineError as error:
            problems.append(error)
    if len(problems) == 1:
        raise problems[0]
    if problems:
        kind = NotMadeYet if all(isinstance(problem, NotMadeYet) for problem in problems) else ConfigError
        raise kind(f"eval: {len(problems)} problems:\n  " + "\n  ".join(str(problem) for problem in problems))
    assert data is not None
    predictions = tuple(resolve_infer(evaluated_infer_config(data.id, reference, config), workspace, data, predictor)
                        for reference, predictor in zip(config.all_runs, predictors))
    spec = eval_spec(config, data, [workspace.store.root / request.path for request in predictions])
    return Request(config, spec, {"data": data}, tuple(predictors), predictions)


#: Stage name -> its resolution (the registry's; every caller asks it, by stage name).
RESOLVE: dict[str, Callable[[Any, Workspace], Request]] = {
    "synth": resolve_synth, "preprocess": resolve_preprocess, "pseudolabel": resolve_pseudolabel,
    "train": resolve_train, "infer": resolve_infer, "eval": resolve_eval,
}


def train_artifact_id(config: TrainConfig, workspace: Workspace) -> str:
    """The id of the train artifact ``config`` makes (:func:`resolve_train`)."""
    return resolve_train(config, workspace).spec.artifact_id


FRAME_NAMES = {"ego": "ego frame", "up_lidar": "upper lidar's frame"}


def init_checkpoint(config: TrainConfig, train: InputArtifact, workspace: Workspace) -> PredictorReference | None:
    """The checkpoint ``init_from`` names, checked to fit ``config.model`` and the frame of ``train``, the data
    training feeds it."""
    if config.init_from is None:
        return None
    init = describe_predictor(config.init_from, workspace)
    where = f"init_from {config.init_from!r}"
    if init.model_config is None:
        raise ConfigError(f"{where}: the ego-motion baseline has no weights; give a checkpoint")
    data_frame = data_points_frame(train)
    weights_frame = init.identity.get("points_frame", "ego")
    if weights_frame != data_frame:
        raise ConfigError(f"{where}: its weights expect points in the {FRAME_NAMES[weights_frame]}, and the training data "
                          f"holds them in the {FRAME_NAMES[data_frame]}; to fine-tune it on this data anyway (its first steps "
                          f"then learn the 1.35 m shift), import the authors' checkpoint again with --points-frame {data_frame}")
    if type(init.model_config) is not type(config.model):  # another architecture: no key-by-key list means anything
        raise ConfigError(f"{where}: the checkpoint is a {init.model_config.label} model and this config trains a "
                          f"{config.model.label}; fine-tune from a checkpoint of the same model, or set the model to match")
    theirs, ours = init.model_config.model_dump(mode="json"), config.model.model_dump(mode="json")
    if theirs != ours:
        differing = ", ".join(f"model.{key} {ours.get(key)!r} (checkpoint: {theirs.get(key)!r})"
                              for key in sorted(set(ours) | set(theirs)) if ours.get(key) != theirs.get(key))
        raise ConfigError(f"{where}: the checkpoint's model differs from this config's: {differing}; set the model to match")
    return init


@dataclass(frozen=True)
class CheckpointReference:
    """What a predictor reference names, found without loading a model (``predictor.resolve_predictor`` loads it)."""

    path: Path | None  # the checkpoint file; None: the ego-motion baseline
    label: str  # names it in tables: "ego-motion", "demo:best" (the run's name), "0944158d22772b7a:best", a file name
    train_artifact: Path | None  # the train artifact the reference named, if it named one
    named: bool = False  # the label is the run's readable name (else an id or a file name)


#: The pipeline files whose train section is being resolved, outermost first (``init_from`` may name one).
_PIPELINES_BEING_RESOLVED: contextvars.ContextVar[tuple[Path, ...]] = contextvars.ContextVar("pipelines", default=())


def resolve_checkpoint(reference: str, workspace: Workspace | None = None) -> CheckpointReference:
    """The checkpoint a reference names (see the module docstring), with a clear error if there is none."""
    reference = str(reference).strip()
    workspace = workspace or Workspace.at()
    if reference == EGO_MOTION:
        return CheckpointReference(None, EGO_MOTION, None)
    pipeline_match = PIPELINE_REFERENCE.fullmatch(reference)
    if pipeline_match:
        pipeline_file = Path(pipeline_match["path"])
        chain = _PIPELINES_BEING_RESOLVED.get()
        key = pipeline_file.resolve()
        if key in chain:  # its training starts from a run that starts from it: no run is first
            names = " → ".join(path.name for path in (*chain[chain.index(key):], key))
            raise ConfigError(f"{pipeline_file}: its train section starts from itself through init_from ({names}); "
                              "name a train artifact id or a checkpoint file to start from")
        token = _PIPELINES_BEING_RESOLVED.set((*chain, key))
        try:
            config = TrainConfig.load(pipeline_file)
            reference = train_artifact_id(config, workspace) + (f":{pipeline_match['which']}" if pipeline_match["which"] else "")
        finally:
            _PIPELINES_BEING_RESOLVED.reset(token)
    train_match = _TRAIN_REFERENCE.fullmatch(reference)
    if not train_match or (len(train_match["id"]) < 16 and Path(reference).is_file()):  # a file named like an id's start
        path = Path(reference)
        if not path.is_file():
            raise ConfigError(
                f"checkpoint {reference!r}: no such file; give {EGO_MOTION!r}, a train artifact id (ID, ID:best, "
                "ID:last), a pipeline file with a train section, or a checkpoint path"
            )
        return CheckpointReference(path, path.name, None)
    train_artifact = workspace.store.find("train", train_match["id"])
    artifact_id = train_artifact.name  # the whole id, also when its start was given
    which = train_match["which"] or "best"
    path = train_artifact / "checkpoints" / f"{which}.pt"
    if not path.is_file():
        raise ConfigError(f"{path}: train artifact {artifact_id} has no {which} checkpoint yet (train it first)")
    config_file = train_artifact / "config.json"
    trained = checked_input(train_artifact, workspace, f"deflow-pipeline train --config <its pipeline file> (its config: {config_file})")
    recorded = [entry for entry in trained.manifest.files if entry.path == f"checkpoints/{which}.pt"]
    if recorded and (problem := recorded[0].problem(train_artifact)):  # an incomplete run's checkpoint is not recorded
        raise InputError(path, f"{problem}: run `deflow-pipeline verify {artifact_id}` and train again")
    name = run_name(train_artifact)
    return CheckpointReference(path, f"{name or artifact_id}:{which}", train_artifact, named=name is not None)


@dataclass(frozen=True)
class PredictorReference:
    """A predictor as a reference names it, read without torch (its checkpoint's header, not its weights):
    ``identity`` is what artifact ids hash for it (what it is, not how it was named)."""

    name: str  # short label for tables: "ego-motion", "demo:best", "deflow@0944158d22772b7a:best", a file name
    identity: dict[str, Any]
    checkpoint: Path | None  # None: the ego-motion baseline
    train_artifact: Path | None  # the run that made the checkpoint, when known (for training curves)
    model_config: ModelConfig | DeltaFlowConfig | None = None
    points_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # subtracted from points before the model

    @property
    def grid_xy_m(self) -> tuple[float, float, float, float] | None:
        """The model's grid in x-y (x_min, x_max, y_min, y_max; metres, ego frame t1); None for the baseline."""
        if self.model_config is None:
            return None
        x_min, y_min, _, x_max, y_max, _ = self.model_config.point_cloud_range_m
        dx, dy, _ = self.points_offset_m
        return (x_min + dx, x_max + dx, y_min + dy, y_max + dy)


def describe_predictor(reference: str, workspace: Workspace | None = None, data_frame: str = "ego") -> PredictorReference:
    """The predictor a reference names (the baseline, a train artifact, a pipeline file, a file), its checkpoint's
    content checked against what its training recorded; ``inference.predictor.resolve_predictor`` loads the model.
    ``data_frame``: the frame of the points it will be given (:func:`data_points_frame`), for its offset."""
    workspace = workspace or Workspace.at()
    found = resolve_checkpoint(reference, workspace)
    if found.path is None:
        return PredictorReference(EGO_MOTION, {"kind": EGO_MOTION}, None, None)
    header = read_checkpoint_header(found.path)
    train_artifact = found.train_artifact
    if train_artifact is None and header.source.get("kind") == "train" and header.source.get("artifact_id"):
        candidate = workspace.store.root / "train" / str(header.source["artifact_id"])  # a file its own record names
        train_artifact = candidate if (candidate / "manifest.json").is_file() else None
    try:
        model_config = parse_model_config(header.model_config)
    except ValidationError as error:
        raise InputError(found.path, format_validation_error(error, "model_config")) from None
    sha256 = file_sha256(found.path)
    if found.train_artifact is not None:
        _require_recorded_content(found.path, found.train_artifact, sha256)
    identity = {"kind": "checkpoint", "sha256": sha256, "model_config": header.model_config, "points_frame": header.points_frame}
    kind = model_config.label
    return PredictorReference(found.label if found.named else f"{kind}@{found.label}", identity, found.path, train_artifact,
                              model_config, points_offset_m(header.points_frame, data_frame))


def _require_recorded_content(path: Path, train_artifact: Path, sha256: str) -> None:
    """The checkpoint's content is what its training recorded: the id of what it predicts hashes the file,
    which a flipped bit (same size, same time: the cheap check passes) would change silently."""
    manifest = read_manifest_file(train_artifact / "manifest.json")
    relative = path.relative_to(train_artifact).as_posix()
    recorded = [entry.sha256 for entry in manifest.files if entry.path == relative]
    if recorded and recorded[0] != sha256:
        raise InputError(path, f"content changed since the training wrote it (SHA-256 {sha256[:12]}…, {recorded[0][:12]}… "
                               f"recorded): run `deflow-pipeline verify {train_artifact.name}`, then train it again")


def run_name(train_artifact: Path) -> str | None:
    """The readable name a train artifact's config gives its run (``TrainConfig.name``), if any."""
    try:
        value = json.loads((train_artifact / RUN_CONFIG_FILE).read_text())["train"].get("name")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return str(value) if value else None


__all__ = [
    "PIPELINE_REFERENCE", "RESOLVE", "CheckpointReference", "PredictorReference", "Request", "checked_input",
    "describe_predictor", "evaluated_infer_config", "find_preprocessed", "init_checkpoint", "resolve_checkpoint",
    "resolve_data", "resolve_eval", "resolve_infer", "resolve_preprocess", "resolve_pseudolabel", "resolve_synth",
    "resolve_train", "run_name", "train_artifact_id",
]  # fmt: skip
