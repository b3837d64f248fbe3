"""The plain-PyTorch sparse convolutions against spconv's CPU build on the same voxels; prints one JSON object.

A lidar-like 2.5D surface on the leaderboard grid (512 × 512 × 40, about 57k active voxels), as the reference
timed spconv: a submanifold 16 → 32 convolution (its rulebook built), a second one 32 → 32 (rulebook reused), a
strided one 32 → 64, the inverse back, and forward + backward of that chain; at one thread (spconv's CPU scatter
races at more). Where spconv is installed (``pip install spconv``; its CPU backward needs
``spconv.pytorch.ops.get_current_stream`` to return 0, done here), the same layers with the same weights are
run in it and their outputs compared; otherwise only ours are timed. Last, where building the rulebook (a
level's neighbour table, built once and reused by its convolutions) would dominate: its time against one
submanifold convolution's products on the same voxels, C → C channels for C from 4 to 128.

    python bench/sparse_conv.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import torch

from deflow_pipeline.model.sparse import SparseConv3d, SparseInverseConv3d, SparseVoxels, SubMConv3d, submanifold_rulebook

SHAPE = (512, 512, 40)


def surface(seed: int = 0) -> torch.Tensor:
    """(M, 4) coords of a rolling ground surface with a few walls: about 4–5 active neighbours per voxel."""
    generator = torch.Generator().manual_seed(seed)
    x, y = torch.meshgrid(torch.arange(0, 512, 2), torch.arange(0, 512), indexing="ij")
    z = (20 + 6 * torch.sin(x / 40.0) * torch.cos(y / 55.0)).round().long()
    keep = torch.rand(x.shape, generator=generator) < 0.45
    coords = torch.stack([torch.zeros_like(x[keep]), x[keep], y[keep], z[keep]], dim=1)
    return torch.unique(coords, dim=0)


def best_of(repeats: int, function: Callable[[], object]) -> float:
    times = []
    for _ in range(repeats + 1):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return min(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    coords = surface()
    features = torch.randn(len(coords), 16)
    subm1, subm2 = SubMConv3d(16, 32, rulebook="0"), SubMConv3d(32, 32, rulebook="0")
    down, up = SparseConv3d(32, 64, "1"), SparseInverseConv3d(64, 32, "1")

    def ours(grad: bool = False) -> torch.Tensor:
        voxels = SparseVoxels(features.clone().requires_grad_(grad), coords, SHAPE, 1)
        a = subm1(voxels)
        b = subm2(a)
        c = down(b)
        d = up(c, b)
        if grad:
            d.features.sum().backward()
        return d.features

    timings = {"ours": {
        "subm_16_32_s": best_of(args.repeats, lambda: subm1(SparseVoxels(features, coords, SHAPE, 1))),
        "chain_forward_s": best_of(args.repeats, ours),
        "chain_forward_backward_s": best_of(args.repeats, lambda: ours(True)),
    }}
    result: dict[str, object] = {"benchmark": "sparse_conv", "active_voxels": len(coords), "threads": 1}
    try:
        import spconv.pytorch as spconv
        from spconv.pytorch import ops
    except ImportError:
        result["spconv"] = "not installed"
    else:
        ops.get_current_stream = lambda: 0  # its CPU backward asks torch.cuda first (the reference's workaround)
        theirs_layers = [spconv.SubMConv3d(16, 32, 3, bias=False, indice_key="s0", algo=spconv.ConvAlgo.Native),
                         spconv.SubMConv3d(32, 32, 3, bias=False, indice_key="s0", algo=spconv.ConvAlgo.Native),
                         spconv.SparseConv3d(32, 64, 2, 2, bias=False, indice_key="d1", algo=spconv.ConvAlgo.Native),
                         spconv.SparseInverseConv3d(64, 32, 2, bias=False, indice_key="d1", algo=spconv.ConvAlgo.Native)]
        with torch.no_grad():
            for mine, theirs in zip((subm1, subm2, down, up), theirs_layers):
                theirs.weight.copy_(mine.weight)  # the same layout: (out, kx, ky, kz, in)

        def spconv_chain(grad: bool = False) -> torch.Tensor:
            values = features.clone().requires_grad_(grad)
            x = spconv.SparseConvTensor(values, coords.int(), list(SHAPE), 1)
            for layer in theirs_layers:
                x = layer(x)
            if grad:
                x.features.sum().backward()
            return x.features, x.indices

        out, indices = spconv_chain()
        # spconv's inverse output rows are the fine input's rows, in their order: compare by voxel.
        reference = dict(zip(map(tuple, indices.tolist()), out.detach()))
        mine = ours().detach()
        difference = max(float((mine[k] - reference[tuple(c)]).abs().max()) for k, c in enumerate(coords.int().tolist()))
        result["max_abs_difference_vs_spconv"] = difference
        timings["spconv"] = {
            "subm_16_32_s": best_of(args.repeats, lambda: theirs_layers[0](spconv.SparseConvTensor(features, coords.int(), list(SHAPE), 1))),
            "chain_forward_s": best_of(args.repeats, spconv_chain),
            "chain_forward_backward_s": best_of(args.repeats, lambda: spconv_chain(True)),
        }
        result["ours_over_spconv"] = {key: round(timings["ours"][key] / value, 2) for key, value in timings["spconv"].items()}
    result["timings"] = {who: {k: round(v, 4) for k, v in values.items()} for who, values in timings.items()}
    voxels = SparseVoxels(features, coords, SHAPE, 1)
    rulebook_s = best_of(args.repeats, lambda: submanifold_rulebook(voxels))
    products = {}
    for channels in (4, 8, 16, 32, 64, 128):
        layer = SubMConv3d(channels, channels, rulebook="built")  # reads the rulebook kept on its input: products only
        given = SparseVoxels(torch.randn(len(coords), channels), coords, SHAPE, 1, {"subm:built": submanifold_rulebook(voxels)})
        with torch.no_grad():
            products[channels] = best_of(args.repeats, lambda layer=layer, given=given: layer(given))
    result["rulebook_against_products"] = {
        "rulebook_s": round(rulebook_s, 4),
        "products_s_by_channels": {c: round(t, 4) for c, t in products.items()},
        "rulebook_over_products": {c: round(rulebook_s / t, 2) for c, t in products.items()},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
