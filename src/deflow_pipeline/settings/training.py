"""The train stage's settings that are not the network's (that is model/config.py): augmentation, the
learning-rate schedule, how validation is run and which of its metrics keeps best.pt, and experiment tracking."""

from __future__ import annotations

from enum import StrEnum
from typing import Final, Literal

from pydantic import Field, model_validator

from deflow_pipeline.config import StrictModel
from deflow_pipeline.settings.metric_names import MetricName


class Subset(StrEnum):
    """Which pairs of a split are scored (validation and eval alike): av2's every-5th-pair subset, or every pair."""

    OFFICIAL = "official"
    ALL = "all"


#: The mean dynamic normalized EPE as validation reports it beside av2's metric names (lower is better).
BUCKETED_METRIC: Final[str] = MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE.value
#: The validation metrics best.pt can be chosen by, and which way is better: the 2024 challenge's, av2's.
LOWER_IS_BETTER: dict[str, bool] = {BUCKETED_METRIC: True, MetricName.EPE_3WAY: True, MetricName.DYNAMIC_IOU: False}
#: What ``best_metric`` accepts: a config writes the name (pydantic reads it as the member).
BestMetric = Literal[MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE, MetricName.EPE_3WAY, MetricName.DYNAMIC_IOU]


class AugmentConfig(StrictModel):
    """The train config's ``augment:`` section (part of the train id only when something is on)."""

    height_p: float = Field(0.0, ge=0, le=1, description="probability of a random height shift per pair (authors': 0.8)")
    #: The authors' range: up more than down, since some datasets' origin sits near the ground (their note).
    height_range_m: tuple[float, float] = Field((-0.5, 2.0), description="the shift is uniform in [low, high] (m; authors': -0.5, 2.0)")
    flip_p: float = Field(0.0, ge=0, le=1, description="probability of mirroring x, and of mirroring y, per pair (authors': 0.2)")
    jitter_sigma_m: float = Field(0.0, ge=0, le=0.5, description="Gaussian noise on every point (m; authors': 0.01)")
    jitter_clip_m: float = Field(0.05, gt=0, le=0.5, description="each noise component clipped to ±this (m; authors': 0.05)")

    @model_validator(mode="after")
    def _height_range(self) -> AugmentConfig:
        low, high = self.height_range_m
        if not (-5 <= low < high <= 5):
            raise ValueError(f"augment.height_range_m [{low:g}, {high:g}] must be [low, high] with low < high, within ±5 m")
        return self

    @property
    def enabled(self) -> bool:
        return self.height_p > 0 or self.flip_p > 0 or self.jitter_sigma_m > 0


ScheduleKind = Literal["constant", "warmup_cosine", "step"]


class ScheduleConfig(StrictModel):
    """The train config's ``schedule:`` section (part of the train id only when ``kind`` is not constant)."""

    kind: ScheduleKind = Field("constant", description="constant | warmup_cosine | step")
    warmup_epochs: int = Field(1, ge=0, description="warmup_cosine: epochs of linear warmup (epoch e < W: lr·(e+1)/W)")
    min_ratio: float = Field(0.0, ge=0, le=1, description="warmup_cosine: the last epoch's floor / learning_rate")
    step_epochs: int = Field(5, ge=1, description="step: multiply the rate by gamma every this many epochs")
    gamma: float = Field(0.1, gt=0, le=1, description="step: the decay factor")


class TrackingConfig(StrictModel):
    """Where a training's curves go, besides ``metrics.jsonl`` (a train config's ``tracking:`` section)."""

    tensorboard: bool = False
    wandb: bool = False
    wandb_project: str = Field("deflow-pipeline", min_length=1)
    #: offline: written to the artifact's wandb/ folder, synced later; online needs network and a login.
    wandb_mode: Literal["offline", "online"] = "offline"
    #: Shown in both trackers; default: loss, decoder, voxel size and the artifact id (e.g. deflow-gru4-0.2m-1a2b3c4d).
    run_name: str | None = Field(None, min_length=1)

    @property
    def enabled(self) -> bool:
        return self.tensorboard or self.wandb


__all__ = ["BUCKETED_METRIC", "LOWER_IS_BETTER", "AugmentConfig", "BestMetric", "ScheduleConfig", "ScheduleKind", "TrackingConfig",
           "Subset"]
