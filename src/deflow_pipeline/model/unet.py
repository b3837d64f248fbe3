"""The FastFlow3D U-Net: a shared encoder for both frames' pseudo-images, fused per scale, decoded to full size."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

#: From this many pillars on, CPU inference is faster in channels-last memory (bench/model.py).
CHANNELS_LAST_MIN_CPU_CELLS = 512 * 512


def use_channels_last(image: Tensor) -> bool:
    """The memory layout of the U-Net's activations, chosen per pass by measurement (bench/model.py prints it):
    channels-last on GPUs and for large CPU inference passes, channels-first for CPU training (oneDNN's
    channels-last convolution backward is slow). The layout changes float rounding only, never the maths."""
    if image.is_cuda:
        return True
    return not torch.is_grad_enabled() and image.shape[-2] * image.shape[-1] >= CHANNELS_LAST_MIN_CPU_CELLS


class ConvBlock(nn.Module):
    """Conv 3×3 → BatchNorm2d → GELU; the norm is skipped for a 1 × 1 output (batch statistics of one value)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1)
        self.norm = nn.BatchNorm2d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        x = self.conv(x)
        if x.shape[-2:] != (1, 1):
            x = self.norm(x)
        return F.gelu(x)


def encoder_stage(in_channels: int, out_channels: int, repeats: int) -> nn.Sequential:
    """One stride-2 block, then ``repeats`` blocks at the same width."""
    blocks = [ConvBlock(in_channels, out_channels, stride=2)]
    blocks += [ConvBlock(out_channels, out_channels) for _ in range(repeats)]
    return nn.Sequential(*blocks)


class UpSkip(nn.Module):
    """Fuse a coarse map (1×1 conv, bilinear ×2) with a skip map (1×1 conv), then two plain 3×3 convs."""

    def __init__(self, coarse_channels: int, skip_channels: int, latent_channels: int) -> None:
        super().__init__()
        self.project_coarse = nn.Conv2d(coarse_channels, latent_channels, 1)
        self.project_skip = nn.Conv2d(skip_channels, latent_channels, 1)
        self.fuse = nn.Sequential(
            nn.Conv2d(2 * latent_channels, latent_channels, 3, padding=1),
            nn.Conv2d(latent_channels, latent_channels, 3, padding=1),
        )

    def forward(self, coarse: Tensor, skip: Tensor) -> Tensor:
        up = F.interpolate(self.project_coarse(coarse), scale_factor=2, mode="bilinear", align_corners=False)
        return self.fuse(torch.cat([up, self.project_skip(skip)], dim=1))


class FastFlow3DUNet(nn.Module):
    """Pseudo-images of pc0 and pc1 (B, C, H, W each) → (B, 64, H, W) features; H and W divisible by 8."""

    def __init__(self, in_channels: int = 32) -> None:
        super().__init__()
        self.encoder = nn.ModuleList(
            [encoder_stage(in_channels, 64, 3), encoder_stage(64, 128, 5), encoder_stage(128, 256, 5)]
        )
        self.decoder = nn.ModuleList(
            [UpSkip(512, 256, 256), UpSkip(256, 128, 128), UpSkip(128, 2 * in_channels, 64)]
        )
        self.head = nn.Conv2d(64, 64, 3, padding=1)

    def encode(self, image: Tensor) -> list[Tensor]:
        features = [image]
        for stage in self.encoder:
            features.append(stage(features[-1]))
        return features  # full, 1/2, 1/4, 1/8 resolution

    def forward(self, image0: Tensor, image1: Tensor) -> Tensor:
        if use_channels_last(image0):
            image0 = image0.contiguous(memory_format=torch.channels_last)
            image1 = image1.contiguous(memory_format=torch.channels_last)
        # The encoder runs on each frame separately (as trained: separate batch statistics), then each
        # scale is concatenated [pc0, pc1].
        fused = [torch.cat(pair, dim=1) for pair in zip(self.encode(image0), self.encode(image1))]
        x = fused[3]
        for block, skip in zip(self.decoder, (fused[2], fused[1], fused[0])):
            x = block(x, skip)
        return self.head(x)
