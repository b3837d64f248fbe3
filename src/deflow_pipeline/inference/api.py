"""The one-call API: ``deflow_pipeline.predict(pc0, pc1, ego1_SE3_ego0, *, history=[...], checkpoint=...)``.

The checkpoint is any predictor reference (``deflow_pipeline.references``): ``ego-motion``, a train artifact
id, a pipeline file with a train section, or a checkpoint file.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from deflow_pipeline.contracts.av2log import MAX_COORDINATE_M
from deflow_pipeline.devices import select_device
from deflow_pipeline.errors import InputError, PipelineError
from deflow_pipeline.geometry import SE3
from deflow_pipeline.inference.predictor import resolve_predictor
from deflow_pipeline.labelling.labels import DYNAMIC_THRESHOLD_M
from deflow_pipeline.workspace import Workspace

#: A larger ego motion between two consecutive sweeps (10 Hz) is a wrong matrix, not a fast car.
MAX_MOTION_M = 50.0


@dataclass(frozen=True)
class FlowPrediction:
    """Flow of every pc0 point, metres per pair; ``flow_m`` is AV2's full flow (position at t1 in the ego frame
    of t1 minus position at t0 in the ego frame of t0), ``residual_flow_m`` the part not explained by ego motion."""

    flow_m: NDArray[np.float32]  # (N0, 3)
    residual_flow_m: NDArray[np.float32]  # (N0, 3)
    is_dynamic: NDArray[np.bool_]  # (N0,) ||residual|| >= 0.05 m, av2's definition
    in_range: NDArray[np.bool_]  # (N0,) inside the model's grid (outside: residual 0)


def predict(pc0: NDArray[np.floating], pc1: NDArray[np.floating], ego1_SE3_ego0: NDArray[np.floating] | None = None, *,
            history: Sequence[tuple[NDArray[np.floating], NDArray[np.floating]]] = (), checkpoint: str | Path,
            device: str | torch.device = "cpu", workspace: Workspace | None = None) -> FlowPrediction:
    """Scene flow of ``pc0`` (N0, 3) towards ``pc1`` (N1, 3), metres, each in the ego frame of its sweep, ground removed.

    ``ego1_SE3_ego0`` (4, 4) maps ego frame t0 to t1 (None: both already in one frame). ``history``: for an N-frame
    model, the sweeps before pc0, **newest first**, each ``(points (M, 3) in its own ego frame, ego1_SE3_egok (4, 4))``;
    fewer than N − 2 repeat the oldest given (none: pc0), as the authors' evaluation does; a two-frame model refuses
    one. ``checkpoint``: ``ego-motion``, a train artifact id or a checkpoint file, resolved in ``workspace``; the model
    is loaded once per file and cached."""
    points0 = _points(pc0, "pc0")
    points1 = _points(pc1, "pc1")
    motion = np.eye(4) if ego1_SE3_ego0 is None else _rigid_transform(ego1_SE3_ego0)
    pc0_ego1 = SE3.from_matrix(motion).transform_points(points0)
    torch_device = select_device(device.type if isinstance(device, torch.device) else device,
                                 device.index or 0 if isinstance(device, torch.device) else 0)
    predictor = resolve_predictor(str(checkpoint), workspace).to(torch_device)
    device = str(torch_device)
    wanted = predictor.num_frames - 2
    pairs = _history(history)
    if pairs and wanted == 0:
        raise InputError("history", f"{predictor.name} reads two frames: it takes no history ({len(pairs)} frame(s) given)")
    if len(pairs) > wanted:
        raise InputError("history", f"{predictor.name} reads {predictor.num_frames} frames: at most {wanted} history frame(s), "
                                    f"not {len(pairs)}")
    # history[k] is k + 2 sweeps before t1: its motion may be that many sweeps' worth
    frames = [SE3.from_matrix(_rigid_transform(motion, f"history[{k}]", k + 2)).transform_points(_points(points, f"history[{k}]"))
              for k, (points, motion) in enumerate(pairs)] or ([pc0_ego1] if wanted else [])
    frames += frames[-1:] * (wanted - len(frames))  # the oldest given, repeated
    residual, in_range = predictor.residual_flow(
        torch.from_numpy(pc0_ego1.astype(np.float32)).to(device),
        torch.zeros(len(points0), dtype=torch.int64, device=device),
        torch.from_numpy(points1.astype(np.float32)).to(device),
        torch.zeros(len(points1), dtype=torch.int64, device=device),
        1,
        [(torch.from_numpy(frame.astype(np.float32)).to(device), torch.zeros(len(frame), dtype=torch.int64, device=device))
         for frame in reversed(frames)],  # the model takes them oldest first
    )
    residual_np = residual.cpu().numpy().astype(np.float32)
    bad = int((~np.isfinite(residual_np).all(axis=1)).sum())
    if bad:  # as infer refuses its own: a model with damaged (NaN) weights predicts NaN, never a number to use
        raise PipelineError(f"{predictor.name}: NaN/inf flow for {bad} of {len(residual_np)} points: the checkpoint's "
                            "weights are not finite (a diverged or damaged model)")
    return FlowPrediction(
        flow_m=(pc0_ego1 - points0 + residual_np).astype(np.float32),
        residual_flow_m=residual_np,
        is_dynamic=np.linalg.norm(residual_np, axis=1) >= DYNAMIC_THRESHOLD_M,
        in_range=in_range.cpu().numpy(),
    )


def _history(history: object) -> list[tuple[Any, Any]]:
    """``history`` as the list of (points, motion) pairs it must be; any other structure one error naming the form."""
    form = "a list of (points (M, 3), ego1_SE3_egok (4, 4)) pairs, newest first"
    if not isinstance(history, (list, tuple)):
        raise InputError("history", f"expected {form}, got a {type(history).__name__}")
    for k, entry in enumerate(history):
        if not isinstance(entry, (list, tuple)) or len(entry) != 2:
            shown = f"a {len(entry)}-tuple" if isinstance(entry, (list, tuple)) else f"a {type(entry).__name__}"
            raise InputError("history", f"history[{k}] is {shown}: expected {form} (one pair is [(points, motion)])")
    return [(points, motion) for points, motion in history]


def _rigid_transform(value: Any, name: str = "ego1_SE3_ego0", sweeps: int = 1) -> NDArray[np.float64]:
    """A (4, 4) SE(3) matrix: rotation part orthonormal with determinant +1, last row [0, 0, 0, 1]; ``name`` says which
    argument it is in errors, ``sweeps`` how many sweeps' worth of motion it may hold."""
    if np.iscomplexobj(value):
        raise InputError(name, "holds complex numbers: expected a (4, 4) matrix of real numbers")
    try:
        motion = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(name, f"expected a (4, 4) matrix of numbers, got {type(value).__name__} {value!r:.40}") from None
    if motion.shape != (4, 4):
        raise InputError(name, f"expected a (4, 4) matrix, got shape {motion.shape}")
    if not np.isfinite(motion).all():
        raise InputError(name, f"has NaN or inf entries at {np.argwhere(~np.isfinite(motion)).tolist()}")
    if np.abs(motion[:3, 3]).max() > MAX_MOTION_M * sweeps:
        span = "between two sweeps" if sweeps == 1 else f"over {sweeps} sweeps"
        raise InputError(name, f"moves the ego vehicle by {np.linalg.norm(motion[:3, 3]):.3g} m {span} "
                               f"(at most {MAX_MOTION_M:g} m a sweep: about 0.1 s at highway speed is 3 m)")
    rotation = motion[:3, :3]
    if not np.allclose(motion[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(name, f"last row must be [0, 0, 0, 1], got {motion[3].tolist()}")
    determinant = float(np.linalg.det(rotation))
    if determinant <= 0:
        raise InputError(name, f"is not a rigid motion: its 3×3 part has determinant {determinant:.4g} (a "
                               "reflection); a rotation's is +1")
    off = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if off > 1e-5:
        raise InputError(name, f"is not a rigid motion: its 3×3 part is not orthonormal (R^T R differs from "
                               f"the identity by up to {off:.3g}: a scale or shear), determinant {determinant:.4g}")
    return motion


def _points(value: NDArray[np.floating], name: str) -> NDArray[np.float64]:
    array = np.asarray(value)
    if array.ndim != 2 or array.shape[1] != 3 or not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise InputError(name, f"expected an (N, 3) array of x, y, z in metres, got shape {array.shape} {array.dtype}")
    array = array.astype(np.float64)  # float16 points (a sweep file's) compared with the limit without overflow
    if len(array) == 0:
        raise InputError(name, "is empty")
    if not np.isfinite(array).all():
        raise InputError(name, "contains NaN or inf coordinates")
    if np.abs(array).max() > MAX_COORDINATE_M:
        raise InputError(name, f"has coordinates beyond {MAX_COORDINATE_M:.0e} m (metres in an ego frame, not that)")
    return array.astype(np.float64)


__all__ = ["FlowPrediction", "predict"]
