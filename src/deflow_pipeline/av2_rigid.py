"""The ego motion and rigid flow exactly as av2's annotation files carry them (float32), beside our float64 ones.

av2 builds each city pose with ``SE3_from_frame`` (``av2/torch/structures/utils.py``), which casts the
quaternion and the translation to float32, and composes ``ego1_SE3_ego0`` in float32 (kornia). Near a city
translation of (5223.8, 2385.4, 69.1) m float32 resolves ~0.5 mm, so av2's ego motion differs from the exact
(float64) one by up to ~1 mm; ``Flow.from_sweep_pair`` gives every point in no cuboid that rigid flow, and
``make_annotation_files`` writes it. Training labels here stay float64; the evaluation's ground truth and the
rigid part of a submission use these functions, which call av2's and kornia's own code, so that they equal
av2's files bit for bit and a background point predicted with zero residual scores exactly 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import torch
from av2.torch import QWXYZ_COLUMNS, TRANSLATION_COLUMNS
from av2.torch.structures.utils import SE3_from_frame
from numpy.typing import NDArray

#: kornia's batched matmul picks another kernel below about a thousand points, whose float32 rounding can
#: differ from the one av2 ran on a whole sweep; shorter inputs are padded to this many rows.
_MIN_ROWS = 4096


def city_SE3_ego_float32(quat_wxyz: NDArray[np.float64], translation_m: NDArray[np.float64]) -> Any:
    """av2's float32 city pose (a kornia ``Se3``) from the pose file's quaternion (w, x, y, z) and translation (m)."""
    with torch.no_grad():
        return SE3_from_frame(pd.DataFrame([[*quat_wxyz, *translation_m]], columns=[*QWXYZ_COLUMNS, *TRANSLATION_COLUMNS]))


def ego1_SE3_ego0_float32(city_SE3_ego0: Any, city_SE3_ego1: Any) -> NDArray[np.float32]:
    """av2's (4, 4) float32 ``ego1_SE3_ego0`` from the poses of :func:`city_SE3_ego_float32` (as ``Flow.from_sweep_pair``)."""
    with torch.no_grad():
        return city_SE3_ego1.inverse()._mul_se3(city_SE3_ego0).matrix()[0].numpy().astype(np.float32)


def rigid_flow_float32(ego1_SE3_ego0_av2: NDArray[np.float32], points_ego0_m: NDArray[np.floating]) -> NDArray[np.float32]:
    """av2's rigid flow ``ego1_SE3_ego0·p − p`` in float32 of points in the ego frame of t0 (as the sweep file holds them)."""
    points = np.asarray(points_ego0_m, dtype=np.float32)
    count = len(points)
    if count < _MIN_ROWS:
        points = np.concatenate([points, np.zeros((_MIN_ROWS - count, 3), dtype=np.float32)])
    matrix = np.asarray(ego1_SE3_ego0_av2, dtype=np.float32)
    if not np.array_equal(matrix[3], np.array([0, 0, 0, 1], dtype=np.float32)):
        raise ValueError(f"not a rigid motion (last row {matrix[3]})")
    with torch.no_grad():
        pc = torch.from_numpy(points)
        homogeneous = torch.from_numpy(np.concatenate([points, np.ones((len(points), 1), np.float32)], axis=1))[None]
        # kornia's transform_points (what av2 calls) is this padding and batched matmul, then a scaling by
        # 1 / (w + 1e-8); for a rigid motion w is exactly 1, and 1 + 1e-8 is 1 in float32, so the scaling changes
        # nothing. It is most of the time, though (40 of 42 ms for a sweep): a test checks equality with kornia.
        moved = torch.bmm(homogeneous, torch.from_numpy(matrix)[None].permute(0, 2, 1))[0, :, :3]
        flow = (moved - pc).float().numpy()
    return flow[:count]


def is_dynamic_float32(flow_m: NDArray[np.float32], rigid_flow_m: NDArray[np.float32], threshold_m: float) -> NDArray[np.bool_]:
    """av2's ``is_dynamic``: ``‖flow − rigid‖ ≥ threshold``, computed as av2 does (float32, torch's vector norm).

    Only rows whose flow is not the rigid flow can be dynamic (the others' difference is exactly 0): the norm is
    taken of those alone, row by row as av2's.
    """
    flow, rigid = np.asarray(flow_m, np.float32), np.asarray(rigid_flow_m, np.float32)
    moved = np.flatnonzero(np.any(flow != rigid, axis=1))
    dynamic = np.zeros(len(flow), dtype=bool)
    with torch.no_grad():
        residual = torch.from_numpy(flow[moved]) - torch.from_numpy(rigid[moved])
        dynamic[moved] = (torch.linalg.vector_norm(residual, dim=-1) >= threshold_m).numpy()
    return dynamic


__all__ = ["city_SE3_ego_float32", "ego1_SE3_ego0_float32", "is_dynamic_float32", "rigid_flow_float32"]
