"""Flow predictors (a trained checkpoint, or the ego-motion-only baseline) and the ``predict`` API.

A predictor maps a frame pair, both clouds in the ego frame of t1 (``pc0`` already moved by the ego motion),
to the **residual** flow of each pc0 point: ``pc0 + residual`` is where the point is at t1. The full AV2 flow
adds the rigid (ego-motion) flow ``ego1_SE3_ego0·p − p``. The baseline predicts a zero residual, so its full
flow is the ego motion alone: the trivial score every report shows beside the model.

A predictor is referred to by a string, in configs and on the command line:

- ``ego-motion``: the baseline;
- a train artifact id (16 hex digits), optionally ``ID:best`` (default) or ``ID:last``: that run's checkpoint;
- a pipeline file with a ``train`` section (``pipelines/demo.yaml``, optionally ``...yaml:last``): the run that
  section makes, so a pipeline file can name its own model before it is trained;
- a path to a checkpoint file in this project's format (``import-checkpoint`` converts the authors').
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from deflow_pipeline.errors import ConfigError, InputError
from deflow_pipeline.geometry import SE3
from deflow_pipeline.model.checkpoints import UP_LIDAR_IN_EGO_M, load_model
from deflow_pipeline.model.deflow import SceneFlowModel
from deflow_pipeline.store import Store, file_sha256

EGO_MOTION = "ego-motion"
#: av2's dynamic threshold (SCENE_FLOW_DYNAMIC_THRESHOLD): 0.05 m per 0.1 s pair = 0.5 m/s.
DYNAMIC_THRESHOLD_M = 0.05
_TRAIN_REFERENCE = re.compile(r"^(?P<id>[0-9a-f]{16})(?::(?P<which>best|last))?$")
_PIPELINE_REFERENCE = re.compile(r"^(?P<path>.+\.ya?ml)(?::(?P<which>best|last))?$")


@dataclass(frozen=True)
class Predictor:
    """Something that predicts residual flow. ``identity`` is what artifact ids hash for it."""

    name: str  # short label for tables: "ego-motion", "deflow@0944158d22772b7a:best", a file name
    identity: dict[str, Any]
    model: SceneFlowModel | None = None  # None: the ego-motion baseline
    points_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # subtracted from points before the model
    train_artifact: Path | None = None  # the run that made the checkpoint, when known (for training curves)

    @property
    def is_baseline(self) -> bool:
        return self.model is None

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


def resolve_predictor(reference: str, store: Store | None = None, data_manifest: Path | str | None = None) -> Predictor:
    """The predictor a reference names (see the module docstring), with a clear error if there is none."""
    reference = str(reference).strip()
    store = store or Store()
    if reference == EGO_MOTION:
        return Predictor(name=EGO_MOTION, identity={"kind": EGO_MOTION})
    pipeline_match = _PIPELINE_REFERENCE.fullmatch(reference)
    if pipeline_match:
        from deflow_pipeline.stages.train import TrainConfig, train_artifact_id

        config = TrainConfig.load(Path(pipeline_match["path"]))
        reference = train_artifact_id(config, store, data_manifest) + (f":{pipeline_match['which']}" if pipeline_match["which"] else "")
    train_match = _TRAIN_REFERENCE.fullmatch(reference)
    train_artifact = None
    if train_match:
        train_artifact = store.find("train", train_match["id"])
        which = train_match["which"] or "best"
        path = train_artifact / "checkpoints" / f"{which}.pt"
        if not path.is_file():
            raise ConfigError(f"{path}: train artifact {train_match['id']} has no {which} checkpoint yet (train it first)")
        name = f"{train_match['id']}:{which}"
    else:
        path = Path(reference)
        if not path.is_file():
            raise ConfigError(
                f"checkpoint {reference!r}: no such file; give {EGO_MOTION!r}, a train artifact id (ID, ID:best, "
                "ID:last), a pipeline file with a train section, or a checkpoint path"
            )
        name = path.name
    model, payload = _load_model_cached(path.resolve(), path.stat().st_mtime_ns)
    source = payload.get("source", {})
    if train_artifact is None and source.get("kind") == "train" and source.get("artifact_id"):
        candidate = store.root / "train" / str(source["artifact_id"])
        train_artifact = candidate if (candidate / "manifest.json").is_file() else None
    offset = UP_LIDAR_IN_EGO_M if payload.get("points_frame") == "up_lidar" else (0.0, 0.0, 0.0)
    identity = {
        "kind": "checkpoint",
        "sha256": file_sha256(path),
        "model_config": payload["model_config"],
        "points_frame": payload.get("points_frame", "ego"),
    }
    return Predictor(name=f"{'deflow' if model.config.decoder == 'gru' else 'fastflow3d'}@{name}", identity=identity, model=model,
                     points_offset_m=offset, train_artifact=train_artifact)


@functools.lru_cache(maxsize=4)
def _load_model_cached(path: Path, mtime_ns: int) -> tuple[SceneFlowModel, dict[str, Any]]:
    """Models by (path, modification time): repeated ``predict`` calls do not re-read the file."""
    return load_model(path)


# -- the one-call API ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlowPrediction:
    """Flow of every pc0 point, metres per pair; ``flow_m`` is AV2's full flow (position at t1 in the ego frame
    of t1 minus position at t0 in the ego frame of t0), ``residual_flow_m`` the part not explained by ego motion."""

    flow_m: NDArray[np.float32]  # (N0, 3)
    residual_flow_m: NDArray[np.float32]  # (N0, 3)
    is_dynamic: NDArray[np.bool_]  # (N0,) ||residual|| >= 0.05 m, av2's definition
    in_range: NDArray[np.bool_]  # (N0,) inside the model's grid (outside: residual 0)


def predict(
    pc0: NDArray[np.floating],
    pc1: NDArray[np.floating],
    ego1_SE3_ego0: NDArray[np.floating] | None = None,
    *,
    checkpoint: str | Path,
    device: str = "cpu",
    store: Store | None = None,
) -> FlowPrediction:
    """Scene flow of ``pc0`` (N0, 3) towards ``pc1`` (N1, 3), both in metres, each in the ego frame of its sweep.

    ``ego1_SE3_ego0`` (4, 4) maps ego frame t0 to ego frame t1 (``inverse(city_SE3_ego1) @ city_SE3_ego0``);
    None means both clouds are already in one frame (no ego motion). Remove ground points first, as the
    training data did (preprocess uses the AV2 map's ground raster). ``checkpoint`` is a predictor reference:
    ``ego-motion``, a train artifact id, or a checkpoint file. The model is loaded once per file and cached.
    """
    points0 = _points(pc0, "pc0")
    points1 = _points(pc1, "pc1")
    motion = np.eye(4) if ego1_SE3_ego0 is None else np.asarray(ego1_SE3_ego0, dtype=np.float64)
    if motion.shape != (4, 4) or not np.isfinite(motion).all():
        raise InputError("ego1_SE3_ego0", f"expected a finite (4, 4) matrix, got shape {motion.shape}")
    pc0_ego1 = SE3.from_matrix(motion).transform_points(points0)
    predictor = resolve_predictor(str(checkpoint), store).to(torch.device(device))
    residual, in_range = predictor.residual_flow(
        torch.from_numpy(pc0_ego1.astype(np.float32)).to(device),
        torch.zeros(len(points0), dtype=torch.int64, device=device),
        torch.from_numpy(points1.astype(np.float32)).to(device),
        torch.zeros(len(points1), dtype=torch.int64, device=device),
        1,
    )
    residual_np = residual.cpu().numpy().astype(np.float32)
    return FlowPrediction(
        flow_m=(pc0_ego1 - points0 + residual_np).astype(np.float32),
        residual_flow_m=residual_np,
        is_dynamic=np.linalg.norm(residual_np, axis=1) >= DYNAMIC_THRESHOLD_M,
        in_range=in_range.cpu().numpy(),
    )


def _points(value: NDArray[np.floating], name: str) -> NDArray[np.float64]:
    array = np.asarray(value)
    if array.ndim != 2 or array.shape[1] != 3 or not np.issubdtype(array.dtype, np.number):
        raise InputError(name, f"expected an (N, 3) array of x, y, z in metres, got shape {array.shape} {array.dtype}")
    if len(array) == 0:
        raise InputError(name, "is empty")
    if not np.isfinite(array).all():
        raise InputError(name, "contains NaN or inf coordinates")
    return array.astype(np.float64)


__all__ = ["EGO_MOTION", "FlowPrediction", "Predictor", "predict", "resolve_predictor"]
