"""av2's float32 arithmetic (ego motion, rigid flow, city points, ``is_dynamic``), by av2's and kornia's own code.

av2 casts each city pose to float32 (``SE3_from_frame``) and composes ``ego1_SE3_ego0`` in float32 (kornia), so
its ego motion differs from the exact one by up to ~1 mm at city coordinates; its annotation files give every
point in no cuboid that rigid flow. Training labels stay float64; the evaluation's ground truth, a submission's
rigid part and av2's mask ground test use these functions.

**Equal by construction, on any CPU.** BLAS picks a matrix product's kernel by processor, layout and size, so alike
calls can differ by a float32 ulp. Nothing here re-implements the product: every function calls kornia's (or av2's)
own function on the tensor av2 builds, the whole sweep as ``(1, N_raw, 3)`` float32, C-ordered, each point at its
row of the sweep file. A caller holding some rows passes :class:`SweepRows`; the others are zeros, which cannot
change a kept row's result (a product's row depends on that row alone, and kernels branch on shapes, never on values).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import torch
from av2.torch import QWXYZ_COLUMNS, TRANSLATION_COLUMNS
from av2.torch.structures.utils import SE3_from_frame
from kornia.geometry.linalg import transform_points
from numpy.typing import NDArray

from deflow_pipeline.geometry import SweepRows


def _as_sweep(values: NDArray[np.floating], rows: SweepRows | None, what: str) -> torch.Tensor:
    """``(N_raw, 3)`` float32, C-ordered, each value at its sweep row (zeros elsewhere): the tensor av2 holds."""
    values = np.asarray(values)
    if rows is None:
        return torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32))
    rows.check(values, what)
    sweep = np.zeros((rows.num_rows, 3), dtype=np.float32)
    sweep[rows.row_index] = values
    return torch.from_numpy(sweep)


def _rows(sweep_values: torch.Tensor, rows: SweepRows | None) -> NDArray[Any]:
    values = sweep_values.numpy()
    return values if rows is None else values[rows.row_index]


def city_SE3_ego_float32(quat_wxyz: NDArray[np.float64], translation_m: NDArray[np.float64]) -> Any:
    """av2's float32 city pose (a kornia ``Se3``) from the pose file's quaternion (w, x, y, z) and translation (m)."""
    with torch.no_grad():
        return SE3_from_frame(pd.DataFrame([[*quat_wxyz, *translation_m]], columns=[*QWXYZ_COLUMNS, *TRANSLATION_COLUMNS]))


def ego1_SE3_ego0_float32(city_SE3_ego0: Any, city_SE3_ego1: Any) -> NDArray[np.float32]:
    """av2's (4, 4) float32 ``ego1_SE3_ego0`` from the poses of :func:`city_SE3_ego_float32` (as ``Flow.from_sweep_pair``)."""
    with torch.no_grad():
        return city_SE3_ego1.inverse()._mul_se3(city_SE3_ego0).matrix()[0].numpy().astype(np.float32)


def _check_rigid(matrix: NDArray[np.float32]) -> torch.Tensor:
    matrix = np.ascontiguousarray(matrix, dtype=np.float32)
    if matrix.shape != (4, 4) or not np.array_equal(matrix[3], np.array([0, 0, 0, 1], dtype=np.float32)):
        raise ValueError(f"not a rigid motion (a (4, 4) matrix with last row 0 0 0 1): {matrix.tolist()}")
    return torch.from_numpy(matrix)[None]


def rigid_flow_float32(
    ego1_SE3_ego0_av2: NDArray[np.float32], points_ego0_m: NDArray[np.floating], rows: SweepRows | None = None,
) -> NDArray[np.float32]:
    """av2's rigid flow ``ego1_SE3_ego0·p − p`` in float32 of points in the ego frame of t0 (the sweep file's values).

    ``rows``: where the points sit in their sweep file; without it the points are the whole sweep. Computed as
    ``Flow.from_sweep_pair`` does: kornia's ``transform_points`` on the whole sweep, then the difference.
    """
    matrix = _check_rigid(ego1_SE3_ego0_av2)
    with torch.no_grad():
        pc = _as_sweep(points_ego0_m, rows, "rigid flow")
        flow = (transform_points(matrix, pc[None])[0] - pc).float()
    return _rows(flow, rows)


def city_points_float32(city_SE3_ego_av2: Any, points_ego_m: NDArray[np.floating], rows: SweepRows | None = None) -> NDArray[np.float32]:
    """Sweep points in the city frame as av2's loader has them for its ground test (``Sweep.from_rust``): float32."""
    with torch.no_grad():
        pc = _as_sweep(points_ego_m, rows, "city points")
        city = transform_points(city_SE3_ego_av2.matrix(), pc[None])[0]
    return _rows(city, rows)


def is_dynamic_float32(
    flow_m: NDArray[np.float32], rigid_flow_m: NDArray[np.float32], threshold_m: float, rows: SweepRows | None = None,
) -> NDArray[np.bool_]:
    """av2's ``is_dynamic``: ``‖flow − rigid‖ ≥ threshold``, as ``Flow.from_sweep_pair`` computes it (float32,
    torch's vector norm over the whole sweep; rows not given have flow = rigid flow = 0, so norm 0)."""
    with torch.no_grad():
        flow, rigid = _as_sweep(flow_m, rows, "flow"), _as_sweep(rigid_flow_m, rows, "rigid flow")
        dynamic = torch.linalg.vector_norm(flow - rigid, dim=-1) >= threshold_m
    return _rows(dynamic, rows)


__all__ = ["city_SE3_ego_float32", "city_points_float32", "ego1_SE3_ego0_float32", "is_dynamic_float32",
           "rigid_flow_float32"]
