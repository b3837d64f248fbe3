"""Rigid transforms in float64. Pure numpy, no I/O. As av2 names them, ``b_SE3_a`` maps frame a into frame b
(``c_SE3_b @ b_SE3_a = c_SE3_a``); city coordinates are thousands of metres, where float32 loses half a millimetre.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

Float64 = NDArray[np.float64]


@dataclass(frozen=True)
class SweepRows:
    """Where some points sit in their sweep file: the row of each, and how many rows the file has.

    av2 computes over whole sweeps; arithmetic that must round as av2's does (``deflow_pipeline.av2_rigid``)
    places a subset of points back at their rows first."""

    row_index: NDArray[np.integer]  # (K,) ascending rows of the sweep file
    num_rows: int  # rows of the sweep file (N_raw)

    def check(self, values: NDArray[Any], what: str) -> None:
        if len(values) != len(self.row_index):
            raise ValueError(f"{what}: {len(values)} rows for {len(self.row_index)} sweep rows")
        if len(self.row_index) and (self.row_index.min() < 0 or self.row_index.max() >= self.num_rows):
            raise ValueError(f"{what}: sweep rows outside 0..{self.num_rows - 1}")


@dataclass(frozen=True)
class SE3:
    """A rigid transform ``p_b = rotation @ p_a + translation`` (metres)."""

    rotation: Float64  # (3, 3)
    translation: Float64  # (3,)

    @classmethod
    def from_quaternion(cls, qw: float, qx: float, qy: float, qz: float, tx: float, ty: float, tz: float) -> SE3:
        rotation = quat_to_mat(np.array([qw, qx, qy, qz], dtype=np.float64))
        return cls(rotation=np.asarray(rotation, dtype=np.float64), translation=np.array([tx, ty, tz], np.float64))

    @classmethod
    def from_matrix(cls, matrix: Float64) -> SE3:
        matrix = np.asarray(matrix, dtype=np.float64)
        return cls(rotation=matrix[:3, :3].copy(), translation=matrix[:3, 3].copy())

    def as_matrix(self) -> Float64:
        matrix = np.eye(4, dtype=np.float64)
        matrix[:3, :3] = self.rotation
        matrix[:3, 3] = self.translation
        return matrix

    def inverse(self) -> SE3:
        rotation_t = self.rotation.T
        return SE3(rotation=rotation_t, translation=-rotation_t @ self.translation)

    def compose(self, right: SE3) -> SE3:
        """``self ∘ right``: apply ``right`` first."""
        return SE3(
            rotation=self.rotation @ right.rotation,
            translation=self.rotation @ right.translation + self.translation,
        )

    def transform_points(self, points_m: NDArray[np.floating]) -> Float64:
        """Apply to (N, 3) points; computed and returned in float64."""
        points = np.asarray(points_m, dtype=np.float64)
        return points @ self.rotation.T + self.translation


def quaternions_to_rotations(quaternions_wxyz: Float64) -> Float64:
    """(K, 4) scalar-first unit quaternions to (K, 3, 3) rotation matrices, in float64."""
    if len(quaternions_wxyz) == 0:
        return np.zeros((0, 3, 3), dtype=np.float64)
    return np.asarray(quat_to_mat(np.asarray(quaternions_wxyz, dtype=np.float64)), dtype=np.float64)


def quat_to_mat(quat_wxyz: Float64) -> Float64:
    """(..., 4) scalar-first quaternions to (..., 3, 3) rotation matrices: the operations of av2's own
    ``quat_to_mat`` (scipy's ``Rotation`` on the scalar-last order), so every pose is av2's to the bit."""
    return np.asarray(Rotation.from_quat(quat_wxyz[..., [1, 2, 3, 0]]).as_matrix(), dtype=np.float64)
