"""The three training losses and how a batch is reduced."""

from __future__ import annotations

import torch

from deflow_pipeline.model.losses import batch_loss, deflow_loss, fastflow3d_loss, zeroflow_loss


def test_deflow_loss_sums_the_mean_epe_of_three_speed_groups() -> None:
    epe = torch.tensor([0.1, 0.3, 0.5, 0.7, 0.9, 1.1])
    speed = torch.tensor([0.0, 0.39, 0.4, 1.0, 1.01, 5.0])  # m/s
    category = torch.zeros(6, dtype=torch.int64)
    expected = epe[:2].mean() + epe[2:4].mean() + epe[4:].mean()
    torch.testing.assert_close(deflow_loss(epe, speed, category), expected)
    # An empty group adds nothing (it is not a mean of zero points).
    torch.testing.assert_close(deflow_loss(epe[:2], speed[:2], category[:2]), epe[:2].mean())


def test_fastflow3d_and_zeroflow_weights() -> None:
    epe = torch.tensor([1.0, 2.0, 3.0])
    speed = torch.tensor([0.0, 0.5, 2.0])
    category = torch.tensor([0, 5, 0])
    torch.testing.assert_close(fastflow3d_loss(epe, speed, category), (0.1 * 1 + 1.0 * 2 + 0.1 * 3) / 3 * torch.ones(()))
    weights = torch.clamp(1.8 * speed - 0.8, 0.1, 1.0)
    torch.testing.assert_close(zeroflow_loss(epe, speed, category), (weights * epe).mean())
    torch.testing.assert_close(weights, torch.tensor([0.1, 0.1, 1.0]))


def test_batch_loss_is_the_mean_over_pairs() -> None:
    predicted = torch.zeros(5, 3, requires_grad=True)
    target = torch.tensor([[0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0], [0.0, 0.4, 0], [9.0, 0, 0]])
    use = torch.tensor([True, True, True, True, False])  # the last point is not used
    batch = torch.tensor([0, 0, 0, 1, 1])
    category = torch.zeros(5, dtype=torch.int64)
    loss = batch_loss("deflow", predicted, target, use, category, batch, batch_size=2)
    pair0 = deflow_loss(torch.tensor([0.1, 0.2, 0.3]), torch.tensor([1.0, 2.0, 3.0]), category[:3])
    pair1 = deflow_loss(torch.tensor([0.4]), torch.tensor([4.0]), category[:1])
    torch.testing.assert_close(loss, (pair0 + pair1) / 2)
    loss.backward()
    assert predicted.grad is not None and predicted.grad[4].abs().sum() == 0
    empty = batch_loss("zeroflow", predicted, target, torch.zeros(5, dtype=torch.bool), category, batch, 2)
    assert empty.item() == 0.0 and empty.requires_grad
