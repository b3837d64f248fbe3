"""Experiment tracking: TensorBoard and Weights & Biases curves beside ``metrics.jsonl``, which is the record. Both write
inside the train artifact and need no network (W&B offline: ``wandb sync <artifact>/wandb/offline-run-*`` later);
both are the ``tracking`` extra, and neither is part of the artifact id.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from deflow_pipeline.errors import PipelineError
from deflow_pipeline.settings.training import TrackingConfig

TENSORBOARD_DIR = "tensorboard"
WANDB_DIR = "wandb"


class Tracker:
    """The trackers a :class:`TrackingConfig` asks for, logging scalars by optimizer step (rank 0 only)."""

    def __init__(self, config: TrackingConfig, folder: Path, run_name: str, run_id: str, run_config: dict[str, Any]) -> None:
        self.run_name = run_name
        self._tensorboard: Any = None
        self._wandb: Any = None
        if config.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise PipelineError("tracking.tensorboard needs the tensorboard package: "
                                    "pip install 'deflow-pipeline[tracking]'") from None
            self._tensorboard = SummaryWriter(str(folder / TENSORBOARD_DIR / run_name))
        if config.wandb:
            try:
                import wandb
            except ImportError:
                raise PipelineError("tracking.wandb needs the wandb package: pip install 'deflow-pipeline[tracking]'") from None
            (folder / WANDB_DIR).mkdir(parents=True, exist_ok=True)
            # A resumed run continues the same W&B run id; no console capture, no system-metrics thread.
            os.environ.setdefault("WANDB_SILENT", "true")
            self._wandb = wandb.init(
                project=config.wandb_project, name=run_name, id=run_id, resume="allow", dir=str(folder),
                mode=config.wandb_mode, config=run_config,
                settings=wandb.Settings(console="off", x_disable_stats=True, silent=True))

    def log(self, values: dict[str, float | None], step: int) -> None:
        """Scalars by name (``train/loss``, ``val/EPE 3-Way Average``); None values (undefined metrics) are skipped."""
        scalars = {name: float(value) for name, value in values.items() if value is not None}
        if self._tensorboard is not None:
            for name, value in scalars.items():
                self._tensorboard.add_scalar(name, value, step)
        if self._wandb is not None:
            self._wandb.log(scalars, step=step)

    def close(self) -> None:
        if self._tensorboard is not None:
            self._tensorboard.close()
            self._tensorboard = None
        if self._wandb is not None:
            self._wandb.finish()
            self._wandb = None


def default_run_name(loss: str, model: Any, artifact_id: str) -> str:
    """A name a person can read in a list of runs, unique by the artifact id's first 8 characters (``model``: its
    config, DeFlow's or DeltaFlow's)."""
    if getattr(model, "name", None) == "deltaflow":
        kind = f"deltaflow{model.num_frames}"
    else:
        kind = f"gru{model.gru_iterations}" if model.decoder == "gru" else model.decoder
    return f"{loss}-{kind}-{model.voxel_size_m:g}m-{artifact_id[:8]}"


__all__ = ["TENSORBOARD_DIR", "WANDB_DIR", "Tracker", "default_run_name"]
