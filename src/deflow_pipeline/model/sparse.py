"""Sparse 3D convolutions in plain PyTorch: what spconv computes, on any device, with no compiled extension.

A :class:`SparseVoxels` is a set of active voxels of a batch, ``coords`` (M, 4) = (sample, x, y, z), with their
features (M, C). Three convolutions, each a rulebook (which input row feeds which output row through which
kernel tap) built by looking voxel keys up in a sorted key list, as a table of each output row's input row per tap (−1: none), then per
tap a gather (a missing input reads a zero row) and a matrix product, summed over the taps in tap order. No
scatter: each output value is the same sum in the same order at any thread count, and the gathers are dense.

- :class:`SubMConv3d` (kernel 3, or 1): the output rows are the input rows (submanifold); kernel 1 reproduces
  spconv's product ``features @ weight.view(in, out)``, a re-reading of its stored buffer, not its transpose
  (spconv issue #450; the authors' weights were trained with it);
- :class:`SparseConv3d` (kernel 2, stride 2): output voxel ``floor(v / 2)``, on spconv's output grid
  ``floor((n − 2) / 2) + 1`` per axis, so a voxel whose parent falls beyond it is dropped (that rule decides which
  voxels reach a U-Net's bottleneck);
- :class:`SparseInverseConv3d` (kernel 2): back onto the rows a :class:`SparseConv3d` came from, by its rulebook;
  a row whose parent was dropped gets 0.

Weights are stored as spconv stores them, ``(out, kx, ky, kz, in)``, so checkpoints of spconv models load as
they are; the convolution is a cross-correlation, as spconv's and ``torch.nn.functional.conv3d``'s are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn


@dataclass
class SparseVoxels:
    """Active voxels of a batch: ``coords`` (M, 4) int64 (sample, x, y, z), ``features`` (M, C), on a grid of
    ``shape`` (X, Y, Z). ``rulebooks`` carries what later layers reuse (a level's submanifold rulebook, the
    strided convolutions' rulebooks for the inverse ones), keyed by name."""

    features: Tensor
    coords: Tensor
    shape: tuple[int, int, int]
    batch_size: int
    rulebooks: dict[str, object] = field(default_factory=dict)

    def with_features(self, features: Tensor) -> SparseVoxels:
        return SparseVoxels(features, self.coords, self.shape, self.batch_size, self.rulebooks)

    def keys(self) -> Tensor:
        return voxel_keys(self.coords, self.shape)


def voxel_keys(coords: Tensor, shape: tuple[int, int, int]) -> Tensor:
    """One int64 per voxel, ordered as (sample, x, y, z) lexicographically."""
    x, y, z = shape
    return ((coords[:, 0] * x + coords[:, 1]) * y + coords[:, 2]) * z + coords[:, 3]


def lookup(sorted_keys: Tensor, order: Tensor, queries: Tensor) -> Tensor:
    """Row of each query key among the keys (``sorted_keys`` = keys[order]), or -1 where it is absent."""
    position = torch.searchsorted(sorted_keys, queries).clamp_(max=max(len(sorted_keys) - 1, 0))
    if len(sorted_keys) == 0:
        return torch.full_like(queries, -1)
    found = sorted_keys[position] == queries
    return torch.where(found, order[position], torch.full_like(position, -1))


@dataclass(frozen=True)
class Rulebook:
    """Per output row and kernel tap, the input row it reads (−1: none); taps in (kx, ky, kz) row-major order."""

    table: Tensor  # (M_out, T) int64


def _apply(rulebook: Rulebook, features: Tensor, weight: Tensor) -> Tensor:
    """Σ over taps of W_tap · in(table[:, tap]); ``weight`` (out, taps..., in)."""
    out_channels = weight.shape[0]
    taps = weight.reshape(out_channels, -1, weight.shape[-1])  # (out, T, in)
    padded = torch.cat([features, features.new_zeros((1, features.shape[1]))])  # row −1: the zero row
    out = features.new_zeros((len(rulebook.table), out_channels))
    for tap in range(rulebook.table.shape[1]):
        rows = rulebook.table[:, tap]
        out = out + padded[rows] @ taps[:, tap].t()
    return out


def submanifold_rulebook(voxels: SparseVoxels) -> Rulebook:
    """The 27 taps of a 3×3×3 submanifold convolution: input v + (a−1, b−1, c−1) feeds output v."""
    keys = voxels.keys()
    sorted_keys, order = torch.sort(keys)
    limits = torch.tensor(voxels.shape, device=keys.device)
    columns = []
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):
            for c in (-1, 0, 1):
                neighbour = voxels.coords + torch.tensor([0, a, b, c], device=keys.device)
                inside = ((neighbour[:, 1:] >= 0) & (neighbour[:, 1:] < limits)).all(dim=1)
                rows = torch.full_like(keys, -1)
                rows[inside] = lookup(sorted_keys, order, voxel_keys(neighbour[inside], voxels.shape))
                columns.append(rows)
    return Rulebook(torch.stack(columns, dim=1) if columns else torch.zeros((0, 27), dtype=torch.int64))


class SubMConv3d(nn.Module):
    """Submanifold convolution, kernel 3 (no bias, as the U-Net's) or kernel 1 (spconv's 1×1 product, with bias).

    ``rulebook``: a name under which the kernel-3 rulebook is kept on the voxels, so the layers of one level build
    it once.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = False, rulebook: str = "") -> None:
        super().__init__()
        if kernel_size not in (1, 3):
            raise ValueError(f"submanifold kernel {kernel_size}: 1 or 3")
        self.in_channels, self.out_channels, self.kernel_size, self.rulebook = in_channels, out_channels, kernel_size, rulebook
        self.weight = nn.Parameter(torch.empty(out_channels, kernel_size, kernel_size, kernel_size, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        _init(self.weight, self.bias, in_channels * kernel_size**3)

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        if self.kernel_size == 1:
            # spconv's 1×1 path: its (out, 1, 1, 1, in) buffer re-read row-major as (in, out), not transposed.
            out = voxels.features @ self.weight.reshape(self.in_channels, self.out_channels)
        else:
            key = f"subm:{self.rulebook}"
            rulebook = voxels.rulebooks.get(key) if self.rulebook else None
            if not isinstance(rulebook, Rulebook):
                rulebook = submanifold_rulebook(voxels)
                if self.rulebook:
                    voxels.rulebooks[key] = rulebook
            out = _apply(rulebook, voxels.features, self.weight)
        if self.bias is not None:
            out = out + self.bias
        return voxels.with_features(out)


def strided_shape(shape: tuple[int, int, int]) -> tuple[int, int, int]:
    """spconv's output size for kernel 2, stride 2, no padding: ``floor((n − 2) / 2) + 1`` per axis."""
    return tuple((n - 2) // 2 + 1 for n in shape)  # type: ignore[return-value]


@dataclass(frozen=True)
class DownRulebook:
    """A strided convolution's rulebook: each fine row's parent (−1: beyond the coarse grid) and its tap."""

    parent: Tensor  # (M_fine,) row of the coarse voxel, or -1
    tap: Tensor  # (M_fine,) 0..7: (v_x mod 2, v_y mod 2, v_z mod 2) row-major
    fine_shape: tuple[int, int, int]


class SparseConv3d(nn.Module):
    """Kernel 2, stride 2, no bias: output voxel ``floor(v / 2)`` where it lies on the coarse grid; its rulebook is
    kept on the output as ``down:<name>`` for the :class:`SparseInverseConv3d` of that name."""

    def __init__(self, in_channels: int, out_channels: int, name: str) -> None:
        super().__init__()
        self.name = name
        self.weight = nn.Parameter(torch.empty(out_channels, 2, 2, 2, in_channels))
        _init(self.weight, None, in_channels * 8)

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        coarse_shape = strided_shape(voxels.shape)
        parent_coords = voxels.coords.clone()
        parent_coords[:, 1:] = torch.div(voxels.coords[:, 1:], 2, rounding_mode="floor")
        inside = (parent_coords[:, 1:] < torch.tensor(coarse_shape, device=parent_coords.device)).all(dim=1)
        keys = voxel_keys(parent_coords[inside], coarse_shape)
        coarse_keys, inverse = torch.unique(keys, sorted=True, return_inverse=True)
        parent = torch.full((len(voxels.coords),), -1, dtype=torch.int64, device=keys.device)
        parent[inside] = inverse
        remainder = voxels.coords[:, 1:] - 2 * parent_coords[:, 1:]
        tap = (remainder[:, 0] * 4 + remainder[:, 1] * 2 + remainder[:, 2]).to(torch.int64)
        rulebook = DownRulebook(parent, tap, voxels.shape)
        children = torch.full((len(coarse_keys), 8), -1, dtype=torch.int64, device=keys.device)  # one child per tap
        rows = torch.nonzero(inside).squeeze(1)
        children[parent[rows], tap[rows]] = rows
        out = _apply(Rulebook(children), voxels.features, self.weight)
        coords = _coords_of(coarse_keys, coarse_shape)
        rulebooks = {**voxels.rulebooks, f"down:{self.name}": rulebook}
        rulebooks = {key: value for key, value in rulebooks.items() if not key.startswith("subm:")}  # another level
        return SparseVoxels(out, coords, coarse_shape, voxels.batch_size, rulebooks)


def _coords_of(keys: Tensor, shape: tuple[int, int, int]) -> Tensor:
    x, y, z = shape
    return torch.stack([keys // (x * y * z), keys // (y * z) % x, keys // z % y, keys % z], dim=1)


class SparseInverseConv3d(nn.Module):
    """Kernel 2 back onto the fine rows of the :class:`SparseConv3d` named ``name``: fine row v takes
    ``W[:, v_x mod 2, v_y mod 2, v_z mod 2, :] · in(floor(v / 2))``, 0 where its parent was dropped."""

    def __init__(self, in_channels: int, out_channels: int, name: str) -> None:
        super().__init__()
        self.name = name
        self.weight = nn.Parameter(torch.empty(out_channels, 2, 2, 2, in_channels))
        _init(self.weight, None, in_channels * 8)

    def forward(self, voxels: SparseVoxels, fine: SparseVoxels) -> SparseVoxels:
        """``fine``: the voxels the strided convolution was given (their rows and rulebooks come back)."""
        rulebook = voxels.rulebooks.get(f"down:{self.name}")
        if not isinstance(rulebook, DownRulebook):
            raise ValueError(f"inverse convolution {self.name!r}: no strided convolution of that name came before it")
        # Every tap's product of every coarse row, then each fine row picks its parent's at its own tap (a row
        # whose parent was dropped reads the zero row): one product, no scatter.
        out_channels, in_channels = self.weight.shape[0], self.weight.shape[-1]
        products = voxels.features @ self.weight.permute(1, 2, 3, 0, 4).reshape(8 * out_channels, in_channels).t()
        products = torch.cat([products, products.new_zeros((1, 8 * out_channels))]).reshape(-1, 8, out_channels)
        parent = torch.where(rulebook.parent >= 0, rulebook.parent, torch.full_like(rulebook.parent, len(voxels.features)))
        return fine.with_features(products[parent, rulebook.tap])


def _init(weight: Tensor, bias: Tensor | None, fan_in: int) -> None:
    """PyTorch's default for convolutions (kaiming-uniform with a = √5, i.e. U(±1/√fan_in))."""
    bound = 1 / math.sqrt(fan_in)
    nn.init.uniform_(weight, -bound, bound)
    if bias is not None:
        nn.init.uniform_(bias, -bound, bound)


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over the active voxels' features."""

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:  # type: ignore[override]
        return voxels.with_features(super().forward(voxels.features))


class SparseSyncBatchNorm(nn.SyncBatchNorm):
    """SyncBatchNorm over the active voxels' features (DistributedDataParallel on GPUs)."""

    def forward(self, voxels: SparseVoxels) -> SparseVoxels:  # type: ignore[override]
        return voxels.with_features(super().forward(voxels.features))


def convert_sync_batchnorm(module: nn.Module) -> nn.Module:
    """``torch.nn.SyncBatchNorm.convert_sync_batchnorm`` that keeps the sparse layers sparse: a
    :class:`SparseBatchNorm` becomes a :class:`SparseSyncBatchNorm`, any other BatchNorm a SyncBatchNorm, with
    their statistics and parameters (torch's own would turn the sparse ones into layers that take a tensor)."""
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, nn.SyncBatchNorm):
        kind = SparseSyncBatchNorm if isinstance(module, SparseBatchNorm) else nn.SyncBatchNorm
        converted: nn.Module = kind(module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats)
        converted.load_state_dict(module.state_dict())
        converted.train(module.training)
        return converted
    for name, child in module.named_children():
        module.add_module(name, convert_sync_batchnorm(child))
    return module


class SparseReLU(nn.Module):
    def forward(self, voxels: SparseVoxels) -> SparseVoxels:
        return voxels.with_features(torch.relu(voxels.features))


__all__ = ["DownRulebook", "Rulebook", "SparseBatchNorm", "SparseSyncBatchNorm", "convert_sync_batchnorm", "SparseConv3d", "SparseInverseConv3d", "SparseReLU", "SparseVoxels",
           "SubMConv3d", "lookup", "strided_shape", "submanifold_rulebook", "voxel_keys"]
