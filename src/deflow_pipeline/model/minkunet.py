"""DeltaFlow's sparse U-Net backbone (the authors' ``MinkUNet``), on :mod:`deflow_pipeline.model.sparse`.

Widths ``cs = planes[1:]``: a stem of two submanifold 3×3×3 convolutions (BN, ReLU); four stages of a strided
convolution (kernel 2, BN, ReLU) and residual blocks, at 1/2 .. 1/16 resolution (spconv's output-size rule decides
which voxels reach each level); four up levels of an inverse convolution, the concatenation with the skip, and
residual blocks, back to the input's rows in its order. A residual block is submanifold 3 → BN → ReLU →
submanifold 3 → BN plus a shortcut (identity, or 1×1 with bias and BN), then ReLU. Module names are the authors'
checkpoint keys (``tests/fixtures/authors_state_dicts.json``), so their weights load without renaming.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from deflow_pipeline.model.sparse import SparseBatchNorm, SparseConv3d, SparseInverseConv3d, SparseReLU, SparseVoxels, SubMConv3d

#: planes and blocks per stage of the variants the authors' config names (``conf/model/deltaflow.yaml``).
MINKUNET_PLANES = (16, 32, 64, 128, 256, 256, 128, 64, 32, 16)
MINKUNET_LAYERS = {"minkunet18": (2,) * 9, "minkunet34": (2, 3, 4, 6, 2, 2, 2, 2, 2), "minkunet-1layer": (1,) * 9}


class ResidualBlock(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, level: str) -> None:
        super().__init__()
        self.net = nn.Sequential(
            SubMConv3d(in_channels, out_channels, rulebook=level), SparseBatchNorm(out_channels), SparseReLU(),
            SubMConv3d(out_channels, out_channels, rulebook=level), SparseBatchNorm(out_channels),
        )
        self.downsample = (nn.Sequential(SubMConv3d(in_channels, out_channels, kernel_size=1, bias=True), SparseBatchNorm(out_channels))
                           if in_channels != out_channels else None)

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        shortcut = voxels.features if self.downsample is None else self.downsample(voxels).features
        return voxels.with_features(torch.relu(self.net(voxels).features + shortcut))


class DownBlock(nn.Module):
    def __init__(self, channels: int, name: str) -> None:
        super().__init__()
        self.net = nn.Sequential(SparseConv3d(channels, channels, name), SparseBatchNorm(channels), SparseReLU())

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        return self.net(voxels)


class InverseBlock(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, name: str) -> None:
        super().__init__()
        self.net = nn.Sequential(SparseInverseConv3d(in_channels, out_channels, name), SparseBatchNorm(out_channels), SparseReLU())

    def forward(self, voxels: SparseVoxels, fine: SparseVoxels) -> SparseVoxels:
        return self.net[2](self.net[1](self.net[0](voxels, fine)))


class MinkUNet(nn.Module):
    """``planes``: the input width then the nine level widths; ``layers``: residual blocks of stages 1..4 then of
    up levels 1..4 (a ninth entry, as the authors' config lists, is not read)."""

    def __init__(self, planes: Sequence[int] = MINKUNET_PLANES, layers: Sequence[int] = MINKUNET_LAYERS["minkunet18"]) -> None:
        super().__init__()
        if len(planes) != 10 or len(layers) < 8:
            raise ValueError(f"MinkUNet takes 10 planes and 8 or 9 layer counts, not {len(planes)} and {len(layers)}")
        cs = list(planes[1:])
        self.conv_input = nn.Sequential(
            SubMConv3d(planes[0], cs[0], rulebook="0"), SparseBatchNorm(cs[0]), SparseReLU(),
            SubMConv3d(cs[0], cs[0], rulebook="0"), SparseBatchNorm(cs[0]), SparseReLU(),
        )
        widths = [cs[0], *cs[1:5]]
        for s in range(1, 5):
            blocks = [ResidualBlock(widths[s - 1] if b == 0 else widths[s], widths[s], str(s)) for b in range(layers[s - 1])]
            self.add_module(f"stage{s}", nn.Sequential(DownBlock(widths[s - 1], str(s)), *blocks))
        above = cs[4]
        for u in range(1, 5):
            level, out = 4 - u, cs[4 + u]
            skip = widths[level]
            blocks = [ResidualBlock(out + skip if b == 0 else out, out, str(level)) for b in range(layers[3 + u])]
            self.add_module(f"up{u}", nn.ModuleList([InverseBlock(above, out, str(level + 1)), nn.Sequential(*blocks)]))
            above = out
        self.out_channels = cs[8]

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        skips = [self.conv_input(voxels)]
        for s in range(1, 5):
            skips.append(getattr(self, f"stage{s}")(skips[-1]))
        x = skips[4]
        for u in range(1, 5):
            inverse, blocks = getattr(self, f"up{u}")
            fine = skips[4 - u]
            up = inverse(x, fine)
            x = blocks(fine.with_features(torch.cat([up.features, fine.features], dim=1)))
        return x


__all__ = ["MINKUNET_LAYERS", "MINKUNET_PLANES", "MinkUNet"]
