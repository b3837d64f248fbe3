"""Validation during training: score the model (deflow_pipeline.training.validation), log the row, keep best.pt."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from deflow_pipeline.batches import PairDataset
from deflow_pipeline.devices import Distributed
from deflow_pipeline.metrics.selection import improves
from deflow_pipeline.model.registry import FlowModel
from deflow_pipeline.progress import ProgressMode
from deflow_pipeline.training.checkpointer import Checkpointer, TrainState
from deflow_pipeline.training.run_log import RunLog
from deflow_pipeline.training.validation import validate


@dataclass(frozen=True)
class Validator:
    """One run's validation: its pairs, the metric best.pt is kept by, and where results go."""

    dataset: PairDataset
    positions: list[int]  # the dataset positions validated
    best_metric: str
    batch_size: int
    workers: int
    progress: ProgressMode
    progress_interval_s: float
    steps_per_epoch: int

    def __call__(self, model: FlowModel, state: TrainState, device: torch.device, ctx: Distributed,
                 checkpointer: Checkpointer, run_log: RunLog | None, stopped: Callable[[], bool]) -> bool:
        """Validate at ``state.step`` on every rank, log it, keep best.pt if it improves; False when a signal
        stopped it (nothing recorded then)."""
        metrics = validate(model, self.dataset, self.positions, device, ctx, self.batch_size, self.workers,
                           self.progress, self.progress_interval_s, stopped)
        if metrics is None:
            return False
        state.last_validated = state.step
        if run_log is not None:  # rank 0
            epoch = max(0, state.step - 1) // self.steps_per_epoch
            run_log.row({"kind": "val", "step": state.step, "epoch": epoch, "pairs": len(self.positions), **metrics})
            value = metrics.get(self.best_metric, math.nan)
            if improves(value, state.best_value, self.best_metric):  # the rule every report marks best.pt by
                state.best_value = None if math.isnan(value) else value
                checkpointer.save_best(model, state.step, **{self.best_metric: state.best_value})
            run_log.curves("val", metrics, state.step)
        ctx.barrier()
        return True


__all__ = ["Validator"]
