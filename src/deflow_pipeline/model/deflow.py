"""DeFlow (ICRA 2024): pillars → FastFlow3D U-Net → GRU point decoder; and the FastFlow3D baseline.

Inputs are a ragged batch of frame pairs in the ego frame of t1 (pc0 already ego-motion compensated);
the output is the residual flow of every pc0 point (zero for points outside the grid, which the model
never sees: their flow is the ego motion alone).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from pydantic import Field, model_validator
from torch import Tensor, nn

from deflow_pipeline.config import StrictModel
from deflow_pipeline.model.decoders import ConvGRU, GRUDecoder, LinearDecoder
from deflow_pipeline.model.pillars import PillarFeatureNet, gather_from_image, scatter_to_image
from deflow_pipeline.model.unet import FastFlow3DUNet
from deflow_pipeline.model.voxelize import PillarGrid, voxelize

PILLAR_CHANNELS = 32


class ModelConfig(StrictModel):
    """The network. Defaults are the paper's configuration (0.2 m pillars, ±51.2 m, 512 × 512, 4 GRU steps)."""


    decoder: Literal["gru", "linear"] = Field("gru", description="gru: DeFlow; linear: FastFlow3D's decoder")
    gru_iterations: int = Field(4, ge=1, le=64)
    voxel_size_m: float = Field(0.2, gt=0, le=10, description="pillar side (x and y)")
    #: [x_min, y_min, z_min, x_max, y_max, z_max] in metres, ego frame of t1.
    point_cloud_range_m: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0)

    @model_validator(mode="after")
    def _grid_divisible_by_8(self) -> ModelConfig:
        low, high = self.point_cloud_range_m[:3], self.point_cloud_range_m[3:]
        if any(hi <= lo for lo, hi in zip(low, high)):
            raise ValueError("point_cloud_range_m needs max > min on every axis")
        for axis, (lo, hi) in zip("xy", zip(low[:2], high[:2])):
            cells = (hi - lo) / self.voxel_size_m
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(f"the {axis} range {hi - lo:g} m is not a whole number of {self.voxel_size_m:g} m pillars")
            if round(cells) % 8:
                raise ValueError(
                    f"the grid has {round(cells)} cells along {axis}; it must be divisible by 8 "
                    "(the U-Net has three stride-2 stages)"
                )
        return self

    @property
    def grid(self) -> PillarGrid:
        low, high = self.point_cloud_range_m[:3], self.point_cloud_range_m[3:]
        return PillarGrid(low, high, (self.voxel_size_m, self.voxel_size_m, high[2] - low[2]))


@dataclass(frozen=True)
class ModelOutput:
    flow_residual_m: Tensor  # (N0, 3), zero outside the grid
    in_range: Tensor  # (N0,) bool: the point was inside the grid


class SceneFlowModel(nn.Module):
    """The pillar encoder and U-Net shared by both frames, and a point decoder for pc0."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        self.grid = self.config.grid
        self.pillar_net = PillarFeatureNet(PILLAR_CHANNELS)
        self.backbone = FastFlow3DUNet(PILLAR_CHANNELS)
        feature_channels = 2 * PILLAR_CHANNELS + 64
        if self.config.decoder == "gru":
            self.decoder: nn.Module = GRUDecoder(feature_channels, 64, self.config.gru_iterations)
        else:
            self.decoder = LinearDecoder(feature_channels, 128)

    def forward(self, pc0: Tensor, pc0_batch: Tensor, pc1: Tensor, pc1_batch: Tensor, batch_size: int) -> ModelOutput:
        """pc0, pc1: (N, 3) points in the ego frame of t1; *_batch: (N,) pair index in [0, batch_size)."""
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


WeightInit = Literal["xavier_uniform", "pytorch"]


def initialize_weights(model: SceneFlowModel, scheme: WeightInit) -> SceneFlowModel:
    """The authors' initialisation (``xavier_uniform``): every Conv2d and Linear weight xavier-uniform, every bias
    zero, except the GRU's gates, which keep PyTorch's default (theirs are 1×1 Conv1d layers they leave alone;
    PyTorch draws a Conv1d(192, 128, 1) and a Linear(192, 128) from the same distribution). ``pytorch``: as built."""
    if scheme == "pytorch":
        return model
    gates = {id(module) for module in model.modules() if isinstance(module, ConvGRU) for module in module.children()}
    for module in model.modules():
        if isinstance(module, (nn.Conv2d, nn.Linear)) and id(module) not in gates:
            nn.init.xavier_uniform_(module.weight)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
    return model
