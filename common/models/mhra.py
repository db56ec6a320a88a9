"""Multi-head relational attention (MHRA) over the cubes of a 3D feature map, section 4.2.1."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the torch convention)


class MHRA(nn.Module):
    """H heads of eq 15 over all cubes of a (B, C, Z, X, Y) map, with a shortcut and LayerNorm.

    q, k, v = f_q(e), f_k(e), f_v(e) are 1x1x1 convolutions, each H * g channels wide. A 1x1x1
    convolution is the same linear map applied to every cube, so it is stored as one fused
    ``nn.Linear`` over the channels of each cube (identical maths, several times faster on CPU than
    ``Conv3d``). O_h = softmax(q_h k_h^T / sqrt(g)) v_h over all Z * X * Y cubes, with no mask and no
    positional code: where the features carry no position, permuting cubes permutes the output. The
    heads are concatenated, mapped back to C channels by a fully connected layer, added to e and
    normalised: LayerNorm(e + W [O_1 .. O_H]).
    """

    def __init__(self, channels: int, heads: int, head_dim: int) -> None:
        super().__init__()
        if channels < 1 or heads < 1 or head_dim < 1:
            raise ValueError(f"channels, heads and head_dim must be >= 1, got {channels}, {heads}, "
                             f"{head_dim}")
        self.heads = heads
        self.head_dim = head_dim
        self.qkv = nn.Linear(channels, 3 * heads * head_dim)  # f_q, f_k, f_v: 1x1x1 convolutions
        self.out = nn.Linear(heads * head_dim, channels)
        self.norm = nn.LayerNorm(channels)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, C, Z, X, Y) -> (B, C, Z, X, Y)."""
        B, C = features.shape[:2]
        grid = features.shape[2:]
        tokens = features.flatten(2).transpose(1, 2)  # (B, N, C): one token per cube
        return self.forward_tokens(tokens).transpose(1, 2).reshape(B, C, *grid)

    def forward_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """The same map on the cubes as a set: (B, N, C) -> (B, N, C)."""
        B, N = tokens.shape[:2]
        qkv = self.qkv(tokens).reshape(B, N, 3, self.heads, self.head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, H, N, g)
        mixed = F.scaled_dot_product_attention(q, k, v)  # softmax(q k^T / sqrt(g)) v, eq 15
        mixed = mixed.transpose(1, 2).reshape(B, N, self.heads * self.head_dim)
        return self.norm(tokens + self.out(mixed))
