"""DeFlow (ICRA 2024): pillars → FastFlow3D U-Net → GRU point decoder; and the FastFlow3D baseline. Input: a ragged
batch of pairs in the ego frame of t1 (pc0 ego-motion compensated); output: each pc0 point's residual flow (zero
outside the grid, where the flow is the ego motion alone).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from deflow_pipeline.model.config import ModelConfig
from deflow_pipeline.model.decoders import GRUDecoder, LinearDecoder
from deflow_pipeline.model.pillars import PillarFeatureNet, gather_from_image, scatter_to_image
from deflow_pipeline.model.unet import FastFlow3DUNet
from deflow_pipeline.model.voxelize import voxelize

PILLAR_CHANNELS = 32


@dataclass(frozen=True)
class ModelOutput:
    flow_residual_m: Tensor  # (N0, 3), zero outside the grid
    in_range: Tensor  # (N0,) bool: the point was inside the grid


class SceneFlowModel(nn.Module):
    """The pillar encoder and U-Net shared by both frames, and a point decoder for pc0."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config: ModelConfig = config or ModelConfig()
        self.grid = self.config.grid
        self.pillar_net = PillarFeatureNet(PILLAR_CHANNELS)
        self.backbone = FastFlow3DUNet(PILLAR_CHANNELS)
        feature_channels = 2 * PILLAR_CHANNELS + 64
        if self.config.decoder == "gru":
            self.decoder: nn.Module = GRUDecoder(feature_channels, 64, self.config.gru_iterations)
        else:
            self.decoder = LinearDecoder(feature_channels, 128)

    def forward(self, pc0: Tensor, pc0_batch: Tensor, pc1: Tensor, pc1_batch: Tensor, batch_size: int,
                history: Sequence[tuple[Tensor, Tensor]] = ()) -> ModelOutput:
        """pc0, pc1: (N, 3) points in the ego frame of t1; *_batch: (N,) pair index in [0, batch_size). A two-frame
        model: ``history`` (frames before pc0) must be empty."""
        if len(history):
            raise ValueError(f"DeFlow reads two frames; it was given {len(history)} history frame(s)")
        voxels0 = voxelize(pc0, pc0_batch, self.grid)
        voxels1 = voxelize(pc1, pc1_batch, self.grid)
        image0 = scatter_to_image(self.pillar_net(voxels0), voxels0, self.grid, batch_size)
        image1 = scatter_to_image(self.pillar_net(voxels1), voxels1, self.grid, batch_size)
        features = self.backbone(image0, image1)
        cells = voxels0.point_cell
        gathered = torch.cat(
            [gather_from_image(image0, cells), gather_from_image(image1, cells), gather_from_image(features, cells)],
            dim=1,
        )
        offset = voxels0.points - voxels0.point_centre
        flow_in_range = self.decoder(gathered, offset)
        flow = flow_in_range.new_zeros((pc0.shape[0], 3))
        flow[voxels0.in_range] = flow_in_range
        return ModelOutput(flow_residual_m=flow, in_range=voxels0.in_range)


def count_parameters(model: nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())
