"""Flow predictors: a trained checkpoint, or the ego-motion-only baseline, named by references
(``deflow_pipeline.references``) and loaded by :func:`resolve_predictor`. A predictor maps a pair in the ego frame of
t1 to the **residual** flow of each pc0 point (the full AV2 flow adds the rigid ``ego1_SE3_ego0·p − p``); the
baseline's residual is zero.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from deflow_pipeline.model.checkpoints import load_model
from deflow_pipeline.model.registry import FlowModel
from deflow_pipeline.references import PredictorReference, describe_predictor
from deflow_pipeline.specs import EGO_MOTION
from deflow_pipeline.workspace import Workspace


@dataclass(frozen=True)
class Predictor:
    """Something that predicts residual flow. ``identity`` is what artifact ids hash for it."""

    name: str  # short label for tables: "ego-motion", "demo:best", "deflow@0944158d22772b7a:best", a file name
    identity: dict[str, Any]
    model: FlowModel | None = None  # None: the ego-motion baseline
    points_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # subtracted from points before the model
    train_artifact: Path | None = None  # the run that made the checkpoint, when known (for training curves)

    def to(self, device: torch.device) -> Predictor:
        if self.model is not None:
            self.model.to(device)
        return self

    @property
    def num_frames(self) -> int:
        """Frames a prediction reads: 2, or a multi-frame model's N (the pair and N − 2 sweeps before it)."""
        return 2 if self.model is None else self.model.config.num_frames

    @torch.no_grad()
    def residual_flow(
        self, pc0: torch.Tensor, pc0_batch: torch.Tensor, pc1: torch.Tensor, pc1_batch: torch.Tensor, batch_size: int,
        history: Sequence[tuple[torch.Tensor, torch.Tensor]] = (),
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(residual (N0, 3) float32 m, in_range (N0,) bool)`` for a ragged batch in the ego frame of t1.

        Points outside the model's range get a zero residual (their full flow is the ego motion).
        """
        if self.model is None:
            return torch.zeros_like(pc0), torch.ones(len(pc0), dtype=torch.bool, device=pc0.device)
        offset = torch.tensor(self.points_offset_m, dtype=pc0.dtype, device=pc0.device)
        output = self.model(pc0 - offset, pc0_batch, pc1 - offset, pc1_batch, batch_size,
                            [(points - offset, owner) for points, owner in history])
        return output.flow_residual_m.float(), output.in_range


def ego_motion_predictor() -> Predictor:
    return Predictor(name=EGO_MOTION, identity={"kind": EGO_MOTION})


def resolve_predictor(reference: str, workspace: Workspace | None = None, data_frame: str = "ego") -> Predictor:
    """The predictor a reference names (``references.describe_predictor``), its model loaded, for points in
    ``data_frame``."""
    return load_predictor(describe_predictor(reference, workspace, data_frame))


def load_predictor(described: PredictorReference) -> Predictor:
    """The predictor a reference was described as (``references.describe_predictor``), its model loaded."""
    if described.checkpoint is None:
        return ego_motion_predictor()
    path = described.checkpoint
    model, _ = _load_model_cached(path.resolve(), path.stat().st_mtime_ns)
    return Predictor(described.name, described.identity, model, described.points_offset_m, described.train_artifact)


@functools.lru_cache(maxsize=4)
def _load_model_cached(path: Path, mtime_ns: int) -> tuple[FlowModel, dict[str, Any]]:
    """Models by (path, modification time): repeated ``predict`` calls do not re-read the file."""
    return load_model(path)


__all__ = ["EGO_MOTION", "Predictor", "ego_motion_predictor", "load_predictor", "resolve_predictor"]
