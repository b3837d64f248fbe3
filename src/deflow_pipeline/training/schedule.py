"""Learning-rate schedules: the learning rate of every optimizer step as a pure function of the step.

A pure function (no scheduler object with state) makes a resumed run's learning rates those of an
uninterrupted one by construction. The schedules are the authors' options (OpenSceneFlow): constant (their
DeFlow recipe), linear warmup then cosine annealing, and step decay, all stepped **per epoch** as theirs are:
the rate is constant within an epoch.
"""

from __future__ import annotations

import math

from deflow_pipeline.settings.training import ScheduleConfig


def learning_rate_at(step: int, steps_per_epoch: int, epochs: int, base_lr: float, schedule: ScheduleConfig) -> float:
    """The rate of optimizer step ``step`` (0-based) of a run of ``epochs`` epochs of ``steps_per_epoch`` steps.

    warmup_cosine: the authors' WarmupCosLR. Epoch e < W: ``lr·(e + 1)/W`` (W = 2: 0.5·lr, then lr); from e = W,
    ``floor + (lr − floor)·(1 + cos(π·(e − W)/(E − W)))/2``, so epoch W is at lr and the last near the floor.
    step: ``lr · gamma^⌊e / step_epochs⌋``.
    """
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
