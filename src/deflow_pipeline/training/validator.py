"""Validation during training: score the model (deflow_pipeline.training.validation), log the row, keep best.pt."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass

import torch

from deflow_pipeline.batches import PairDataset
from deflow_pipeline.devices import Distributed
from deflow_pipeline.metrics.selection import improves
from deflow_pipeline.model.registry import FlowModel
from deflow_pipeline.progress import ProgressMode
from deflow_pipeline.settings.metric_names import MetricName
from deflow_pipeline.training.checkpointer import Checkpointer, TrainState
from deflow_pipeline.training.run_log import RunLog
from deflow_pipeline.training.validation import validate

#: What a validation line shows: (metrics.jsonl key, short name).
SHOWN = ((MetricName.EPE_3WAY, "EPE 3-way"), (MetricName.EPE_FOREGROUND_DYNAMIC, "FD"), (MetricName.DYNAMIC_IOU, "Dynamic IoU"),
         (MetricName.BUCKETED_DYNAMIC_NORMALIZED_EPE, "bucketed"))


def validation_line(step: int, metrics: dict[str, float], best_metric: str, improved: bool) -> str:
    """``[validate] step 40: EPE 3-way 0.1858, FD 0.4752, Dynamic IoU 0.583, bucketed 0.905; best.pt saved``."""
    shown = ", ".join(f"{label} {metrics[key]:.4f}" for key, label in SHOWN if isinstance(metrics.get(key), float)
                      and not math.isnan(metrics[key]))
    return f"[validate] step {step}: {shown or 'no metric defined'}; " + (f"best.pt saved (best {best_metric})" if improved else "best.pt kept")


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
            improved = improves(value, state.best_value, self.best_metric)
            if improved:  # the rule every report marks best.pt by
                state.best_value = None if math.isnan(value) else value
                checkpointer.save_best(model, state.step, **{self.best_metric: state.best_value})
            run_log.curves("val", metrics, state.step)
            if self.progress != "off":  # the figures where they are made, not only in metrics.jsonl
                print(validation_line(state.step, metrics, self.best_metric, improved), file=sys.stderr, flush=True)
        ctx.barrier()
        return True


__all__ = ["Validator"]
