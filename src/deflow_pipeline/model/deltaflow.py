"""DeltaFlow (Zhang et al., NeurIPS 2025) in plain PyTorch: N frames → per-frame voxel features → their decay-
weighted differences from t1 on one sparse grid → a sparse U-Net → a point head for pc0.

Every frame is in the ego frame of t1 (``contracts.pairs.read_window``). Each frame of each sample is voxelized
(``floor((p − min) / voxel)`` in float32, points off the grid dropped) and encoded: 9 values per point → Linear →
BN (eps 1e-3, statistics of that frame of that sample, as the authors' per-call encoder) → ReLU, a voxel's feature
its points' mean. On the union of the frames' voxels

    D(v) = (1 / (N − 1)) · Σ_{i=0}^{N−2} λ^i · (F_t1(v) − F_i(v)),  i = 0 for pc0, 1 for the sweep before, ...

(0 where a frame has no point). The U-Net's output at a pc0 point's voxel, with the point's own feature, gives its
residual flow. Frames are ordered by number (the authors sort keys as strings, misordering ten or more); the head
gathers by voxel row, not through a dense grid; in training it runs per sample, as the authors' loop
(``head_norm: per_sample``), or once over the micro-batch (``pooled``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from deflow_pipeline.model.config import DeltaFlowConfig
from deflow_pipeline.model.deflow import ModelOutput
from deflow_pipeline.model.minkunet import MINKUNET_LAYERS, MINKUNET_PLANES, MinkUNet
from deflow_pipeline.model.sparse import SparseVoxels, lookup, voxel_keys

POINT_CHANNELS = 16


class PointEncoder(nn.Module):
    """Linear(9 → 16, no bias) → BatchNorm1d(16, eps 1e-3, momentum 0.01) → ReLU, named as the authors' keys."""

    def __init__(self) -> None:
        super().__init__()
        self.feature_net = _FeatureNet()

    def forward(self, features: Tensor) -> Tensor:
        return torch.relu(self.feature_net.pfn_layers[0](features))


class _FeatureNet(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.pfn_layers = nn.ModuleList([nn.Sequential(
            nn.Linear(9, POINT_CHANNELS, bias=False), nn.BatchNorm1d(POINT_CHANNELS, eps=1e-3, momentum=0.01))])


@dataclass(frozen=True)
class EncodedFrame:
    """One frame of one sample: its in-grid points' features and voxels."""

    point_keys: Tensor  # (P,) voxel key of each in-grid point
    point_features: Tensor  # (P, 16)
    voxel_keys: Tensor  # (V,) sorted
    voxel_features: Tensor  # (V, 16) mean of its points' features
    in_range: Tensor  # (n,) over the frame's points


class PointHead(nn.Module):
    """[backbone feature, point feature] → Linear 32 → BN → ReLU → Linear 3 (``flowdecoder.PPmodel_flow``)."""

    def __init__(self) -> None:
        super().__init__()
        self.PPmodel_flow = nn.Sequential(nn.Linear(32, 32), nn.BatchNorm1d(32), nn.ReLU(), nn.Linear(32, 3))

    def forward(self, voxel_features: Tensor, point_features: Tensor) -> Tensor:
        return self.PPmodel_flow(torch.cat([voxel_features, point_features], dim=1))


class _Gru(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.convz, self.convr, self.convq = (nn.Conv1d(32, 16, 1) for _ in range(3))


class GRUHead(nn.Module):
    """One GRU step with h = the backbone feature, x = the point feature (``z``, ``r`` from [h, x],
    ``q = tanh(W_q[r·h, x])``, ``h' = (1 − z)·h + z·q``), then Linear 32 → BN → GELU → Linear 3 on [h', x]."""

    def __init__(self) -> None:
        super().__init__()
        self.gru = _Gru()
        self.decoder = nn.Sequential(nn.Linear(32, 32), nn.BatchNorm1d(32), nn.GELU(), nn.Linear(32, 3))

    def forward(self, voxel_features: Tensor, point_features: Tensor) -> Tensor:
        h, x = voxel_features, point_features
        hx = torch.cat([h, x], dim=1).unsqueeze(2)
        z, r = torch.sigmoid(self.gru.convz(hx)).squeeze(2), torch.sigmoid(self.gru.convr(hx)).squeeze(2)
        q = torch.tanh(self.gru.convq(torch.cat([r * h, x], dim=1).unsqueeze(2))).squeeze(2)
        h = (1 - z) * h + z * q
        return self.decoder(torch.cat([h, x], dim=1))


class DeltaFlow(nn.Module):
    """The whole model; state-dict keys as the authors' (``pc2voxel``, ``backbone``, ``flowdecoder``)."""

    def __init__(self, config: DeltaFlowConfig | None = None) -> None:
        super().__init__()
        self.config = config or DeltaFlowConfig(name="deltaflow")
        self.grid = self.config.grid
        self.pc2voxel = PointEncoder()
        self.backbone = MinkUNet(MINKUNET_PLANES, MINKUNET_LAYERS[self.config.backbone])
        self.flowdecoder: nn.Module = PointHead() if self.config.decoder == "point" else GRUHead()

    def encode(self, points: Tensor) -> EncodedFrame:
        """One frame of one sample (its points (n, 3), ego frame of t1)."""
        settings, shape = self.config, self.config.grid_shape
        points = points.to(torch.float32)
        low = points.new_tensor(settings.point_cloud_range_m[:3])
        size = points.new_tensor(settings.voxel_size_m)
        cell = torch.floor((points - low) / size)  # float32 true division, as the authors' voxelizer
        limits = points.new_tensor(shape)
        in_range = ((cell >= 0) & (cell < limits)).all(dim=1) & torch.isfinite(points).all(dim=1)
        kept, cell = points[in_range], cell[in_range].to(torch.int64)
        keys = voxel_keys(torch.cat([torch.zeros_like(cell[:, :1]), cell], dim=1), shape)
        voxels, inverse, count = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
        mean = kept.new_zeros((len(voxels), 3)).index_add_(0, inverse, kept) / count.unsqueeze(1).to(kept.dtype)
        centre = cell.to(torch.float32) * size + (low + size / 2)
        features = self.pc2voxel(torch.cat([kept, kept - mean[inverse], kept - centre], dim=1))
        voxel_features = features.new_zeros((len(voxels), POINT_CHANNELS)).index_add_(0, inverse, features)
        voxel_features = voxel_features / count.unsqueeze(1).to(features.dtype)
        return EncodedFrame(keys, features, voxels, voxel_features, in_range)

    def forward(self, pc0: Tensor, pc0_batch: Tensor, pc1: Tensor, pc1_batch: Tensor, batch_size: int,
                history: Sequence[tuple[Tensor, Tensor]] = ()) -> ModelOutput:
        """pc0, pc1: (N, 3) points in the ego frame of t1, *_batch their sample; ``history``: the N − 2 frames
        before pc0, oldest first, each ``(points, sample)`` in the ego frame of t1 (``batches.PairBatch.history``)."""
        settings, shape = self.config, self.config.grid_shape
        if len(history) != settings.num_frames - 2:
            raise ValueError(f"a {settings.num_frames}-frame DeltaFlow takes {settings.num_frames - 2} history frame(s), "
                             f"not {len(history)}")
        # Frame i = 0 is pc0, i = 1 the sweep before it, ...: numeric order, newest first.
        earlier = [(pc0, pc0_batch), *reversed(list(history))]
        weights = [settings.decay_factor**i for i in range(len(earlier))]
        flow = pc0.new_zeros((len(pc0), 3), dtype=torch.float32)
        in_range = torch.zeros(len(pc0), dtype=torch.bool, device=pc0.device)
        deltas, coords, heads = [], [], []
        for b in range(batch_size):
            t1 = self.encode(pc1[pc1_batch == b])
            frames = [self.encode(points[index == b]) for points, index in earlier]
            union = torch.unique(torch.cat([t1.voxel_keys, *(frame.voxel_keys for frame in frames)]), sorted=True)
            order = torch.arange(len(union), device=union.device)
            delta = t1.voxel_features.new_zeros((len(union), POINT_CHANNELS))
            delta.index_add_(0, lookup(union, order, t1.voxel_keys), t1.voxel_features * sum(weights))
            for weight, frame in zip(weights, frames):
                delta.index_add_(0, lookup(union, order, frame.voxel_keys), frame.voxel_features * -weight)
            deltas.append(delta / (settings.num_frames - 1))
            x, y, z = shape
            coords.append(torch.stack([torch.full_like(union, b), union // (y * z) % x, union // z % y, union % z], dim=1))
            heads.append((frames[0], lookup(union, order, frames[0].point_keys), sum(len(d) for d in deltas[:-1])))
        voxels = SparseVoxels(torch.cat(deltas), torch.cat(coords), shape, batch_size)
        features = self.backbone(voxels).features
        rows, point_features, masks = [], [], []
        for b, (frame, row, start) in enumerate(heads):
            rows.append(row + start)
            point_features.append(frame.point_features)
            masks.append((b, frame.in_range))
        if self.training and settings.head_norm == "per_sample":  # the authors' head runs once per sample
            residual = torch.cat([self.flowdecoder(features[row], point) for row, point in zip(rows, point_features)])
        else:
            residual = self.flowdecoder(features[torch.cat(rows)], torch.cat(point_features))
        offset = 0
        for b, mask in masks:
            where = torch.nonzero(pc0_batch == b).squeeze(1)[mask]
            flow[where] = residual[offset : offset + len(where)].float()
            in_range[where] = True
            offset += len(where)
        return ModelOutput(flow, in_range)


def count_parameters(model: nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())


__all__ = ["DeltaFlow", "GRUHead", "PointEncoder", "PointHead", "count_parameters"]
