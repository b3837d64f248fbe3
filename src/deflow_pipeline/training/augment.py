"""Training-time augmentation of frame pairs: random height, random flip, jitter (the authors' three options).

Each is off unless asked (the authors' DeFlow recipe uses none; their DeltaFlow recipes all three). They act on a
training batch after it is read: the same change is applied to pc0 and pc1 of a pair, and to its flow label where
the change is not a translation, so the label still says where each point goes. The draws are seeded by (seed, step,
micro-batch): a resumed run augments its steps exactly as an uninterrupted one.

Every frame of a window (its history too) moves with its pair.

- **random height** (probability ``height_p``): both clouds shifted by one ``dz ~ U(low, high)``, ``height_range_m``
  (the authors' −0.5 m to 2.0 m); residual flow is unchanged by a common translation.
- **random flip** (probability ``flip_p``, for x and for y independently): the axis is mirrored in pc0, pc1
  and the flow.
- **jitter** (``jitter_sigma_m`` > 0): independent Gaussian noise on every coordinate of every point, each
  clipped to ±``jitter_clip_m`` (the authors' 0.05 m); labels unchanged.

Where it acts: before the model's grid crops the clouds, as the authors'. They change the raw clouds before the
model warps pc0 into the ego frame of t1; the store's pc0 is warped already, so the change comes after the warp
here. For the flip that is the same cloud (they mirror the poses too, so the warp is mirrored with it); for the
height shift pc0 moves by R·dz in theirs against dz here, which differ by (R − I)·dz: zero for a turn about the
vertical axis, millimetres for the pitch and roll of a car; jitter's noise is rotated with pc0 in theirs, the same
distribution up to the clip box's orientation.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from deflow_pipeline.batches import PairBatch
from deflow_pipeline.settings.training import AugmentConfig


def augment_batch(batch: PairBatch, config: AugmentConfig, seed: int, step: int, micro_batch: int) -> PairBatch:
    """A new batch with each pair augmented as ``config`` says (the input is not changed)."""
    if not config.enabled:
        return batch
    rng = np.random.default_rng(np.random.SeedSequence([seed, step, micro_batch]))
    size = batch.batch_size
    shift_z = np.where(rng.random(size) < config.height_p, rng.uniform(*config.height_range_m, size), 0.0)
    sign = np.ones((size, 3))
    sign[:, 0] = np.where(rng.random(size) < config.flip_p, -1.0, 1.0)
    sign[:, 1] = np.where(rng.random(size) < config.flip_p, -1.0, 1.0)
    offset = np.zeros((size, 3))
    offset[:, 2] = shift_z
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))

    def moved(points: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
        per_point_sign = torch.from_numpy(sign).to(points)[owner]
        out = points * per_point_sign + torch.from_numpy(offset).to(points)[owner]
        if config.jitter_sigma_m > 0:
            noise = (torch.randn(points.shape, generator=generator, dtype=points.dtype) * config.jitter_sigma_m).clamp_(
                -config.jitter_clip_m, config.jitter_clip_m)
            out = out + noise.to(points.device)
        return out

    labels = batch.labels
    if labels is not None:  # a flip flips the flow; a shift or jitter moves both sweeps' points alike
        flipped = labels.flow_residual_m * torch.from_numpy(sign).to(labels.flow_residual_m)[batch.pc0_batch]
        labels = dataclasses.replace(labels, flow_residual_m=flipped)
    history = tuple((moved(points, owner), owner) for points, owner in batch.history)
    return dataclasses.replace(batch, pc0=moved(batch.pc0, batch.pc0_batch), pc1=moved(batch.pc1, batch.pc1_batch), labels=labels,
                               history=history)


__all__ = ["AugmentConfig", "augment_batch"]
