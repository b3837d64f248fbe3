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
from deflow_pipeline.settings.metric_names import META_CLASS_CATEGORIES

FRAME_PERIOD_S = 0.1
#: DeFlow's speed groups (m/s): < 0.4, 0.4–1.0, > 1.0.
DEFLOW_SPEED_EDGES_MPS = (0.4, 1.0)
#: DeltaFlow's class weights by meta-class (the authors' ``deltaflowLoss``); a category of none of these groups
#: (signs, cones, animals, ...) counts as BACKGROUND.
DELTAFLOW_CLASS_WEIGHTS = {"BACKGROUND": 0.1, "CAR": 1.0, "PEDESTRIAN": 2.0, "WHEELED_VRU": 2.5, "OTHER_VEHICLES": 1.5}
#: Their category term's weights of the three speed groups.
DELTAFLOW_SPEED_WEIGHTS = (0.1, 0.4, 0.5)


def _speed_groups(speed_mps: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    low, high = DEFLOW_SPEED_EDGES_MPS
    return speed_mps < low, (speed_mps >= low) & (speed_mps <= high), speed_mps > high


def deflow_loss(epe: Tensor, speed_mps: Tensor, category: Tensor, instance: Tensor | None = None) -> Tensor:
    """Paper eq. 7: the sum over the three speed groups of each group's mean EPE (an empty group adds 0)."""
    total = epe.new_zeros(())
    for mask in _speed_groups(speed_mps):
        if mask.any():
            total = total + epe[mask].mean()
    return total


def fastflow3d_loss(epe: Tensor, speed_mps: Tensor, category: Tensor, instance: Tensor | None = None) -> Tensor:
    """Mean of per-point EPE weighted 1.0 for foreground (category > 0) and 0.1 for background."""
    weight = torch.where(category > 0, 1.0, 0.1).to(epe.dtype)
    return (weight * epe).mean()


def zeroflow_loss(epe: Tensor, speed_mps: Tensor, category: Tensor, instance: Tensor | None = None) -> Tensor:
    """Mean of per-point EPE weighted ``clamp(1.8·s − 0.8, 0.1, 1.0)`` with s the label speed in m/s."""
    weight = torch.clamp(1.8 * speed_mps - 0.8, 0.1, 1.0).to(epe.dtype)
    return (weight * epe).mean()


def meta_class_index(category: Tensor) -> Tensor:
    """Each av2 category index's meta-class, numbered in :data:`DELTAFLOW_CLASS_WEIGHTS`'s order (0: BACKGROUND)."""
    lookup = torch.zeros(int(max(max(v) for v in META_CLASS_CATEGORIES.values())) + 1, dtype=torch.int64, device=category.device)
    for number, meta in enumerate(DELTAFLOW_CLASS_WEIGHTS):
        lookup[list(META_CLASS_CATEGORIES[meta])] = number
    return lookup[category.to(torch.int64).clamp(0, len(lookup) - 1)]


def deltaflow_loss(epe: Tensor, speed_mps: Tensor, category: Tensor, instance: Tensor | None = None) -> Tensor:
    """DeltaFlow's loss, as the authors' ``deltaflowLoss``: DeFlow's three speed groups, plus

    - a category term: Σ over meta-classes c of w_c · (0.1·mean EPE below 0.4 m/s + 0.4·mean EPE in 0.4–1.0 +
      0.5·mean EPE above 1.0), each mean over class c's points (an empty group adds 0);
    - an instance term: over every instance id present, **0 (no object) included** as theirs, whose mean speed
      exceeds 0.4 m/s: w_c · e · exp(e), e its mean EPE and c the most common meta-class of its points; averaged
      over those instances (0 when none). ``instance``: the store's per-point ids (``flow_instance_id``).
    """
    if instance is None:
        raise ValueError("the deltaflow loss needs instance ids: the store's flow_instance_id")
    weights = epe.new_tensor(list(DELTAFLOW_CLASS_WEIGHTS.values()))
    meta = meta_class_index(category)
    total = deflow_loss(epe, speed_mps, category)
    for number in range(len(weights)):
        in_class = meta == number
        for weight, group in zip(DELTAFLOW_SPEED_WEIGHTS, _speed_groups(speed_mps)):
            mask = in_class & group
            if mask.any():
                total = total + weights[number] * weight * epe[mask].mean()
    counted, instance_sum = 0, epe.new_zeros(())
    for identity in torch.unique(instance):
        mask = instance == identity
        if speed_mps[mask].mean() <= DEFLOW_SPEED_EDGES_MPS[0]:
            continue
        error = epe[mask].mean()
        instance_sum = instance_sum + weights[torch.mode(meta[mask]).values] * error * torch.exp(error)
        counted += 1
    return total + (instance_sum / counted if counted else instance_sum)


LOSSES: dict[str, Callable[[Tensor, Tensor, Tensor, Tensor | None], Tensor]] = {
    "deflow": deflow_loss,
    "fastflow3d": fastflow3d_loss,
    "zeroflow": zeroflow_loss,
    "deltaflow": deltaflow_loss,
}


def loss_targets(in_range: Tensor, flow_m: Tensor, is_valid: Tensor, invalid_points: InvalidPoints) -> tuple[Tensor, Tensor]:
    """(target residual flow, which points count) for a supervised loss: points whose track ends at t0 count with residual
    0 (``zero_residual``, the authors') or not at all (``exclude``, as av2's metric); points outside the grid never count."""
    if invalid_points == "zero_residual":
        return torch.where(is_valid[:, None], flow_m, torch.zeros_like(flow_m)), in_range
    return flow_m, in_range & is_valid


def batch_loss(name: LossName, predicted_m: Tensor, target_m: Tensor, use: Tensor, category: Tensor, batch_index: Tensor,
               batch_size: int, instance: Tensor | None = None) -> Tensor:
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
            total = total + function(epe[mask], speed_mps[mask], category[mask], None if instance is None else instance[mask])
    return total / batch_size
