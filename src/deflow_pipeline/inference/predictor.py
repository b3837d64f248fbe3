"""Flow predictors: a trained checkpoint, or the ego-motion-only baseline.

A predictor maps a frame pair, both clouds in the ego frame of t1 (``pc0`` already moved by the ego motion),
to the **residual** flow of each pc0 point: ``pc0 + residual`` is where the point is at t1. The full AV2 flow
adds the rigid (ego-motion) flow ``ego1_SE3_ego0·p − p``. The baseline predicts a zero residual, so its full
flow is the ego motion alone: the trivial score every report shows beside the model. Predictors are named
by references (``deflow_pipeline.references``), which :func:`resolve_predictor` loads.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from deflow_pipeline.errors import InputError
from deflow_pipeline.model.checkpoints import UP_LIDAR_IN_EGO_M, load_model
from deflow_pipeline.model.deflow import SceneFlowModel
from deflow_pipeline.references import resolve_checkpoint
from deflow_pipeline.specs import EGO_MOTION
from deflow_pipeline.store import file_sha256, read_manifest_file
from deflow_pipeline.workspace import Workspace


@dataclass(frozen=True)
class Predictor:
    """Something that predicts residual flow. ``identity`` is what artifact ids hash for it."""

    name: str  # short label for tables: "ego-motion", "demo:best", "deflow@0944158d22772b7a:best", a file name
    identity: dict[str, Any]
    model: SceneFlowModel | None = None  # None: the ego-motion baseline
    points_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # subtracted from points before the model
    train_artifact: Path | None = None  # the run that made the checkpoint, when known (for training curves)

    @property
    def grid_xy_m(self) -> tuple[float, float, float, float] | None:
        """The model's grid in x-y (x_min, x_max, y_min, y_max; metres, ego frame t1); None for the baseline."""
        if self.model is None:
            return None
        x_min, y_min, _, x_max, y_max, _ = self.model.config.point_cloud_range_m
        dx, dy, _ = self.points_offset_m
        return (x_min + dx, x_max + dx, y_min + dy, y_max + dy)

    def to(self, device: torch.device) -> Predictor:
        if self.model is not None:
            self.model.to(device)
        return self

    @torch.no_grad()
    def residual_flow(
        self, pc0: torch.Tensor, pc0_batch: torch.Tensor, pc1: torch.Tensor, pc1_batch: torch.Tensor, batch_size: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(residual (N0, 3) float32 m, in_range (N0,) bool)`` for a ragged batch in the ego frame of t1.

        Points outside the model's range get a zero residual (their full flow is the ego motion).
        """
        if self.model is None:
            return torch.zeros_like(pc0), torch.ones(len(pc0), dtype=torch.bool, device=pc0.device)
        offset = torch.tensor(self.points_offset_m, dtype=pc0.dtype, device=pc0.device)
        output = self.model(pc0 - offset, pc0_batch, pc1 - offset, pc1_batch, batch_size)
        return output.flow_residual_m.float(), output.in_range


def ego_motion_predictor() -> Predictor:
    return Predictor(name=EGO_MOTION, identity={"kind": EGO_MOTION})


def checkpoint_predictor(path: Path, label: str, train_artifact: Path | None, named: bool = False) -> Predictor:
    """The model of a checkpoint file in this project's format; ``label`` names it in tables (``named``: it is the
    run's readable name, shown as it is; else prefixed by the model kind, e.g. ``deflow@0944158d22772b7a:best``)."""
    model, payload = _load_model_cached(path.resolve(), path.stat().st_mtime_ns)
    offset = UP_LIDAR_IN_EGO_M if payload.get("points_frame") == "up_lidar" else (0.0, 0.0, 0.0)
    identity = {
        "kind": "checkpoint",
        "sha256": file_sha256(path),
        "model_config": payload["model_config"],
        "points_frame": payload.get("points_frame", "ego"),
    }
    kind = "deflow" if model.config.decoder == "gru" else "fastflow3d"
    return Predictor(name=label if named else f"{kind}@{label}", identity=identity, model=model, points_offset_m=offset,
                     train_artifact=train_artifact)


def checkpoint_source(path: Path) -> dict[str, Any]:
    """The ``source`` entry of a checkpoint (which train artifact made it, if any)."""
    return dict(_load_model_cached(path.resolve(), path.stat().st_mtime_ns)[1].get("source", {}))


def resolve_predictor(reference: str, workspace: Workspace | None = None) -> Predictor:
    """The predictor a reference names (``references``: the baseline, a train artifact, a pipeline file, a file)."""
    workspace = workspace or Workspace.at()
    found = resolve_checkpoint(reference, workspace)
    if found.path is None:
        return ego_motion_predictor()
    train_artifact = found.train_artifact
    if train_artifact is None:  # a checkpoint file: its own record may name the run that made it
        source = checkpoint_source(found.path)
        if source.get("kind") == "train" and source.get("artifact_id"):
            candidate = workspace.store.root / "train" / str(source["artifact_id"])
            train_artifact = candidate if (candidate / "manifest.json").is_file() else None
    predictor = checkpoint_predictor(found.path, found.label, train_artifact, found.named)
    if found.train_artifact is not None:
        _require_recorded_content(found.path, found.train_artifact, str(predictor.identity["sha256"]))
    return predictor


def _require_recorded_content(path: Path, train_artifact: Path, sha256: str) -> None:
    """The checkpoint's content is what its training recorded: the id of what it predicts hashes the file,
    which a flipped bit (same size, same time: the cheap check passes) would change silently."""
    manifest = read_manifest_file(train_artifact / "manifest.json")
    relative = path.relative_to(train_artifact).as_posix()
    recorded = [entry.sha256 for entry in manifest.files if entry.path == relative]
    if recorded and recorded[0] != sha256:
        raise InputError(path, f"content changed since the training wrote it (SHA-256 {sha256[:12]}…, {recorded[0][:12]}… "
                               f"recorded): run `deflow-pipeline verify {train_artifact.name}`, then train it again")


@functools.lru_cache(maxsize=4)
def _load_model_cached(path: Path, mtime_ns: int) -> tuple[SceneFlowModel, dict[str, Any]]:
    """Models by (path, modification time): repeated ``predict`` calls do not re-read the file."""
    return load_model(path)


__all__ = ["EGO_MOTION", "Predictor", "checkpoint_predictor", "ego_motion_predictor", "resolve_predictor"]
