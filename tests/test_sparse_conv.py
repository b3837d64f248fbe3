"""The plain-PyTorch sparse convolutions equal dense ``torch.nn.functional`` convolutions read at the active
voxels, forward and backward, at 1 and 2 threads (a submanifold convolution is a dense one read at the active
sites, with inactive voxels zero)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from deflow_pipeline.model.sparse import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseVoxels,
    SubMConv3d,
    strided_shape,
)

SHAPE = (7, 6, 5)  # odd sizes: the strided grid drops the last row of voxels along each axis


def random_voxels(seed: int, channels: int, count: int = 60, batch_size: int = 2) -> SparseVoxels:
    generator = torch.Generator().manual_seed(seed)
    cells = torch.randperm(batch_size * SHAPE[0] * SHAPE[1] * SHAPE[2], generator=generator)[:count]
    x, y, z = SHAPE
    coords = torch.stack([cells // (x * y * z), cells // (y * z) % x, cells // z % y, cells % z], dim=1)
    features = torch.randn(count, channels, generator=generator, dtype=torch.float64)
    return SparseVoxels(features.requires_grad_(), coords, SHAPE, batch_size)


def dense(voxels: SparseVoxels, features: torch.Tensor | None = None) -> torch.Tensor:
    """(B, C, X, Y, Z), zero at inactive voxels."""
    values = voxels.features if features is None else features
    return _scatter(values.new_zeros((voxels.batch_size, values.shape[1], *voxels.shape)), voxels.coords, values)


def _scatter(grid: torch.Tensor, coords: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    b, x, y, z = coords.unbind(1)
    grid = grid.permute(0, 2, 3, 4, 1).clone()
    grid[b, x, y, z] = values
    return grid.permute(0, 4, 1, 2, 3)


def read(grid: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    b, x, y, z = coords.unbind(1)
    return grid.permute(0, 2, 3, 4, 1)[b, x, y, z]


@pytest.fixture(params=[1, 2], ids=lambda n: f"{n}-threads")
def threads(request: pytest.FixtureRequest):  # type: ignore[no-untyped-def]
    before = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(before)


def _check_gradients(ours: torch.Tensor, theirs: torch.Tensor, inputs: list[torch.Tensor]) -> None:
    weights = torch.randn_like(ours, dtype=torch.float64)
    grads_ours = torch.autograd.grad((ours * weights).sum(), inputs, retain_graph=True)
    grads_theirs = torch.autograd.grad((theirs * weights).sum(), inputs, retain_graph=True)
    for a, b in zip(grads_ours, grads_theirs):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def test_a_submanifold_convolution_is_a_dense_one_read_at_the_active_voxels(threads: int) -> None:
    voxels = random_voxels(0, 4)
    conv = SubMConv3d(4, 5).double()
    out = conv(voxels)
    assert torch.equal(out.coords, voxels.coords)  # submanifold: the input's rows, in the input's order
    reference = read(F.conv3d(dense(voxels), conv.weight.permute(0, 4, 1, 2, 3), padding=1), voxels.coords)
    torch.testing.assert_close(out.features, reference, rtol=0, atol=1e-12)
    _check_gradients(out.features, reference, [voxels.features, conv.weight])


def test_a_one_by_one_shortcut_reads_the_weight_as_spconv_does() -> None:
    voxels = random_voxels(1, 6)
    conv = SubMConv3d(6, 4, kernel_size=1, bias=True).double()
    out = conv(voxels).features
    # spconv's buffer (out, 1, 1, 1, in) re-read as (in, out): a Linear whose weight is that matrix transposed.
    linear = torch.nn.Linear(6, 4).double()
    with torch.no_grad():
        linear.weight.copy_(conv.weight.reshape(6, 4).T)
        linear.bias.copy_(conv.bias)
    torch.testing.assert_close(out, linear(voxels.features), rtol=0, atol=1e-12)
    natural = voxels.features @ conv.weight[:, 0, 0, 0, :].T + conv.bias  # what a reader of the layout might expect
    assert (out - natural).abs().max() > 0.1


def test_a_strided_convolution_is_a_dense_one_on_spconvs_output_grid(threads: int) -> None:
    voxels = random_voxels(2, 3, count=120)
    conv = SparseConv3d(3, 4, "level").double()
    out = conv(voxels)
    assert out.shape == strided_shape(SHAPE) == (3, 3, 2)  # floor((n − 2) / 2) + 1: 7 → 3, 6 → 3, 5 → 2
    full = F.conv3d(dense(voxels), conv.weight.permute(0, 4, 1, 2, 3), stride=2)
    assert tuple(full.shape[2:]) == out.shape
    torch.testing.assert_close(out.features, read(full, out.coords), rtol=0, atol=1e-12)
    # The output voxels are exactly the parents of active voxels on that grid: everywhere else the dense one is 0.
    parents = {tuple(c) for c in torch.cat([voxels.coords[:, :1], voxels.coords[:, 1:] // 2], 1).tolist()
               if all(v < n for v, n in zip(c[1:], out.shape))}
    assert {tuple(c) for c in out.coords.tolist()} == parents
    assert float(_scatter(full.detach().clone(), out.coords, torch.zeros_like(out.features)).abs().max()) == 0.0
    _check_gradients(out.features, read(full, out.coords), [voxels.features, conv.weight])


def test_an_inverse_convolution_is_a_transposed_one_read_at_the_fine_voxels(threads: int) -> None:
    fine = random_voxels(3, 3, count=120)
    coarse = SparseConv3d(3, 5, "level").double()(fine)
    inverse = SparseInverseConv3d(5, 2, "level").double()
    out = inverse(coarse, fine)
    assert torch.equal(out.coords, fine.coords)  # back onto the fine rows, in their order
    up = F.conv_transpose3d(dense(coarse), inverse.weight.permute(4, 0, 1, 2, 3), stride=2)  # (B, 2, 6, 6, 4)
    up = F.pad(up, (0, SHAPE[2] - up.shape[4], 0, SHAPE[1] - up.shape[3], 0, SHAPE[0] - up.shape[2]))  # the dropped edge: 0
    reference = read(up, fine.coords)
    torch.testing.assert_close(out.features, reference, rtol=0, atol=1e-12)
    beyond = (fine.coords[:, 1:] >= 2 * torch.tensor(coarse.shape)).any(dim=1)
    assert beyond.any() and float(out.features[beyond].detach().abs().max()) == 0.0  # parent dropped: exactly 0
    _check_gradients(out.features, reference, [coarse.features, inverse.weight])


def test_an_empty_batch_and_a_missing_rulebook_are_handled() -> None:
    empty = SparseVoxels(torch.zeros((0, 4), dtype=torch.float64), torch.zeros((0, 4), dtype=torch.int64), SHAPE, 1)
    assert SubMConv3d(4, 2).double()(empty).features.shape == (0, 2)
    assert SparseConv3d(4, 2, "a").double()(empty).features.shape == (0, 2)
    with pytest.raises(ValueError, match="no strided convolution of that name"):
        SparseInverseConv3d(4, 2, "b").double()(random_voxels(4, 4), random_voxels(4, 4))


def test_where_spconv_is_installed_it_gives_the_same_outputs() -> None:
    """spconv (``pip install spconv``) is no dependency: where present, its layers with our weights give our outputs
    (at one thread: its CPU scatter races at more)."""
    spconv = pytest.importorskip("spconv.pytorch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        voxels = random_voxels(5, 4, count=150)
        ours = [SubMConv3d(4, 6).double(), SparseConv3d(6, 3, "a").double(), SparseInverseConv3d(3, 2, "a").double()]
        theirs = [spconv.SubMConv3d(4, 6, 3, bias=False, indice_key="s", algo=spconv.ConvAlgo.Native),
                  spconv.SparseConv3d(6, 3, 2, 2, bias=False, indice_key="a", algo=spconv.ConvAlgo.Native),
                  spconv.SparseInverseConv3d(3, 2, 2, bias=False, indice_key="a", algo=spconv.ConvAlgo.Native)]
        for mine, other in zip(ours, theirs):
            other.double()
            with torch.no_grad():
                other.weight.copy_(mine.weight)
        a = ours[0](voxels)
        out = ours[2](ours[1](a), a)
        x = spconv.SparseConvTensor(voxels.features.detach(), voxels.coords.int(), list(SHAPE), voxels.batch_size)
        for layer in theirs:
            x = layer(x)
        reference = dict(zip(map(tuple, x.indices.tolist()), x.features.detach()))
        expected = torch.stack([reference[tuple(c)] for c in voxels.coords.int().tolist()])
        torch.testing.assert_close(out.features.detach(), expected, rtol=0, atol=1e-12)
    finally:
        torch.set_num_threads(before)
