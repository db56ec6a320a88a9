"""Multi-head relational attention (MHRA) over the cubes of a 3D feature map, section 4.2.1."""

from __future__ import annotations

import functools

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the torch convention)

COORDINATES = 3
"""Each cube's (z, x, y) position, in [-1, 1] per axis, appended to its features before f_q, f_k, f_v."""


@functools.lru_cache(maxsize=32)
def cube_coordinates(grid: tuple[int, ...], device: torch.device | None = None) -> torch.Tensor:
    """(Z * X * Y, 3): the centre of every cube of ``grid``, each axis spanning [-1, 1] (0 on a
    one-cube axis), in the order of ``features.flatten(2)``. Cached per grid and device (every forward
    pass asks); the tensor is shared, so callers must not write into it."""
    axes = [torch.linspace(-1.0, 1.0, n, device=device) if n > 1 else torch.zeros(1, device=device)
            for n in grid]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(grid))


class MHRA(nn.Module):
    """H heads of eq 15 over all cubes of a (B, C, Z, X, Y) map, with LayerNorm and a shortcut.

    Each cube e_i is layer-normalised and given its (z, x, y) coordinates, as relational RL does
    (Zambaldi et al. 2019, whose module section 4.2.1 follows): attention over a set of cubes knows
    nothing of where they are unless told, and the flatten-then-FC path it feeds does. q, k, v =
    f_q, f_k, f_v of [LN(e_i), pos_i] are 1x1x1 convolutions, each H * g channels wide, stored as one
    fused ``nn.Linear`` per cube (identical maths, several times faster on CPU than ``Conv3d``).
    O_h = softmax(q_h k_h^T / sqrt(g)) v_h over all Z * X * Y cubes, with no mask. The heads are
    concatenated and mapped back to C channels by a fully connected layer W, and the shortcut adds
    them to the input: e + W [O_1 .. O_H].

    The norm sits on the branch, not on the sum (pre-LN), so the module leaves the scale of the
    ReLU features that the next layer reads untouched; W starts at zero, so an untrained MHRA is the
    identity and the network starts as the plain 3D CNN. On the tiny scene (tests/test_learning.py's
    settings, 120k steps) the earlier LayerNorm(e + W [O]) without coordinates started the policy at a
    lower entropy and reached zeta 0.57 where the plain CNN reached 0.67-0.78; coordinates alone gave
    0.53-0.68 over three seeds.

    Permuting the cubes together with their coordinates (:meth:`forward_tokens`) permutes the output.
    """

    def __init__(self, channels: int, heads: int, head_dim: int) -> None:
        super().__init__()
        if channels < 1 or heads < 1 or head_dim < 1:
            raise ValueError(f"channels, heads and head_dim must be >= 1, got {channels}, {heads}, "
                             f"{head_dim}")
        self.heads = heads
        self.head_dim = head_dim
        self.norm = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels + COORDINATES, 3 * heads * head_dim)  # f_q, f_k, f_v: 1x1x1 convolutions
        self.out = nn.Linear(heads * head_dim, channels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, C, Z, X, Y) -> (B, C, Z, X, Y)."""
        B, C = features.shape[:2]
        grid = tuple(features.shape[2:])
        tokens = features.flatten(2).transpose(1, 2)  # (B, N, C): one token per cube
        positions = cube_coordinates(grid, features.device).to(features.dtype)
        return self.forward_tokens(tokens, positions).transpose(1, 2).reshape(B, C, *grid)

    def forward_tokens(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """The same map on the cubes as a set: tokens (B, N, C) at ``positions`` (N, 3) -> (B, N, C)."""
        B, N = tokens.shape[:2]
        if positions.shape != (N, COORDINATES):
            raise ValueError(f"positions must be ({N}, {COORDINATES}), got {tuple(positions.shape)}")
        branch = torch.cat([self.norm(tokens), positions.expand(B, N, COORDINATES)], dim=-1)
        qkv = self.qkv(branch).reshape(B, N, 3, self.heads, self.head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, H, N, g)
        mixed = F.scaled_dot_product_attention(q, k, v)  # softmax(q k^T / sqrt(g)) v, eq 15
        mixed = mixed.transpose(1, 2).reshape(B, N, self.heads * self.head_dim)
        return tokens + self.out(mixed)
