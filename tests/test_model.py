"""The DeFlow and FastFlow3D networks: sizes, grid checks, per-point output, invariances."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from deflow_pipeline.model.decoders import ConvGRU
from deflow_pipeline.model.deflow import ModelConfig, SceneFlowModel, count_parameters
from deflow_pipeline.model.voxelize import voxelize

SMALL = ModelConfig(voxel_size_m=1.6, point_cloud_range_m=(-25.6, -25.6, -3.0, 25.6, 25.6, 3.0))


def random_pair(generator: torch.Generator, count: int, extent: float = 24.0) -> tuple[torch.Tensor, torch.Tensor]:
    pc0 = (torch.rand(count, 3, generator=generator) * 2 - 1) * torch.tensor([extent, extent, 2.0])
    pc1 = pc0 + torch.randn(count, 3, generator=generator) * 0.2
    return pc0, pc1


def run(model: SceneFlowModel, pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    pc0 = torch.cat([p[0] for p in pairs])
    pc1 = torch.cat([p[1] for p in pairs])
    b0 = torch.cat([torch.full((len(p[0]),), i) for i, p in enumerate(pairs)])
    b1 = torch.cat([torch.full((len(p[1]),), i) for i, p in enumerate(pairs)])
    with torch.no_grad():
        return model(pc0, b0, pc1, b1, len(pairs)).flow_residual_m


@pytest.fixture(scope="module")
def trained_like_model() -> SceneFlowModel:
    """A small model with non-trivial BatchNorm statistics, in eval mode."""
    torch.manual_seed(0)
    model = SceneFlowModel(SMALL)
    generator = torch.Generator().manual_seed(1)
    model.train()
    for _ in range(2):
        run(model, [random_pair(generator, 3000), random_pair(generator, 2000)])
    return model.eval()


def test_parameter_counts_at_the_paper_configuration() -> None:
    assert count_parameters(SceneFlowModel(ModelConfig(decoder="gru"))) == 6_891_939
    assert count_parameters(SceneFlowModel(ModelConfig(decoder="linear"))) == 6_820_131
    assert SceneFlowModel(ModelConfig()).grid.width == 512


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"voxel_size_m": 0.3}, "not a whole number"),
        ({"voxel_size_m": 0.2, "point_cloud_range_m": (-50.0, -50.0, -3.0, 50.0, 50.0, 3.0)}, "500 cells along x; it must be divisible by 8"),
        ({"point_cloud_range_m": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)}, "max > min"),
        ({"decoder": "transformer"}, "decoder"),
    ],
)
def test_invalid_grids_are_refused_clearly(settings: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        ModelConfig(**settings)


def test_points_in_one_pillar_get_different_flows(trained_like_model: SceneFlowModel) -> None:
    generator = torch.Generator().manual_seed(2)
    pc0, pc1 = random_pair(generator, 2000)
    same_pillar = torch.tensor([[0.1, 0.1, -1.0], [1.4, 1.5, 1.0], [0.8, 0.3, 0.0]])
    flow = run(trained_like_model, [(torch.cat([pc0, same_pillar]), pc1)])
    cells = voxelize(same_pillar, torch.zeros(3, dtype=torch.int64), SMALL.grid).pillar_cell
    assert len(cells) == 1  # one pillar
    last = flow[-3:]
    assert torch.cdist(last, last).triu(1).max() > 1e-4


def test_output_does_not_depend_on_point_order(trained_like_model: SceneFlowModel) -> None:
    generator = torch.Generator().manual_seed(3)
    pc0, pc1 = random_pair(generator, 4000)
    flow = run(trained_like_model, [(pc0, pc1)])
    order0, order1 = torch.randperm(len(pc0), generator=generator), torch.randperm(len(pc1), generator=generator)
    flow_shuffled = run(trained_like_model, [(pc0[order0], pc1[order1])])
    torch.testing.assert_close(flow_shuffled, flow[order0], atol=2e-5, rtol=1e-4)


def test_output_does_not_depend_on_batching(trained_like_model: SceneFlowModel) -> None:
    generator = torch.Generator().manual_seed(4)
    pairs = [random_pair(generator, 3000), random_pair(generator, 1200), random_pair(generator, 5000)]
    together = run(trained_like_model, pairs)
    alone = torch.cat([run(trained_like_model, [pair]) for pair in pairs])
    reordered = run(trained_like_model, [pairs[2], pairs[0], pairs[1]])
    torch.testing.assert_close(together, alone, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(reordered, torch.cat([alone[4200:], alone[:4200]]), atol=2e-5, rtol=1e-4)
    assert together.shape == (9200, 3)  # no point lost


def test_points_outside_the_grid_get_zero_residual(trained_like_model: SceneFlowModel) -> None:
    generator = torch.Generator().manual_seed(5)
    pc0, pc1 = random_pair(generator, 1000)
    outside = torch.tensor([[30.0, 0.0, 0.0], [0.0, -26.0, 0.0], [0.0, 0.0, 3.5], [25.6, 0.0, 0.0]])
    with torch.no_grad():
        output = trained_like_model(torch.cat([pc0, outside]), torch.zeros(1004, dtype=torch.int64), pc1,
                                    torch.zeros(1000, dtype=torch.int64), 1)
    assert output.in_range[:1000].all() and not output.in_range[1000:].any()
    assert (output.flow_residual_m[1000:] == 0).all() and (output.flow_residual_m[:1000] != 0).any()


def test_voxel_cells_use_float32_true_division() -> None:
    grid = ModelConfig().grid
    rng = np.random.default_rng(0)
    points16 = (rng.uniform(-51, 51, (200_000, 3)) * [1, 1, 0.05]).astype(np.float16)
    ours = voxelize(torch.from_numpy(points16.astype(np.float32)), torch.zeros(len(points16), dtype=torch.int64), grid)
    low = np.float32(-51.2)
    expected = np.floor((points16[:, 0].astype(np.float32) - low) / np.float32(0.2)).astype(np.int64)
    float64_cells = np.floor((points16[:, 0].astype(np.float64) - -51.2) / 0.2).astype(np.int64)
    assert (expected != float64_cells).sum() > 10  # the convention matters on float16 data
    # one float32 subtraction and division per point, then floor: IEEE correctly-rounded elementwise operations, which
    # every CPU (and SIMD width) rounds alike, so the cells are equal exactly
    np.testing.assert_array_equal((ours.point_cell % grid.width).numpy(), expected.clip(0, grid.width - 1))


def test_fast_gru_iteration_equals_the_cell() -> None:
    torch.manual_seed(0)
    gru = ConvGRU()
    h, x = torch.randn(500, 128), torch.randn(500, 64)
    reference = h
    for _ in range(4):
        reference = gru(reference, x)
    torch.testing.assert_close(gru.iterate(h, x, 4), reference, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(gru.iterate(h, x, 4), reference.detach(), atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu(trained_like_model: SceneFlowModel) -> None:  # pragma: no cover - GPU machines only
    generator = torch.Generator().manual_seed(6)
    pair = random_pair(generator, 3000)
    cpu = run(trained_like_model, [pair])
    gpu_model = trained_like_model.to("cuda")
    gpu = run(gpu_model, [(pair[0].cuda(), pair[1].cuda())]).cpu()
    trained_like_model.to("cpu")
    torch.testing.assert_close(gpu, cpu, atol=1e-3, rtol=1e-3)
