"""Learning-rate schedules as pure functions of the step, so a resumed run's rates are an uninterrupted one's by
construction: the authors' options (constant, linear warmup then cosine, step decay), stepped per epoch as theirs.
"""

from __future__ import annotations

import math

from deflow_pipeline.settings.training import ScheduleConfig


def learning_rate_at(step: int, steps_per_epoch: int, epochs: int, base_lr: float, schedule: ScheduleConfig) -> float:
    """The rate of optimizer step ``step`` (0-based) of ``epochs`` epochs of ``steps_per_epoch`` steps. warmup_cosine (the
    authors' WarmupCosLR): ``lr·(e + 1)/W`` for epoch e < W, then ``floor + (lr − floor)·(1 + cos(π·(e − W)/(E − W)))/2``;
    step: ``lr · gamma^⌊e / step_epochs⌋``."""
    epoch = step // max(1, steps_per_epoch)
    if schedule.kind == "constant":
        return base_lr
    if schedule.kind == "step":
        return base_lr * schedule.gamma ** (epoch // schedule.step_epochs)
    warmup = schedule.warmup_epochs
    if epoch < warmup:
        return base_lr * (epoch + 1) / warmup
    floor = schedule.min_ratio * base_lr
    span = max(1, epochs - warmup)
    return floor + (base_lr - floor) * (1 + math.cos(math.pi * (epoch - warmup) / span)) / 2


__all__ = ["learning_rate_at"]
