"""Training losses on residual flows (metres per pair, about 0.1 s).

Every loss is computed per frame pair over its valid in-range pc0 points, and the batch loss is the mean
over the pairs of the batch: each pair weighs the same whatever its point count. Under DistributedDataParallel
and gradient accumulation the gradient is then the mean over all pairs of the effective batch, so 1 device ×
4 pairs and 2 devices × 2 pairs give the same step.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from deflow_pipeline.model.config import InvalidPoints, LossName

FRAME_PERIOD_S = 0.1
#: DeFlow's speed groups (m/s): < 0.4, 0.4–1.0, > 1.0.
DEFLOW_SPEED_EDGES_MPS = (0.4, 1.0)


def deflow_loss(epe: Tensor, speed_mps: Tensor, category: Tensor) -> Tensor:
    """Paper eq. 7: the sum over the three speed groups of each group's mean EPE (an empty group adds 0)."""
    low, high = DEFLOW_SPEED_EDGES_MPS
    groups = (speed_mps < low, (speed_mps >= low) & (speed_mps <= high), speed_mps > high)
    total = epe.new_zeros(())
    for mask in groups:
        if mask.any():
            total = total + epe[mask].mean()
    return total


def fastflow3d_loss(epe: Tensor, speed_mps: Tensor, category: Tensor) -> Tensor:
    """Mean of per-point EPE weighted 1.0 for foreground (category > 0) and 0.1 for background."""
    weight = torch.where(category > 0, 1.0, 0.1).to(epe.dtype)
    return (weight * epe).mean()


def zeroflow_loss(epe: Tensor, speed_mps: Tensor, category: Tensor) -> Tensor:
    """Mean of per-point EPE weighted ``clamp(1.8·s − 0.8, 0.1, 1.0)`` with s the label speed in m/s."""
    weight = torch.clamp(1.8 * speed_mps - 0.8, 0.1, 1.0).to(epe.dtype)
    return (weight * epe).mean()


LOSSES: dict[str, Callable[[Tensor, Tensor, Tensor], Tensor]] = {
    "deflow": deflow_loss,
    "fastflow3d": fastflow3d_loss,
    "zeroflow": zeroflow_loss,
}



def loss_targets(in_range: Tensor, flow_m: Tensor, is_valid: Tensor, invalid_points: InvalidPoints) -> tuple[Tensor, Tensor]:
    """(target residual flow, which points count) for a supervised loss.

    Points whose track is absent at t1 (``is_valid`` False) have no true position there: ``zero_residual`` keeps
    them with the ego motion alone (residual 0), as the authors train; ``exclude`` leaves them out, as av2's
    metric does. Points outside the model's grid never count (their flow is the ego motion by construction).
    """
    if invalid_points == "zero_residual":
        return torch.where(is_valid[:, None], flow_m, torch.zeros_like(flow_m)), in_range
    return flow_m, in_range & is_valid


def batch_loss(
    name: LossName,
    predicted_m: Tensor,
    target_m: Tensor,
    use: Tensor,
    category: Tensor,
    batch_index: Tensor,
    batch_size: int,
) -> Tensor:
    """Mean over the batch's pairs of the per-pair loss on the points where ``use`` is True.

    A pair without any usable point contributes 0 (and still counts in the mean).
    """
    function = LOSSES[name]
    epe = torch.linalg.vector_norm(predicted_m - target_m, dim=1)
    speed_mps = torch.linalg.vector_norm(target_m, dim=1) / FRAME_PERIOD_S
    total = predicted_m.sum() * 0.0  # keeps the graph connected when no pair has a usable point
    for b in range(batch_size):
        mask = use & (batch_index == b)
        if mask.any():
            total = total + function(epe[mask], speed_mps[mask], category[mask])
    return total / batch_size
