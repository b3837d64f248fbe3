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


def test_deltaflow_loss_adds_the_category_and_instance_terms_as_the_authors_write_them() -> None:
    from av2.evaluation.scene_flow.constants import CATEGORY_TO_INDEX

    from deflow_pipeline.model.losses import deltaflow_loss
    from deflow_pipeline.settings.metric_names import CATEGORY_INDEX

    assert CATEGORY_INDEX == CATEGORY_TO_INDEX  # the torch-free copy of av2's numbering
    car, pedestrian, sign = CATEGORY_TO_INDEX["REGULAR_VEHICLE"], CATEGORY_TO_INDEX["PEDESTRIAN"], CATEGORY_TO_INDEX["SIGN"]
    epe = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7], dtype=torch.float64)
    speed = torch.tensor([0.0, 0.2, 3.0, 5.0, 0.7, 2.0, 0.1], dtype=torch.float64)  # m/s
    category = torch.tensor([0, sign, car, car, pedestrian, pedestrian, 0])
    instance = torch.tensor([0, 0, 1, 1, 2, 2, 0], dtype=torch.int16)
    # By hand: a sign is BACKGROUND (weight 0.1); groups <0.4, 0.4-1.0, >1.0 m/s weigh 0.1, 0.4, 0.5.
    deflow = (0.1 + 0.2 + 0.7) / 3 + 0.5 + (0.3 + 0.4 + 0.6) / 3
    category_term = 0.1 * (0.1 * (0.1 + 0.2 + 0.7) / 3) + 1.0 * (0.5 * (0.3 + 0.4) / 2) + 2.0 * (0.4 * 0.5 + 0.5 * 0.6)
    # Instances: 0 (no object, counted as theirs is) has mean speed 0.1 m/s: skipped; 1 (car) and 2 (pedestrian) count.
    e1, e2 = (0.3 + 0.4) / 2, (0.5 + 0.6) / 2
    instance_term = (1.0 * e1 * torch.exp(torch.tensor(e1)) + 2.0 * e2 * torch.exp(torch.tensor(e2))) / 2
    expected = deflow + category_term + instance_term.double()
    torch.testing.assert_close(deltaflow_loss(epe, speed, category, instance), expected)
    # Id 0 is an instance too: fast background points (mean speed above 0.4 m/s) add their own term.
    fast = torch.tensor([3.0, 3.0, 3.0, 5.0, 0.7, 2.0, 3.0], dtype=torch.float64)
    deflow = 0.5 + (0.1 + 0.2 + 0.3 + 0.4 + 0.6 + 0.7) / 6
    category_term = 0.1 * (0.5 * (0.1 + 0.2 + 0.7) / 3) + 1.0 * (0.5 * (0.3 + 0.4) / 2) + 2.0 * (0.4 * 0.5 + 0.5 * 0.6)
    e0 = (0.1 + 0.2 + 0.7) / 3
    instance_term = sum(w * e * torch.exp(torch.tensor(e, dtype=torch.float64)) for w, e in ((0.1, e0), (1.0, e1), (2.0, e2))) / 3
    torch.testing.assert_close(deltaflow_loss(epe, fast, category, instance), deflow + category_term + instance_term)
