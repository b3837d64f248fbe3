"""Training-time augmentation of frame pairs: random height, random flip, jitter (the authors' three options).

Each is off unless asked (the authors' DeFlow recipe uses none, their DeltaFlow recipes all three). The same change
moves pc0, pc1 and every history frame of a pair, and its flow label where the change is not a translation. Draws
are seeded by (seed, step, micro-batch), so a resumed run augments its steps as an uninterrupted one.

- **random height** (``height_p``): one ``dz ~ U(height_range_m)`` for both clouds; the residual flow is unchanged;
- **random flip** (``flip_p``, x and y independently): the axis mirrored in the clouds and the flow;
- **jitter** (``jitter_sigma_m`` > 0): Gaussian noise on every coordinate, clipped to ±``jitter_clip_m``.

The authors augment before their model warps pc0 into the ego frame of t1; the store's pc0 is warped already.
The flip is the same either way; the height shift differs by (R − I)·dz (millimetres for a car's pitch and roll).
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
