"""Learning-rate schedules: the learning rate of every optimizer step as a pure function of the step.

A pure function (no scheduler object with state) makes a resumed run's learning rates those of an
uninterrupted one by construction. The schedules are the authors' options (OpenSceneFlow): constant (their
DeFlow recipe), linear warmup then cosine annealing, and step decay, all stepped **per epoch** as theirs are:
the rate is constant within an epoch.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

ScheduleKind = Literal["constant", "warmup_cosine", "step"]


class ScheduleConfig(BaseModel):
    """The train config's ``schedule:`` section (part of the train id only when ``kind`` is not constant)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: ScheduleKind = Field("constant", description="constant | warmup_cosine | step")
    warmup_epochs: int = Field(1, ge=0, description="warmup_cosine: epochs of linear warmup")
    warmup_start_ratio: float = Field(0.01, ge=0, le=1, description="warmup_cosine: first epoch's rate / learning_rate")
    min_ratio: float = Field(0.0, ge=0, le=1, description="warmup_cosine: the last epoch's floor / learning_rate")
    step_epochs: int = Field(5, ge=1, description="step: multiply the rate by gamma every this many epochs")
    gamma: float = Field(0.1, gt=0, le=1, description="step: the decay factor")


def learning_rate_at(step: int, steps_per_epoch: int, epochs: int, base_lr: float, schedule: ScheduleConfig) -> float:
    """The rate of optimizer step ``step`` (0-based) of a run of ``epochs`` epochs of ``steps_per_epoch`` steps.

    warmup_cosine: epoch e < W rises linearly from ``warmup_start_ratio·lr`` (e = 0) to ``lr`` (e = W); after
    it, ``floor + (lr − floor)·(1 + cos(π·(e − W)/(E − W)))/2``, so the last epoch is near the floor.
    step: ``lr · gamma^⌊e / step_epochs⌋``.
    """
    epoch = step // max(1, steps_per_epoch)
    if schedule.kind == "constant":
        return base_lr
    if schedule.kind == "step":
        return base_lr * schedule.gamma ** (epoch // schedule.step_epochs)
    warmup = schedule.warmup_epochs
    if epoch < warmup:
        start = schedule.warmup_start_ratio * base_lr
        return start + (base_lr - start) * epoch / warmup
    floor = schedule.min_ratio * base_lr
    span = max(1, epochs - warmup)
    return floor + (base_lr - floor) * (1 + math.cos(math.pi * (epoch - warmup) / span)) / 2


__all__ = ["ScheduleConfig", "ScheduleKind", "learning_rate_at"]
