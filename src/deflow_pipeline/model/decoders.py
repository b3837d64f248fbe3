"""Point decoders: recover a flow per pc0 point from the features gathered at its pillar.

Both take ``gathered`` (M, 128): [pc0 pseudo-image, pc1 pseudo-image, backbone output] at the point's
pillar, and ``offset`` (M, 3): the point minus its pillar centre. Both return the residual flow (M, 3).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class ConvGRU(nn.Module):
    """A GRU cell whose gates are pointwise (1 × 1) convolutions, as linear layers over points:
    ``h ← (1 − z)·h + z·q``, ``z = σ(W_z[h, x])``, ``r = σ(W_r[h, x])``, ``q = tanh(W_q[r·h, x])`` (the authors' update
    convention, the reverse of the paper's equation 3, which their weights assume)."""

    def __init__(self, hidden_channels: int = 128, input_channels: int = 64) -> None:
        super().__init__()
        width = hidden_channels + input_channels
        self.update = nn.Linear(width, hidden_channels)
        self.reset = nn.Linear(width, hidden_channels)
        self.candidate = nn.Linear(width, hidden_channels)

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.update(hx))
        r = torch.sigmoid(self.reset(hx))
        q = torch.tanh(self.candidate(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q

    def iterate(self, h: Tensor, x: Tensor, iterations: int) -> Tensor:
        """``iterations`` steps with the same input ``x``: the same maths as calling :meth:`forward`
        repeatedly, with the x-halves of the gates computed once and the z and r gates in one product."""
        hidden = h.shape[1]
        weight_zr = torch.cat([self.update.weight, self.reset.weight], dim=0)  # (2H, H + X)
        x_zr = torch.addmm(torch.cat([self.update.bias, self.reset.bias]), x, weight_zr[:, hidden:].t())
        x_q = torch.addmm(self.candidate.bias, x, self.candidate.weight[:, hidden:].t())
        h_zr_weight = weight_zr[:, :hidden].t()
        h_q_weight = self.candidate.weight[:, :hidden].t()
        if torch.is_grad_enabled():
            for _ in range(iterations):
                z, r = torch.sigmoid(torch.addmm(x_zr, h, h_zr_weight)).split(hidden, dim=1)
                q = torch.tanh(torch.addmm(x_q, r * h, h_q_weight))
                h = torch.lerp(h, q, z)  # (1 - z)·h + z·q
            return h
        for _ in range(iterations):  # inference: the same steps in place, about 40 % faster on CPU
            zr = torch.addmm(x_zr, h, h_zr_weight).sigmoid_()
            z, r = zr[:, :hidden], zr[:, hidden:]
            q = torch.addmm(x_q, r.mul_(h), h_q_weight).tanh_()
            h = q.sub_(h).mul_(z).add_(h)
        return h


def flow_mlp(in_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_channels, 32), nn.GELU(), nn.Linear(32, 3))


class GRUDecoder(nn.Module):
    """DeFlow's decoder: h0 = gathered features, x = encoded offset, ``iterations`` GRU steps, MLP on [h, x]."""

    def __init__(self, feature_channels: int = 128, offset_channels: int = 64, iterations: int = 4) -> None:
        super().__init__()
        self.iterations = iterations
        self.offset_encoder = nn.Linear(3, offset_channels)
        self.gru = ConvGRU(feature_channels, offset_channels)
        self.mlp = flow_mlp(feature_channels + offset_channels)

    def forward(self, gathered: Tensor, offset: Tensor) -> Tensor:
        x = self.offset_encoder(offset)
        h = self.gru.iterate(gathered, x, self.iterations)
        return self.mlp(torch.cat([h, x], dim=1))


class LinearDecoder(nn.Module):
    """FastFlow3D's decoder: MLP on [gathered features, encoded offset]."""

    def __init__(self, feature_channels: int = 128, offset_channels: int = 128) -> None:
        super().__init__()
        self.offset_encoder = nn.Linear(3, offset_channels)
        self.mlp = flow_mlp(feature_channels + offset_channels)

    def forward(self, gathered: Tensor, offset: Tensor) -> Tensor:
        return self.mlp(torch.cat([gathered, self.offset_encoder(offset)], dim=1))
