"""The train stage's settings that are not the network's (that is model/config.py): augmentation, how
validation is run and which of its metrics keeps best.pt."""

from __future__ import annotations

from typing import Final, Literal

from pydantic import BaseModel, ConfigDict, Field

from deflow_pipeline.settings.metric_names import MetricName

#: Which validation pairs: every pair, or av2's every-5th-pair subset (as the eval stage uses).
ValSubset = Literal["official", "all"]

#: The mean dynamic normalized EPE as validation reports it beside av2's metric names (lower is better).
BUCKETED_METRIC: Final[str] = MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE.value
#: The validation metrics best.pt can be chosen by, and which way is better: the 2024 challenge's, av2's.
LOWER_IS_BETTER: dict[str, bool] = {BUCKETED_METRIC: True, MetricName.EPE_3WAY: True, MetricName.DYNAMIC_IOU: False}
#: What ``best_metric`` accepts: a config writes the name (pydantic reads it as the member).
BestMetric = Literal[MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE, MetricName.EPE_3WAY, MetricName.DYNAMIC_IOU]


class AugmentConfig(BaseModel):
    """The train config's ``augment:`` section (part of the train id only when something is on)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    height_p: float = Field(0.0, ge=0, le=1, description="probability of a random height shift per pair (authors': 0.8)")
    height_range_m: float = Field(0.5, gt=0, le=5, description="the shift is uniform in ±this (m)")
    flip_p: float = Field(0.0, ge=0, le=1, description="probability of mirroring x, and of mirroring y, per pair (authors': 0.2)")
    jitter_sigma_m: float = Field(0.0, ge=0, le=0.5, description="Gaussian noise on every point (m; authors': 0.01)")

    @property
    def enabled(self) -> bool:
        return self.height_p > 0 or self.flip_p > 0 or self.jitter_sigma_m > 0


__all__ = ["BUCKETED_METRIC", "LOWER_IS_BETTER", "AugmentConfig", "BestMetric", "ValSubset"]
