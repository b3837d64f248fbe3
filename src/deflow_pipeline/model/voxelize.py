"""Dynamic pillar voxelization in plain PyTorch (CPU and CUDA): square cells over ``x, y`` in ``[range_min, range_max)``,
one in z; points ragged (a flat (N, 3) tensor and its batch index); the pseudo-image (B, C, H, W) has H along y.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from deflow_pipeline.model.config import PillarGrid


def in_grid(points: Tensor, grid: PillarGrid) -> Tensor:
    """(N,) whether each point (N, 3) lies in the grid: ``range_min <= p < range_max`` in float32."""
    points = points.to(torch.float32)
    return ((points >= points.new_tensor(grid.range_min_m)) & (points < points.new_tensor(grid.range_max_m))).all(dim=1)


@dataclass(frozen=True)
class Voxelized:
    """The in-range points of a ragged batch, and the pillars they fall into."""

    in_range: Tensor  # (N,) bool over the input points
    points: Tensor  # (M, 3) in-range points
    point_pillar: Tensor  # (M,) index into the pillar arrays
    pillar_cell: Tensor  # (P,) flat cell index b * H * W + row * W + col
    pillar_centre: Tensor  # (P, 3)
    pillar_count: Tensor  # (P,) points per pillar

    @property
    def point_cell(self) -> Tensor:
        return self.pillar_cell[self.point_pillar]

    @property
    def point_centre(self) -> Tensor:
        return self.pillar_centre[self.point_pillar]


def voxelize(points: Tensor, batch_index: Tensor, grid: PillarGrid) -> Voxelized:
    """Assign points to pillars: ``floor((p - range_min) / voxel_size)`` in float32 with a true division, as the authors'
    weights assume (AV2's float16 points would move to neighbouring pillars in float64 or by a reciprocal)."""
    points = points.to(torch.float32)
    low = points.new_tensor(grid.range_min_m)
    high = points.new_tensor(grid.range_max_m)
    size = points.new_tensor(grid.voxel_size_m)
    in_range = in_grid(points, grid)
    kept = points[in_range]
    cell_xyz = torch.floor((kept - low) / size).to(torch.int64)
    # A point just below range_max can still round up into the cell past the edge: keep the grid closed.
    column = cell_xyz[:, 0].clamp_(0, grid.width - 1)
    row = cell_xyz[:, 1].clamp_(0, grid.height - 1)
    cell = (batch_index[in_range].to(torch.int64) * grid.height + row) * grid.width + column
    pillar_cell, point_pillar, pillar_count = torch.unique(cell, return_inverse=True, return_counts=True)
    cells_per_image = grid.height * grid.width
    pillar_column = (pillar_cell % cells_per_image) % grid.width
    pillar_row = (pillar_cell % cells_per_image) // grid.width
    centre = torch.stack(
        [
            (pillar_column.to(torch.float32) + 0.5) * size[0] + low[0],
            (pillar_row.to(torch.float32) + 0.5) * size[1] + low[1],
            torch.full_like(pillar_column, 0, dtype=torch.float32) + (low[2] + high[2]) / 2,
        ],
        dim=1,
    )
    return Voxelized(in_range, kept, point_pillar, pillar_cell, centre, pillar_count)


def scatter_mean(values: Tensor, index: Tensor, count: Tensor) -> Tensor:
    """Mean of ``values`` (M, C) per group ``index`` (M,) with known group sizes ``count`` (G,)."""
    total = values.new_zeros((count.shape[0], values.shape[1]))
    total.index_add_(0, index, values)
    return total / count.unsqueeze(1).to(values.dtype)
