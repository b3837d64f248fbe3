"""What each stage makes: its config (plain, validated data) and the identity of the artifact it writes.

An artifact id hashes the config, the inputs' identity and the files' schema version (``store.ArtifactSpec``).
These live below the stages, so anything that names an artifact (a reference, a submission, a report) computes
the stage's id without importing it. Also here: the ``config.json`` records train and infer write, saying what
their references resolved to.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from deflow_pipeline.config import NAME_LIMIT, StageConfig, StrictModel, content_hash
from deflow_pipeline.datasets import Dataset
from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.model.config import AnyModelConfig, InvalidPoints, LossName, ModelConfig, WeightInit
from deflow_pipeline.settings.formats import (
    BOUNDING_BOX_EXPANSION_M,
    DEFAULT_COMPRESSION,
    PAIRS_SCHEMA_VERSION,
    PREDICTIONS_SCHEMA_VERSION,
    PSEUDOLABELS_SCHEMA_VERSION,
    Compression,
)
from deflow_pipeline.settings.metric_names import MetricName
from deflow_pipeline.settings.pseudolabels import ClusterSettings, DufomapSettings
from deflow_pipeline.settings.training import AugmentConfig, BestMetric, ScheduleConfig, Subset, TrackingConfig
from deflow_pipeline.store import ArtifactSpec, InputArtifact, file_sha256, json_safe, write_json
from deflow_pipeline.version import library_versions, package_version

TRAIN_SCHEMA_VERSION = 1
EVAL_SCHEMA_VERSION = 3  # 3: the 2024 metric, error by distance in 1 m bins, submissions and annotation files
#: The ego-motion-only predictor: zero residual flow. Every eval report shows it beside the runs.
EGO_MOTION = "ego-motion"
RUN_CONFIG_FILE = "config.json"


# -- synth -------------------------------------------------------------------------------------------------


class SynthRequest(StageConfig):
    """Which synthetic dataset to generate; its settings are the dataset's ``generator`` entry in the data
    manifest (so there is no ``synth:`` section in a pipeline file)."""

    dataset: str


# -- preprocess --------------------------------------------------------------------------------------------


class PreprocessConfig(StageConfig):
    """What the preprocess stage makes. Every key is part of the artifact id."""

    section = "preprocess"

    dataset: str = Field(min_length=1, description="a dataset declared in data_manifest.yaml")
    split: str = Field(min_length=1)
    ground_height_threshold_m: float = Field(0.3, gt=0, le=5, description="av2's ground rule: ground if |z - h(x, y)| <= "
                                             "this or below the surface (av2: 0.3 m)")
    cuboid_expansion_m: float = Field(BOUNDING_BOX_EXPANSION_M, ge=0, le=5, description="cuboid enlargement in length and "
                                      "width before the interior test (av2: 0.2 m)")
    nonfinite_points: Literal["drop", "error"] = Field("drop", description="points with NaN/inf coordinates: dropped and "
                                                       "counted per sweep, or the log fails")
    compression: Compression = Field(DEFAULT_COMPRESSION, description="the files' codec (bench/codecs.py compares them)")
    compression_level: int = Field(1, ge=1, le=9, description="gzip's level only")


def preprocess_spec(config: PreprocessConfig, dataset: Dataset) -> ArtifactSpec:
    """The identity of the artifact that ``config`` makes from ``dataset``."""
    return ArtifactSpec(
        stage="preprocess",
        config=config.to_dict(),
        inputs={"dataset": dataset.identity(config.split)},
        schema_version=PAIRS_SCHEMA_VERSION,
    )


# -- pseudolabel -------------------------------------------------------------------------------------------


class PseudolabelConfig(StageConfig):
    """SeFlow's pseudo-labels of a preprocess artifact (any split, labelled or not), from its whole sweeps.

    Every key but ``dufomap_threads`` is part of the artifact id."""

    section = "pseudolabel"
    not_in_identity = ("dufomap_threads",)

    data: str = Field(description="a preprocess artifact id, or DATASET/SPLIT (default preprocess settings)")
    dufomap: DufomapSettings = Field(default_factory=DufomapSettings)
    clustering: ClusterSettings = Field(default_factory=ClusterSettings)
    min_sweeps: int = Field(5, ge=2, description="a log with fewer sweeps fails: its map cannot tell moving from static")
    dufomap_threads: int = Field(1, ge=0, le=256, description="DUFOMap's threads per log (0: all cores)")


def pseudolabel_spec(config: PseudolabelConfig, data: InputArtifact) -> ArtifactSpec:
    """The identity of the pseudo-labels ``config`` makes from a preprocess artifact (by id and content)."""
    settings = {key: value for key, value in config.identity().items() if key != "data"}
    return ArtifactSpec(
        stage="pseudolabel",
        config=settings,
        inputs={"data": data.id, "data_content": data.digest, "dufomap": package_version("dufomap"),
                "hdbscan": package_version("hdbscan")},
        schema_version=PSEUDOLABELS_SCHEMA_VERSION,
    )


class SeFlowLossConfig(StrictModel):
    """SeFlow's loss: its four terms' weights (all 1 in the reference), the chamfer truncation, the dynamic gate."""

    chamfer: float = Field(1.0, ge=0)
    dynamic_chamfer: float = Field(1.0, ge=0)
    static: float = Field(1.0, ge=0)
    cluster: float = Field(1.0, ge=0)
    truncate_m: float = Field(2.0, gt=0, description="chamfer distances above this are dropped (2 m: 20 m/s)")
    dynamic_gate_points: int = Field(256, ge=0, description="dynamic terms only when both sweeps have more dynamic points")


# -- train -------------------------------------------------------------------------------------------------


class TrainConfig(StageConfig):
    """What is trained, on what, how. Every key but ``tracking`` (where curves go) and ``name`` is part of the
    artifact id."""

    section = "train"
    not_in_identity = ("tracking", "name")

    name: str | None = Field(None, min_length=1, max_length=NAME_LIMIT, description="a readable name for reports (not in the id)")
    train_data: str = Field(description="a preprocess artifact id, or DATASET/SPLIT (default preprocess settings)")
    val_data: str | None = Field(None, description="as train_data; None: no validation, last.pt is also best.pt")
    model: AnyModelConfig = Field(default_factory=ModelConfig)
    loss: LossName = "deflow"
    learning_rate: float = Field(2e-4, gt=0, le=1)
    weight_decay: float = Field(0.0, ge=0)
    epochs: int = Field(15, ge=1, le=100_000)
    max_steps: int | None = Field(None, ge=1, le=100_000_000, description="stop after this many optimizer steps (smoke runs)")
    effective_batch_size: int = Field(16, ge=1, description="pairs per optimizer step, over all devices")
    batch_size_per_device: int = Field(4, ge=1)
    grad_clip_norm: float | None = Field(0.3125, gt=0, description="max gradient norm of the mean per-pair loss "
                                         "(the authors' 5.0 on the sum of 16 pairs = 0.3125)")
    #: Lightning's gradient_clip_val, as the authors' DeltaFlow recipes set it: the gradient of the sum of a device's
    #: windows is batch_size_per_device × the mean's, so this clips the mean at this / batch_size_per_device.
    grad_clip_sum_norm: float | None = Field(None, gt=0, description="the authors' clip on the gradient of the sum of each "
                                             "device's windows (5.0 in their recipes); replaces grad_clip_norm")
    weight_init: WeightInit = Field("xavier_uniform", description="xavier_uniform (the authors': zero biases, GRU gates "
                                    "as PyTorch builds them) or pytorch (PyTorch's defaults)")
    sync_batchnorm: bool = Field(True, description="under DDP on GPUs, BatchNorm statistics over all devices (as the "
                                 "authors); torch's SyncBatchNorm runs on GPUs only, so CPU (gloo) runs keep per-device ones")
    invalid_points: InvalidPoints = Field("zero_residual", description="points whose track ends at t0: in the loss with "
                                          "a residual label of 0 (the authors'), or excluded as av2's metric does")
    train_windows: Literal["whole", "padded"] = Field("whole", description="whole: windows inside a log (the authors'); "
                                                      "padded: every pair, history repeated at a log's start as in eval")
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    init_from: str | None = Field(None, description="fine-tune from this checkpoint (path, train id, pipeline file)")
    seed: int = Field(0, ge=0, lt=2**32, description="numpy's and torch's seeds are 32-bit")
    checkpoint_every_steps: int = Field(200, ge=1)
    log_every_steps: int = Field(10, ge=1)
    best_metric: BestMetric = Field(MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE, description="the validation metric that "
                                    "picks best.pt (the authors': the 2024 challenge's mean dynamic normalized EPE)")
    bf16: bool = Field(False, description="bfloat16 autocast on CUDA (ignored on CPU)")
    val_every_epochs: int = Field(1, ge=1, description="validate at the end of every Nth epoch (and after the last step)")
    val_every_steps: int | None = Field(None, ge=1, description="validate every N optimizer steps instead of at epoch ends")
    val_subset: Subset = Field(Subset.OFFICIAL, description="official: av2's every-5th-pair subset, as eval scores it")
    val_batch_size: int = Field(4, ge=1, description="pairs per forward pass in validation, per device")
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    pseudolabels: str | None = Field(None, description="loss seflow: pseudolabel artifact id (None: default settings)")
    seflow: SeFlowLossConfig = Field(default_factory=lambda: SeFlowLossConfig())

    def identity(self) -> dict[str, Any]:
        """Every key but tracking; the SeFlow keys only for a SeFlow run, a schedule and augmentation only when
        used; ``init_from`` by content (the spec's ``init`` input), not by path."""
        found = super().identity()
        if self.loss != "seflow":
            found.pop("pseudolabels", None)
            found.pop("seflow", None)
        if self.schedule.kind == "constant":
            found.pop("schedule", None)
        if not self.augment.enabled:
            found.pop("augment", None)
        found.pop("init_from", None)
        if self.grad_clip_sum_norm is None:
            found.pop("grad_clip_sum_norm", None)
        else:  # the bound in use is the sum rule's; the default grad_clip_norm is not read
            found.pop("grad_clip_norm", None)
        if self.train_windows == "whole":
            found.pop("train_windows", None)
        return found

    @property
    def clip_norm_of_mean(self) -> float | None:
        """The largest gradient norm of the mean per-pair loss the loop allows (None: no clipping)."""
        if self.grad_clip_sum_norm is not None:
            return self.grad_clip_sum_norm / self.batch_size_per_device
        return self.grad_clip_norm

    def accumulation_for(self, world_size: int) -> int:
        """Micro-batches per optimizer step on each of ``world_size`` ranks; a ConfigError when the effective batch
        is not a whole number of ``batch_size_per_device × world_size`` (the run and a SLURM submission ask this)."""
        per_step = self.batch_size_per_device * world_size
        if self.effective_batch_size % per_step:
            raise ConfigError(
                f"effective_batch_size {self.effective_batch_size} is not a multiple of batch_size_per_device "
                f"{self.batch_size_per_device} × {world_size} device(s) = {per_step}: set effective_batch_size to a "
                f"multiple of {per_step} (e.g. --set effective_batch_size={per_step * max(1, round(self.effective_batch_size / per_step))})"
            )
        return self.effective_batch_size // per_step

    @model_validator(mode="after")
    def _batches(self) -> TrainConfig:
        if self.effective_batch_size % self.batch_size_per_device:
            raise ValueError(
                f"effective_batch_size {self.effective_batch_size} is not a multiple of "
                f"batch_size_per_device {self.batch_size_per_device}"
            )
        if self.grad_clip_sum_norm is not None and "grad_clip_norm" in self.model_fields_set:
            raise ValueError("set grad_clip_sum_norm (the authors' bound on the sum of each device's windows) or grad_clip_norm "
                             "(a bound on the mean loss), not both")
        if self.train_windows == "padded" and self.model.num_frames <= 2:
            raise ValueError(f"train_windows: padded pads the history of windows of more than 2 frames; this model reads "
                             f"{self.model.num_frames}")
        if self.val_every_steps is not None and self.val_every_epochs != 1:
            raise ValueError("set val_every_steps or val_every_epochs, not both")
        if self.pseudolabels is not None and self.loss != "seflow":
            raise ValueError(f"pseudolabels are read by loss: seflow only (this config's loss is {self.loss})")
        if self.schedule.kind == "warmup_cosine" and self.schedule.warmup_epochs >= self.epochs:
            raise ValueError(f"schedule.warmup_epochs {self.schedule.warmup_epochs} is not shorter than the run's epochs "
                             f"{self.epochs}: the rate would never reach learning_rate nor decay")
        return self

    def validates_after(self, steps_done: int, steps_per_epoch: int, total_steps: int) -> bool:
        """Whether a validation follows optimizer step ``steps_done`` (1-based): always after the last one."""
        if steps_done == total_steps:
            return True
        if self.val_every_steps is not None:
            return steps_done % self.val_every_steps == 0
        return steps_done % (steps_per_epoch * self.val_every_epochs) == 0


def train_spec(
    config: TrainConfig, train: InputArtifact, val: InputArtifact | None, pseudolabels: InputArtifact | None = None,
    init_sha256: str | None = None,
) -> ArtifactSpec:
    """The identity of the model ``config`` trains on these preprocess artifacts (by id and content), on these
    pseudo-labels for a SeFlow run, and from the checkpoint of this SHA-256 when fine-tuning."""
    inputs = {"train": train.id, "val": val.id if val else None,
              "train_content": train.digest, "val_content": val.digest if val else None}
    if pseudolabels is not None:
        inputs.update(pseudolabels=pseudolabels.id, pseudolabels_content=pseudolabels.digest)
    if init_sha256 is not None:
        inputs.update(init_sha256=init_sha256)
    return ArtifactSpec(stage="train", config=config.identity(), inputs=inputs, schema_version=TRAIN_SCHEMA_VERSION)


@dataclass(frozen=True)
class TrainRunConfig:
    """A train artifact's ``config.json``: its config, and what its data references resolved to."""

    config: dict[str, Any]
    train_artifact: str  # the folder read (a node-local copy when staged)
    val_artifact: str | None
    world_size: int
    accumulation_steps: int
    device: str

    def write(self, artifact_path: Path) -> None:
        write_json(artifact_path / RUN_CONFIG_FILE, {"train": self.config, "resolved": {
            "train_artifact": self.train_artifact, "val_artifact": self.val_artifact, "world_size": self.world_size,
            "accumulation_steps": self.accumulation_steps, "device": self.device}})


# -- infer -------------------------------------------------------------------------------------------------


class InferConfig(StageConfig):
    """What is predicted, from what. Every key but own_masks is part of the artifact id (the references by what they
    resolve to)."""

    section = "infer"
    not_in_identity = ("own_masks",)  # it permits packing against our masks; the masks used are mask_file's

    data: str = Field(description="a preprocess artifact id, or DATASET/SPLIT (default preprocess settings)")
    checkpoint: str = Field(description="ego-motion, a train artifact id (ID, ID:best, ID:last) or a checkpoint file")
    full_flow: bool = Field(True, description="also store AV2's full flow of every raw point of t0 (from the store's whole sweeps)")
    submission: bool = Field(True, description="write the AV2 challenge submission files and submission.zip")
    mask_file: str | None = Field(None, description="the official av2 mask archive (test split); default: our masks")
    subset: Subset = Field(Subset.ALL, description="all: every pair; official: only av2's every-5th pairs of the split (what an "
                                                 "official-subset eval scores), and the submission's")
    own_masks: bool = Field(False, description="an unlabelled (test) split without mask_file: pack submission.zip against "
                                               "this project's own masks, for a local check; the leaderboard's are the official ones")


def infer_spec(config: InferConfig, data: InputArtifact, predictor_identity: dict[str, Any], mask_sha256: str | None) -> ArtifactSpec:
    """The identity of the predictions of one predictor (by what it is, not how it was named) on one artifact."""
    # The references by what they resolve to. Every pair (the default) is what every infer artifact held before the
    # subset existed: its id stays.
    settings = {key: value for key, value in config.identity().items() if key not in ("data", "checkpoint", "mask_file")
                and not (key == "subset" and value == Subset.ALL)}
    return ArtifactSpec(
        stage="infer",
        config=settings,
        inputs={"data": data.id, "data_content": data.digest, "predictor": predictor_identity, "mask_file_sha256": mask_sha256},
        schema_version=PREDICTIONS_SCHEMA_VERSION,
    )


@dataclass(frozen=True)
class InferRunConfig:
    """An infer artifact's ``config.json``: its config, and what its references resolved to."""

    config: dict[str, Any]
    data_artifact: str
    predictor: str  # the predictor's label in tables
    predictor_identity: dict[str, Any]
    train_artifact: str | None  # the run that made the checkpoint, when known

    def to_json(self) -> dict[str, Any]:
        return {"infer": self.config, "resolved": {
            "data_artifact": self.data_artifact, "predictor": self.predictor, "predictor_identity": self.predictor_identity,
            "train_artifact": self.train_artifact}}

    def write_if_changed(self, artifact_path: Path) -> None:
        """Write config.json unless it already says this (a finished artifact needs no write access)."""
        path = artifact_path / RUN_CONFIG_FILE
        with contextlib.suppress(OSError, ValueError):  # unreadable: rewritten below
            if json.loads(path.read_text()) == json_safe(self.to_json()):
                return
        write_json(path, self.to_json())


# -- eval --------------------------------------------------------------------------------------------------


class EvalConfig(StageConfig):
    """What is evaluated, on what, and how the report shows it.

    The metrics' keys (data, runs, submissions, annotations, subset) make the artifact id; the presentation's
    (name, bev_pairs, distance_bin_m, distance_max_m) do not: changing one redraws the report from the stored metrics.
    """

    section = "eval"
    not_in_identity = ("bev_pairs", "distance_bin_m", "distance_max_m", "name")

    name: str | None = Field(None, min_length=1, max_length=NAME_LIMIT,
                             description="a readable name for listings and comparisons (not in the id); default: its pipeline file's")
    data: str = Field(description="a labelled preprocess artifact id, or DATASET/SPLIT")
    runs: list[str] = Field(default_factory=list, description="predictor references; the ego-motion baseline is always added")
    submissions: list[str] = Field(default_factory=list, description="submission archives in av2's format (.zip), evaluated beside the runs")
    annotations: str | None = Field(None, description="a folder of av2's annotation files: the 2023 metrics' ground truth "
                                                      "and frames instead of the data's own")
    subset: Subset = Field(Subset.OFFICIAL, description="official: av2's every-5th-pair subset")
    distance_bin_m: int = Field(5, ge=1, le=50, description="bin width of the error-against-distance figure (whole metres)")
    distance_max_m: int = Field(50, ge=5, le=300, description="its x axis (av2 scores |x|, |y| <= 50 m)")
    bev_pairs: int = Field(2, ge=0, le=20, description="pairs drawn as bird's-eye-view flow images")

    @field_validator("runs", "submissions")
    @classmethod
    def _unique(cls, values: list[str]) -> list[str]:
        if len(set(values)) != len(values):
            raise ValueError("lists an entry twice")
        return values

    @field_validator("submissions")
    @classmethod
    def _distinct_names(cls, values: list[str]) -> list[str]:
        names = [Path(value).name for value in values]
        if len(set(names)) != len(names):
            raise ValueError("two submissions have the same file name: the report names runs by it")
        return values

    @property
    def all_runs(self) -> list[str]:
        return [EGO_MOTION] + [run for run in self.runs if run != EGO_MOTION]

    def presentation(self) -> dict[str, Any]:
        """The settings that only change how the report shows the metrics."""
        return {key: value for key, value in self.to_dict().items() if key in self.not_in_identity}


def eval_spec(config: EvalConfig, data: InputArtifact, infer_paths: list[Path]) -> ArtifactSpec:
    """The identity of an evaluation of these infer artifacts and submissions against labelled data: a set, so the
    order the runs are named in changes no id (the artifact lists them in the order that first made it).

    Submissions and annotation files count by content (their SHA-256), not by where they lie.
    """
    paths = ("data", "runs", "submissions", "annotations")
    settings = {key: value for key, value in config.identity().items() if key not in paths}
    return ArtifactSpec(
        stage="eval",
        config=settings,
        inputs={"data": data.id, "data_content": data.digest, "predictions": sorted(path.name for path in infer_paths),
                "submissions": sorted(_file_digest(Path(path), "submission archive") for path in config.submissions),
                "annotations": None if config.annotations is None else _folder_digest(Path(config.annotations)),
                "av2": library_versions()["av2"]},  # the metric code is av2's: its version is part of the meaning
        schema_version=EVAL_SCHEMA_VERSION,
    )


def _file_digest(path: Path, what: str) -> str:
    if not path.is_file():
        raise InputError(path, f"{what} not found")
    return file_sha256(path)


def _folder_digest(path: Path) -> str:
    """One hash of every feather file under a folder: names and contents."""
    if not path.is_dir():
        raise InputError(path, "annotations folder not found (av2's make_annotation_files output)")
    files = sorted(path.rglob("*.feather"))
    return content_hash([[file.relative_to(path).as_posix(), file_sha256(file)] for file in files], length=64)


__all__ = [
    "EGO_MOTION", "EvalConfig", "InferConfig", "InferRunConfig", "PreprocessConfig", "PseudolabelConfig", "SeFlowLossConfig",
    "SynthRequest", "TrainConfig", "TrainRunConfig", "eval_spec", "infer_spec", "preprocess_spec", "pseudolabel_spec",
    "train_spec"
]  # fmt: skip
