"""The training loop: one function over an explicit setup, to be read top to bottom.

The train stage builds a :class:`LoopSetup` (model, optimizer, this rank's batches, the objective, checkpointer,
validation) and calls :func:`train_loop`. What differs between runs is in the setup, not in branches: DDP or not,
accumulation, a resumed or fine-tuned start, a supervised or self-supervised objective. Data order, learning rate
and augmentation follow from the step, so a resumed run takes an uninterrupted one's steps. SIGTERM or SIGUSR1 ends
it at the next step boundary, or within a batch of a validation, with last.pt saved.
"""

from __future__ import annotations

import contextlib
import logging
import math
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel

from deflow_pipeline.batches import PairBatch
from deflow_pipeline.devices import Distributed
from deflow_pipeline.errors import PipelineError
from deflow_pipeline.model.config import InvalidPoints, LossName
from deflow_pipeline.model.deflow import ModelOutput
from deflow_pipeline.model.losses import batch_loss, loss_targets
from deflow_pipeline.model.registry import FlowModel
from deflow_pipeline.model.seflow_loss import SeFlowWeights, seflow_batch_loss
from deflow_pipeline.model.voxelize import in_grid
from deflow_pipeline.progress import Progress
from deflow_pipeline.training.checkpointer import Checkpointer, TrainState
from deflow_pipeline.training.host_memory import peak_rss_mib, release_freed_memory
from deflow_pipeline.training.run_log import RunLog

#: A step whose loss or gradient is NaN/inf is skipped; this many in a row end the run with an error.
MAX_NONFINITE_STEPS_IN_A_ROW = 5
log = logging.getLogger(__name__)

#: (micro-batch on the device, the model's output) -> that micro-batch's loss (mean over its pairs).
Objective = Callable[[PairBatch, ModelOutput], Tensor]


def choose_objective(loss: LossName, model: FlowModel, invalid_points: InvalidPoints, seflow: Any) -> Objective:
    """The loss a run trains with, chosen once before the loop: a supervised loss on the flow labels, or SeFlow's
    on the pseudo-labels (``seflow``: the config's SeFlow settings)."""
    if loss == "seflow":
        weights = SeFlowWeights(seflow.chamfer, seflow.dynamic_chamfer, seflow.static, seflow.cluster)

        def self_supervised(batch: PairBatch, output: ModelOutput) -> Tensor:
            clusters = batch.require_clusters()
            return seflow_batch_loss(batch.pc0, output.flow_residual_m.float(), output.in_range, batch.pc0_batch, clusters.pc0,
                                     batch.pc1, in_grid(batch.pc1, model.grid), batch.pc1_batch, clusters.pc1, batch.batch_size,
                                     weights, seflow.truncate_m ** 2, seflow.dynamic_gate_points)

        return self_supervised

    def supervised(batch: PairBatch, output: ModelOutput) -> Tensor:
        labels = batch.require_labels()
        target, use = loss_targets(output.in_range, labels.flow_residual_m, labels.is_valid, invalid_points)
        return batch_loss(loss, output.flow_residual_m.float(), target, use, labels.category, batch.pc0_batch, batch.batch_size,
                          labels.instance)

    return supervised


@dataclass(frozen=True)
class LoopSetup:
    """Everything the loop reads, built once by the stage."""

    model: FlowModel  # the weights, on ``device``
    network: torch.nn.Module  # what a step calls: the model, under DDP with several processes, compiled if asked
    ddp: DistributedDataParallel | None
    optimizer: torch.optim.Optimizer
    objective: Objective
    micro_batches: Callable[[int, int], Iterator[PairBatch]]  # (epoch, position in it) -> this rank's micro-batches
    augment: Callable[[PairBatch, int, int], PairBatch]  # (micro-batch, step, micro-batch index over all ranks)
    learning_rate: Callable[[int], float]  # of the 0-based step
    checkpointer: Checkpointer
    validate: Callable[[TrainState, Callable[[], bool]], bool] | None  # (state, stopped?) -> False if a signal stopped it
    validates_after: Callable[[int], bool]  # (steps done) -> validate now?
    validate_first: bool  # fine-tuning: validate the starting weights (step 0)
    ctx: Distributed
    device: torch.device
    autocast: contextlib.AbstractContextManager[Any]
    accumulation: int  # micro-batches per optimizer step on each rank
    steps_per_epoch: int
    effective_batch: int
    total_steps: int
    log_every_steps: int
    checkpoint_every_steps: int
    grad_clip_norm: float | None
    run_log: RunLog | None  # rank 0's; None on the others
    bar: Progress
    data_path: Path  # named when the training diverges


class StopFlag:
    """Set by SIGTERM/SIGUSR1 (a cluster's preemption) or SIGINT (Ctrl-C); the loop saves and stops at the next
    step boundary and the command says how to resume (exit 75). A second Ctrl-C stops at once, as Python would."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopFlag:
        for number in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT):
            self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, number: int, frame: Any) -> None:
        if number == signal.SIGINT and self.signal is not None:
            raise KeyboardInterrupt
        self.signal = number

    def __exit__(self, *exc: Any) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)


def train_loop(s: LoopSetup, state: TrainState) -> str | None:
    """Train from ``state`` (changed in place) to ``s.total_steps``. None when done; else why it stopped (a
    signal), last.pt then holding the step it stopped at."""
    with StopFlag() as stop:
        stopped = lambda: stop.signal is not None  # noqa: E731

        def interrupted(in_validation: bool, save: bool = True) -> str:
            state.validation_pending = in_validation
            if save:
                s.checkpointer.save_last(s.model, s.optimizer, state)
            where = " during its validation" if in_validation else ""
            return f"stopped by a signal at step {state.step}/{s.total_steps}{where}; checkpoint saved"

        # A fine-tuning run validates its starting weights first (step 0); a run stopped in a validation redoes it.
        if s.validate is not None and (state.validation_pending or s.validate_first):
            if not s.validate(state, stopped):
                return interrupted(in_validation=True)
            state.validation_pending = False
            s.checkpointer.save_last(s.model, s.optimizer, state)
        state.validation_pending = False  # (also when there is no validation split to redo it on)
        micro: Iterator[PairBatch] | None = None
        for step in range(state.step, s.total_steps):  # step: the 0-based index of the optimizer step taken now
            epoch, position = divmod(step, s.steps_per_epoch)
            # Data: each epoch's seeded order, from the position a resumed run starts at.
            if micro is None or position == 0:
                micro = s.micro_batches(epoch, position)
            # Learning rate: a function of the step (the schedule), so a resumed run agrees.
            for group in s.optimizer.param_groups:
                group["lr"] = s.learning_rate(step)
            # Forward and backward over the micro-batches; gradients are all-reduced once, on the last of them.
            started = time.perf_counter()
            s.model.train()
            loss = 0.0
            for a in range(s.accumulation):
                batch = s.augment(next(micro), step, s.ctx.rank * s.accumulation + a).to(s.device)
                sync = s.ddp.no_sync() if (s.ddp is not None and a < s.accumulation - 1) else contextlib.nullcontext()
                with sync, s.autocast:
                    output = s.network(batch.pc0, batch.pc0_batch, batch.pc1, batch.pc1_batch, batch.batch_size, batch.history)
                    micro_loss = s.objective(batch, output) / s.accumulation
                    micro_loss.backward()
                loss += float(micro_loss.detach())
            # Clip and update, unless any rank saw a NaN/inf loss or gradient: it would poison every weight.
            max_norm = s.grad_clip_norm if s.grad_clip_norm is not None else math.inf
            grad_norm = float(torch.nn.utils.clip_grad_norm_(s.model.parameters(), max_norm))
            finite = not s.ctx.any(not (math.isfinite(loss) and math.isfinite(grad_norm)))
            if finite:
                s.optimizer.step()
            s.optimizer.zero_grad(set_to_none=True)
            release_freed_memory()  # else the heap grows for the whole run (host_memory.py)
            state.step = step + 1
            _count_nonfinite(s, state, finite, loss, grad_norm)
            # Log: the progress line every step, a metrics.jsonl row every log_every_steps.
            s.bar.update(1, loss=loss, lr=s.optimizer.param_groups[0]["lr"])
            if s.run_log is not None and (state.step % s.log_every_steps == 0 or state.step == s.total_steps):
                _log_step(s, state, epoch, loss, grad_norm, time.perf_counter() - started)
            # Validate, keeping best.pt.
            validated = s.validate is not None and s.validates_after(state.step)
            if validated and s.validate is not None and not s.validate(state, stopped):
                return interrupted(in_validation=True)
            # Checkpoint last.pt every checkpoint_every_steps, after a validation (its best score with the weights
            # best.pt now holds) and at the end; not at every epoch end: a small dataset's epochs are a few steps.
            saved = validated or state.step % s.checkpoint_every_steps == 0 or state.step == s.total_steps
            if saved:
                s.checkpointer.save_last(s.model, s.optimizer, state)
            # Stop here when a signal reached any rank: last.pt holds this step.
            if s.ctx.any(stop.signal is not None):
                return interrupted(in_validation=False, save=not saved)
    return None


def _count_nonfinite(s: LoopSetup, state: TrainState, finite: bool, loss: float, grad_norm: float) -> None:
    """A skipped step is counted and warned of; too many in a row end the run (it diverged)."""
    if finite:
        state.bad_in_a_row = 0
        return
    state.skipped_steps += 1
    state.bad_in_a_row += 1
    log.warning("train step %d: non-finite loss %s or gradient norm %s: step skipped", state.step, loss, grad_norm)
    if state.bad_in_a_row >= MAX_NONFINITE_STEPS_IN_A_ROW:
        raise PipelineError(
            f"training diverged: {state.bad_in_a_row} steps in a row up to step {state.step} had a non-finite loss "
            f"or gradient (last loss {loss}); lower learning_rate or check the data ({s.data_path})")


def _log_step(s: LoopSetup, state: TrainState, epoch: int, loss: float, grad_norm: float, seconds: float) -> None:
    figures = {"loss": loss, "grad_norm": grad_norm, "learning_rate": s.optimizer.param_groups[0]["lr"],
               "pairs_per_s": s.effective_batch / seconds, "host_peak_rss_mib": round(peak_rss_mib()), **_device_memory(s.device)}
    assert s.run_log is not None
    s.run_log.row({"kind": "train", "step": state.step, "epoch": epoch, **figures, "skipped_steps": state.skipped_steps})
    s.run_log.curves("train", figures, state.step)


def _device_memory(device: torch.device) -> dict[str, float]:
    """Peak GPU memory since the last row (MiB), for the curves; nothing on CPU."""
    if device.type != "cuda":
        return {}
    peak = torch.cuda.max_memory_allocated(device) / 2**20
    torch.cuda.reset_peak_memory_stats(device)
    return {"gpu_memory_peak_mib": peak}


__all__ = ["MAX_NONFINITE_STEPS_IN_A_ROW", "LoopSetup", "Objective", "StopFlag", "choose_objective", "train_loop"]
