"""SeFlow's self-supervised losses (Zhang et al., ECCV 2024) on residual flows, from points and pseudo-labels only.

With P the pc0 points in the grid (ego frame t1), Q the pc1 points, f the predicted residual, P̂ = P + f, ``l``/``m``
the pc0/pc1 cluster labels (0 static, k ≥ 1 a dynamic cluster) and TC the truncated chamfer (both directions,
squared distances above τ = 4 m² dropped, not clamped; an empty direction adds 0):

- ``chamfer`` = TC(P̂, Q); ``dynamic_chamfer`` = TC(P̂[l > 0], Q[m > 0]) when both sides have more than 256 points;
- ``static`` = mean over l = 0 of ‖f‖;
- ``cluster`` (same gate): per cluster, the target is q − p of the member farthest from pc1 whose nearest pc1
  point is dynamic (no gradient); the loss is the mean of ‖f − g_k‖ over all such clusters' members.

The batch loss is the mean over pairs of the weighted sum, as the paper writes it (the reference's releases sum
over the batch, or reduce each term its own way, which reweights the terms). Nearest neighbours are searched on
detached coordinates (a k-d tree on the CPU, chunked ``torch.cdist`` on a GPU); distances are then taken in torch,
so gradients flow through the matched points as through a chamfer kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

TRUNCATE_M2 = 4.0
DYNAMIC_GATE_POINTS = 256
_CHUNK_ROWS = 4096  # chunked cdist on a GPU: 4096 × N distances at a time


@dataclass(frozen=True)
class SeFlowWeights:
    chamfer: float = 1.0
    dynamic_chamfer: float = 1.0
    static: float = 1.0
    cluster: float = 1.0


@dataclass(frozen=True)
class SeFlowTerms:
    """One pair's loss terms (0-d tensors)."""

    chamfer: Tensor
    dynamic_chamfer: Tensor
    static: Tensor
    cluster: Tensor

    def total(self, weights: SeFlowWeights) -> Tensor:
        return (weights.chamfer * self.chamfer + weights.dynamic_chamfer * self.dynamic_chamfer
                + weights.static * self.static + weights.cluster * self.cluster)


def nearest(a: Tensor, b: Tensor) -> Tensor:
    """(len(a),) index of each point of ``a``'s nearest point in ``b`` (no gradient; ties: the lowest index)."""
    if len(b) == 0:
        raise ValueError("nearest neighbours in an empty set")
    a_detached, b_detached = a.detach(), b.detach()
    if a.device.type == "cpu":
        _, index = cKDTree(b_detached.double().numpy()).query(a_detached.double().numpy(), k=1)
        return torch.from_numpy(np.asarray(index, dtype=np.int64))
    parts = [torch.cdist(chunk.float(), b_detached.float()).argmin(dim=1) for chunk in a_detached.split(_CHUNK_ROWS)]
    return torch.cat(parts)


def squared_distance_to(a: Tensor, b: Tensor) -> Tensor:
    """(len(a),) d²(a_i, b), differentiable in both (through the matched points)."""
    return ((a - b[nearest(a, b)]) ** 2).sum(dim=1)


def _truncated_mean(squared: Tensor, truncate_m2: float) -> Tensor:
    kept = squared[squared <= truncate_m2]
    return kept.mean() if len(kept) else squared.sum() * 0.0


def truncated_chamfer(a: Tensor, b: Tensor, truncate_m2: float = TRUNCATE_M2) -> Tensor:
    """TC(A, B): the two directions' means of the squared nearest distances at most ``truncate_m2``."""
    if len(a) == 0 or len(b) == 0:
        return a.sum() * 0.0 + b.sum() * 0.0
    return _truncated_mean(squared_distance_to(a, b), truncate_m2) + _truncated_mean(squared_distance_to(b, a), truncate_m2)


def seflow_terms(
    pc0_m: Tensor, flow_m: Tensor, pc1_m: Tensor, pc0_cluster: Tensor, pc1_cluster: Tensor,
    truncate_m2: float = TRUNCATE_M2, gate_points: int = DYNAMIC_GATE_POINTS,
) -> SeFlowTerms:
    """The four terms for one pair: pc0 (N0, 3) with its predicted residual flow (N0, 3), pc1 (N1, 3), all in
    the ego frame of t1 and inside the grid; clusters (N0,), (N1,) int, 0 = static or unclustered."""
    zero = flow_m.sum() * 0.0
    moved = pc0_m + flow_m
    chamfer = truncated_chamfer(moved, pc1_m, truncate_m2)
    static_mask = pc0_cluster == 0
    static = torch.linalg.vector_norm(flow_m[static_mask], dim=1).mean() if static_mask.any() else zero
    dynamic0, dynamic1 = pc0_cluster > 0, pc1_cluster > 0
    if int(dynamic0.sum()) <= gate_points or int(dynamic1.sum()) <= gate_points:
        return SeFlowTerms(chamfer, zero, static, zero)
    dynamic_chamfer = truncated_chamfer(moved[dynamic0], pc1_m[dynamic1], truncate_m2)
    return SeFlowTerms(chamfer, dynamic_chamfer, static, cluster_loss(pc0_m, flow_m, pc1_m, pc0_cluster, dynamic1))


def cluster_loss(pc0_m: Tensor, flow_m: Tensor, pc1_m: Tensor, pc0_cluster: Tensor, pc1_dynamic: Tensor) -> Tensor:
    """Mean over the members of the usable clusters of ‖f − g_k‖ (see the module docstring); 0 if none."""
    with torch.no_grad():
        neighbour = nearest(pc0_m, pc1_m)
        distance = ((pc0_m - pc1_m[neighbour]) ** 2).sum(dim=1)
        targets = torch.zeros_like(pc0_m)
        used = torch.zeros(len(pc0_m), dtype=torch.bool, device=pc0_m.device)
        for k in torch.unique(pc0_cluster[pc0_cluster > 0]).tolist():
            members = torch.nonzero(pc0_cluster == k).flatten()
            # largest displacement first; a stable sort keeps the order of equal distances deterministic
            order = members[torch.sort(distance[members], descending=True, stable=True).indices]
            hits = order[pc1_dynamic[neighbour[order]]]
            if len(hits) == 0:
                continue
            first = int(hits[0])
            targets[members] = pc1_m[neighbour[first]] - pc0_m[first]
            used[members] = True
    if not used.any():
        return flow_m.sum() * 0.0
    return torch.linalg.vector_norm(flow_m[used] - targets[used], dim=1).mean()


def seflow_batch_loss(
    pc0_m: Tensor, flow_m: Tensor, pc0_use: Tensor, pc0_batch: Tensor, pc0_cluster: Tensor,
    pc1_m: Tensor, pc1_use: Tensor, pc1_batch: Tensor, pc1_cluster: Tensor,
    batch_size: int, weights: SeFlowWeights, truncate_m2: float = TRUNCATE_M2, gate_points: int = DYNAMIC_GATE_POINTS,
) -> Tensor:
    """Mean over the batch's pairs of the weighted SeFlow terms on the points where ``*_use`` (in the grid).

    A pair without usable points on either side contributes 0 (and still counts in the mean).
    """
    total = flow_m.sum() * 0.0
    for b in range(batch_size):
        mask0, mask1 = pc0_use & (pc0_batch == b), pc1_use & (pc1_batch == b)
        if mask0.any() and mask1.any():
            terms = seflow_terms(pc0_m[mask0], flow_m[mask0], pc1_m[mask1], pc0_cluster[mask0], pc1_cluster[mask1],
                                 truncate_m2, gate_points)
            total = total + terms.total(weights)
    return total / batch_size
