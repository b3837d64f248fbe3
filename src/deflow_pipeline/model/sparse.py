"""Sparse 3D convolutions in plain PyTorch: what spconv computes, on any device, with no compiled extension.

A :class:`SparseVoxels` holds a batch's active voxels, ``coords`` (M, 4) = (sample, x, y, z), and features (M, C).
Each convolution builds a rulebook (per kernel tap, its (output row, input row) pairs, by looking voxel keys up in a
sorted list), then per tap gathers, multiplies and ``index_add``s. Within a tap an output row appears once, so every
output is the same sum in the same order at any thread count (spconv's CPU scatter races); at one thread it equals
spconv's bit for bit (``bench/sparse_conv.py``).

- :class:`SubMConv3d` (kernel 3 or 1): output rows are the input rows; kernel 1 is spconv's
  ``features @ weight.view(in, out)``, a re-reading of its buffer (spconv issue #450), which the authors' weights assume;
- :class:`SparseConv3d` (kernel 2, stride 2): voxel ``floor(v / 2)`` on spconv's grid ``floor((n − 2) / 2) + 1``,
  so a voxel whose parent falls beyond it is dropped;
- :class:`SparseInverseConv3d`: back onto the rows a :class:`SparseConv3d` came from; a dropped parent's rows get 0.

Weights are stored as spconv's, ``(out, kx, ky, kz, in)``; the convolution is a cross-correlation, as spconv's.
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
    """Per kernel tap (in (kx, ky, kz) row-major order), the output rows it feeds and the input row each reads:
    within a tap an output row appears at most once."""

    pairs: tuple[tuple[Tensor, Tensor], ...]  # per tap: (output rows, input rows)
    num_out: int


def _apply(rulebook: Rulebook, features: Tensor, weight: Tensor) -> Tensor:
    """Σ over taps of W_tap · in, tap after tap: ``out[rows_out] += in[rows_in] @ W_tapᵀ`` (each output row at most
    once per tap); ``weight`` (out, taps..., in)."""
    out_channels = weight.shape[0]
    taps = weight.reshape(out_channels, -1, weight.shape[-1])  # (out, T, in)
    out = features.new_zeros((rulebook.num_out, out_channels))
    for tap, (rows_out, rows_in) in enumerate(rulebook.pairs):
        if len(rows_out):
            out = out.index_add(0, rows_out, features[rows_in] @ taps[:, tap].t())
    return out


def submanifold_rulebook(voxels: SparseVoxels) -> Rulebook:
    """The 27 taps of a 3×3×3 submanifold convolution: input v + (a−1, b−1, c−1) feeds output v.

    A neighbour's key is the voxel's plus the offset's (keys are row-major in (sample, x, y, z)), looked up in the
    sorted keys; tap 26 − t is tap t mirrored (w = v + o exactly when v = w − o), so half the taps are searched.
    """
    keys = voxels.keys()
    sorted_keys, order = torch.sort(keys)
    count = len(keys)
    _, size_y, size_z = voxels.shape
    axes = voxels.coords[:, 1:].unbind(1)
    pairs: list[tuple[Tensor, Tensor] | None] = [None] * 27
    every = torch.arange(count, device=keys.device)
    pairs[13] = (every, every)  # the centre tap: every voxel reads itself
    offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]
    for tap, offset in enumerate(offsets[:13]):
        inside = torch.ones(count, dtype=torch.bool, device=keys.device)
        for step, coordinate, limit in zip(offset, axes, voxels.shape):
            if step < 0:
                inside &= coordinate > 0
            elif step > 0:
                inside &= coordinate < limit - 1
        queries = keys + (offset[0] * size_y + offset[1]) * size_z + offset[2]
        position = torch.searchsorted(sorted_keys, queries).clamp_(max=max(count - 1, 0))
        found = inside & (sorted_keys[position] == queries) if count else inside
        rows_out = torch.nonzero(found).squeeze(1)
        rows_in = order[position[rows_out]]
        pairs[tap], pairs[26 - tap] = (rows_out, rows_in), (rows_in, rows_out)
    return Rulebook(tuple(pair for pair in pairs if pair is not None), count)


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
        rows = torch.nonzero(inside).squeeze(1)  # fine rows with a parent on the coarse grid
        coarse_keys, parent = torch.unique(voxel_keys(parent_coords[rows], coarse_shape), sorted=True, return_inverse=True)
        remainder = voxels.coords[rows, 1:] - 2 * parent_coords[rows, 1:]
        tap = remainder[:, 0] * 4 + remainder[:, 1] * 2 + remainder[:, 2]  # (v_x mod 2, v_y mod 2, v_z mod 2) row-major
        # Each coarse voxel has at most one child per tap: the tap's pairs (coarse row, fine row).
        rulebook = Rulebook(tuple((parent[tap == t], rows[tap == t]) for t in range(8)), len(coarse_keys))
        out = _apply(rulebook, voxels.features, self.weight)
        coords = _coords_of(coarse_keys, coarse_shape)
        rulebooks = {key: value for key, value in voxels.rulebooks.items() if not key.startswith("subm:")}  # another level
        rulebooks[f"down:{self.name}"] = Rulebook(tuple((fine, coarse) for coarse, fine in rulebook.pairs), len(voxels.coords))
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
        if not isinstance(rulebook, Rulebook):
            raise ValueError(f"inverse convolution {self.name!r}: no strided convolution of that name came before it")
        return fine.with_features(_apply(rulebook, voxels.features, self.weight))  # the strided pairs, reversed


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


__all__ = ["Rulebook", "SparseBatchNorm", "SparseSyncBatchNorm", "convert_sync_batchnorm", "SparseConv3d", "SparseInverseConv3d", "SparseReLU", "SparseVoxels",
           "SubMConv3d", "lookup", "strided_shape", "submanifold_rulebook", "voxel_keys"]
