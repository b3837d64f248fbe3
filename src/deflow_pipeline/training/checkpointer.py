"""Where a training run is, and the two checkpoints that keep it.

``last.pt`` holds what a stopped run needs to go on as if it had never stopped (weights, optimizer,
:class:`TrainState`); ``best.pt`` the weights of the best validation so far. Rank 0 writes both, atomically; every
rank waits for the write. No RNG state: every draw comes from a generator seeded by (seed, step, micro-batch), and
torch's global state would differ between a resumed run and an uninterrupted one (other bytes, another id for what
is built from ``ID:last``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from deflow_pipeline.devices import Distributed
from deflow_pipeline.errors import InputError
from deflow_pipeline.faults import fault_point
from deflow_pipeline.model.checkpoints import PointsFrame, make_checkpoint, read_checkpoint, save_checkpoint
from deflow_pipeline.model.registry import FlowModel


@dataclass
class TrainState:
    """What changes as a run goes: the part saved in last.pt, and this process's counters."""

    step: int = 0  # optimizer steps done
    best_value: float | None = None  # the best validation's best_metric so far (None: none defined yet)
    validation_pending: bool = False  # stopped inside a validation: the resumed run does it first
    # Not saved: counted from this process's start.
    last_validated: int | None = None  # the step of the latest validation
    skipped_steps: int = 0  # steps left out for a non-finite loss or gradient
    bad_in_a_row: int = 0
    resumed_from: int | None = field(default=None)  # the step last.pt held when this process started


class Checkpointer:
    """``last.pt`` and ``best.pt`` of one run, in ``folder``."""

    def __init__(self, folder: Path, artifact_id: str, ctx: Distributed, steps_per_epoch: int, points_frame: PointsFrame = "ego") -> None:
        self.last_path, self.best_path = folder / "last.pt", folder / "best.pt"
        self.artifact_id, self.ctx, self.steps_per_epoch = artifact_id, ctx, steps_per_epoch
        self.points_frame = points_frame  # the training data's: what the weights expect

    def resume(self, model: FlowModel, optimizer: torch.optim.Optimizer) -> TrainState:
        """The state last.pt holds, with the model and optimizer set from it; a new state if none."""
        if not self.last_path.is_file():
            return TrainState()
        try:
            payload = read_checkpoint(self.last_path)
            training = payload["training"]
            model.load_state_dict(payload["state_dict"])
            optimizer.load_state_dict(training["optimizer"])
            state = TrainState(step=int(training["step"]), best_value=training.get("best_value"),
                               validation_pending=bool(training.get("validation_pending", False)))
            # A training never saves non-finite weights (a non-finite step is skipped): such weights are a
            # damaged file (a flipped bit), not a run that diverged, and resuming from them would make it diverge.
            damaged = [name for name, tensor in payload["state_dict"].items()
                       if torch.is_tensor(tensor) and tensor.is_floating_point() and not bool(torch.isfinite(tensor).all())]
            if damaged:
                raise ValueError(f"the file is damaged: non-finite values in {len(damaged)} weight(s), first {damaged[0]}")
        except (InputError, KeyError, TypeError, ValueError, RuntimeError) as error:
            raise InputError(self.last_path, f"cannot resume from it ({error}); run train again with --force to start over") from None
        state.resumed_from = state.step
        return state

    def save_last(self, model: FlowModel, optimizer: torch.optim.Optimizer, state: TrainState) -> None:
        if self.ctx.is_main:
            save_checkpoint(self.last_path, make_checkpoint(
                model, self.points_frame, source=self._source(),
                training={"step": state.step, "optimizer": optimizer.state_dict(), "best_value": state.best_value,
                          "epoch": state.step // self.steps_per_epoch,
                          "validation_pending": state.validation_pending}))
            fault_point("checkpoint-saved")
        self.ctx.barrier()

    def save_best(self, model: FlowModel, step: int, **record: Any) -> None:
        """best.pt: the weights at ``step``, and what chose them (rank 0 only; no barrier)."""
        save_checkpoint(self.best_path, make_checkpoint(model, self.points_frame,
                                                         source={**self._source(), "step": step, **record}))

    def _source(self) -> dict[str, Any]:
        return {"kind": "train", "artifact_id": self.artifact_id}


__all__ = ["Checkpointer", "TrainState"]
