"""The pillar feature net: 9 features per point, a shared linear layer, a mean per pillar, a pseudo-image."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from deflow_pipeline.model.config import PillarGrid
from deflow_pipeline.model.voxelize import Voxelized, scatter_mean

PILLAR_FEATURES = 9  # xyz, xyz - pillar mean, xyz - pillar centre (in this order)


class PillarFeatureNet(nn.Module):
    """Linear(9 → C, no bias) → BatchNorm1d(C, eps 1e-3, momentum 0.01) → ReLU, then the mean per pillar."""

    def __init__(self, out_channels: int = 32) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.linear = nn.Linear(PILLAR_FEATURES, out_channels, bias=False)
        self.norm = nn.BatchNorm1d(out_channels, eps=1e-3, momentum=0.01)

    def point_features(self, voxels: Voxelized) -> Tensor:
        mean = scatter_mean(voxels.points, voxels.point_pillar, voxels.pillar_count)[voxels.point_pillar]
        return torch.cat([voxels.points, voxels.points - mean, voxels.points - voxels.point_centre], dim=1)

    def forward(self, voxels: Voxelized) -> Tensor:
        """(P, C) features of the pillars of ``voxels``."""
        encoded = torch.relu(self.norm(self.linear(self.point_features(voxels))))
        return scatter_mean(encoded, voxels.point_pillar, voxels.pillar_count)


def scatter_to_image(pillar_features: Tensor, voxels: Voxelized, grid: PillarGrid, batch_size: int) -> Tensor:
    """(P, C) pillar features → (B, C, H, W) pseudo-image, zeros where no pillar."""
    channels = pillar_features.shape[1]
    flat = pillar_features.new_zeros((batch_size * grid.height * grid.width, channels))
    flat[voxels.pillar_cell] = pillar_features
    return flat.view(batch_size, grid.height, grid.width, channels).permute(0, 3, 1, 2).contiguous()


def gather_from_image(image: Tensor, cells: Tensor) -> Tensor:
    """(B, C, H, W) image, (M,) flat cells ``b * H * W + row * W + col`` → (M, C) features at those cells."""
    batch, channels, height, width = image.shape
    per_image = height * width
    return image.reshape(batch, channels, per_image)[cells // per_image, :, cells % per_image]
