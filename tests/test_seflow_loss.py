"""SeFlow's loss terms on hand-made point sets whose answer is known."""

from __future__ import annotations

import numpy as np
import torch

from deflow_pipeline.model.seflow_loss import (
    SeFlowWeights,
    cluster_loss,
    seflow_batch_loss,
    seflow_terms,
    truncated_chamfer,
)

SHIFT = torch.tensor([0.8, -0.3, 0.05], dtype=torch.float64)


def _scene(seed: int = 0, cluster_points: int = 300, static_points: int = 400) -> dict[str, torch.Tensor]:
    """A static wall and a rigid box-shaped cluster moved by SHIFT from pc0 to pc1 (the same points, moved)."""
    rng = np.random.default_rng(seed)
    wall = np.stack([rng.uniform(-20, 20, static_points), np.full(static_points, 15.0), rng.uniform(0, 3, static_points)], axis=1)
    box = rng.uniform([-2, -1, 0], [2, 1, 1.5], (cluster_points, 3)) + np.array([5.0, 0.0, 0.0])
    pc0 = torch.from_numpy(np.concatenate([wall, box]))
    pc1 = torch.cat([pc0[:static_points], pc0[static_points:] + SHIFT])
    cluster = torch.cat([torch.zeros(static_points, dtype=torch.int64), torch.ones(cluster_points, dtype=torch.int64)])
    true_flow = torch.cat([torch.zeros(static_points, 3, dtype=torch.float64), SHIFT.expand(cluster_points, 3)])
    return {"pc0": pc0, "pc1": pc1, "cluster0": cluster, "cluster1": cluster.clone(), "flow": true_flow}


def test_a_rigid_cluster_moved_by_a_known_vector_gives_zero_loss_at_the_true_flow_and_more_elsewhere() -> None:
    scene = _scene()
    at_truth = seflow_terms(scene["pc0"], scene["flow"], scene["pc1"], scene["cluster0"], scene["cluster1"])
    for name in ("chamfer", "dynamic_chamfer", "static", "cluster"):
        assert float(getattr(at_truth, name)) < 1e-12, name
    wrong = scene["flow"].clone()
    wrong[400:] += torch.tensor([0.3, 0.2, 0.0], dtype=torch.float64)  # the cluster moved too far
    off = seflow_terms(scene["pc0"], wrong, scene["pc1"], scene["cluster0"], scene["cluster1"])
    assert float(off.cluster) > 0.3 and float(off.chamfer) > 0 and float(off.dynamic_chamfer) > 0
    assert float(off.static) == 0  # the static points still predict zero
    still = seflow_terms(scene["pc0"], torch.zeros_like(scene["flow"]), scene["pc1"], scene["cluster0"], scene["cluster1"])
    # Predicting no motion: the cluster term asks for the largest displacement, about the true shift.
    assert abs(float(still.cluster) - float(torch.linalg.vector_norm(SHIFT))) < 0.3


def test_the_cluster_target_is_the_largest_displacement_to_a_dynamic_pc1_point() -> None:
    pc0 = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]], dtype=torch.float64)
    pc1 = torch.tensor([[0.1, 0, 0], [1.2, 0, 0], [2.5, 0, 0], [2.1, 0.1, 0]], dtype=torch.float64)
    dynamic1 = torch.tensor([True, False, False, True])
    flow = torch.zeros(3, 3, dtype=torch.float64, requires_grad=True)
    loss = cluster_loss(pc0, flow, pc1, torch.tensor([1, 1, 1]), dynamic1)
    # Point 1 is the farthest from its neighbour (0.2 m), but that neighbour is static; point 2's (2.1, 0.1) is
    # dynamic and 0.141 m away: target (0.1, 0.1, 0) for all three members.
    assert abs(float(loss.detach()) - np.hypot(0.1, 0.1)) < 1e-12
    loss.backward()
    assert torch.isfinite(flow.grad).all() and float(flow.grad.abs().sum()) > 0
    none_dynamic = cluster_loss(pc0, flow, pc1, torch.tensor([1, 1, 1]), torch.zeros(4, dtype=torch.bool))
    assert float(none_dynamic.detach()) == 0  # no member's neighbour is dynamic: the cluster is skipped


def test_empty_dynamic_sets_add_nothing_and_gradients_stay_finite() -> None:
    scene = _scene(cluster_points=100)  # 100 dynamic points: under the 256/256 gate
    flow = torch.zeros_like(scene["flow"], requires_grad=True)
    terms = seflow_terms(scene["pc0"], flow, scene["pc1"], scene["cluster0"], scene["cluster1"])
    assert float(terms.dynamic_chamfer.detach()) == 0 and float(terms.cluster.detach()) == 0
    no_dynamic = torch.zeros_like(scene["cluster0"])
    plain = seflow_terms(scene["pc0"], flow, scene["pc1"], no_dynamic, no_dynamic)
    assert float(plain.dynamic_chamfer.detach()) == 0 and float(plain.cluster.detach()) == 0 and float(plain.static.detach()) == 0
    all_dynamic = torch.ones_like(scene["cluster0"])
    moving = seflow_terms(scene["pc0"], flow, scene["pc1"], all_dynamic, all_dynamic)
    assert float(moving.static.detach()) == 0  # no static point: the static term is 0, not NaN
    total = plain.total(SeFlowWeights()) + moving.total(SeFlowWeights()) + terms.total(SeFlowWeights())
    total.backward()
    assert flow.grad is not None and torch.isfinite(flow.grad).all()
    # Every distance beyond the 2 m truncation: both means are empty, the chamfer is 0, not NaN.
    far = truncated_chamfer(scene["pc0"][:10] + 100.0, scene["pc1"][:10])
    assert float(far) == 0


def test_a_single_point_cluster_and_the_batch_mean() -> None:
    scene = _scene(cluster_points=300)
    cluster0 = scene["cluster0"].clone()
    cluster0[400] = 2  # one point alone in its cluster
    flow = scene["flow"].clone().requires_grad_(True)
    terms = seflow_terms(scene["pc0"], flow, scene["pc1"], cluster0, scene["cluster1"])
    assert torch.isfinite(terms.cluster) and float(terms.cluster.detach()) < 0.05
    terms.total(SeFlowWeights()).backward()
    assert torch.isfinite(flow.grad).all()
    # Two pairs in a batch: the mean of their losses; the weights scale each term.
    one = seflow_terms(scene["pc0"], torch.zeros_like(flow), scene["pc1"], scene["cluster0"], scene["cluster1"])
    n0, n1 = len(scene["pc0"]), len(scene["pc1"])
    batch = seflow_batch_loss(torch.cat([scene["pc0"], scene["pc0"]]), torch.zeros(2 * n0, 3, dtype=torch.float64),
                              torch.ones(2 * n0, dtype=torch.bool), torch.repeat_interleave(torch.arange(2), n0),
                              torch.cat([scene["cluster0"], scene["cluster0"]]), torch.cat([scene["pc1"], scene["pc1"]]),
                              torch.ones(2 * n1, dtype=torch.bool), torch.repeat_interleave(torch.arange(2), n1),
                              torch.cat([scene["cluster1"], scene["cluster1"]]), 2, SeFlowWeights(cluster=2.0))
    expected = float(one.chamfer + one.dynamic_chamfer + one.static + 2.0 * one.cluster)
    assert abs(float(batch.detach()) - expected) < 1e-9
