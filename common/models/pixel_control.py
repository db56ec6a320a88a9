"""The deconvolutional dueling pixel-control head of section 4.2.2 (eq 16).

Action factorisation: the joint move of U UVs has (n_polar * n_azimuth * n_distance)^U values,
200^2 = 40,000 for the default scene, far too many Q channels per cell. The head instead gives
each UV its own Q over its own flattened move index a_u (the env's move-table row, 200 values):
Q_u(s, cell, a_u). Each UV's Q is trained on the shared intrinsic reward with the other UVs'
moves as part of the environment (independent Q-learners), and the loss is summed over UVs. This
keeps every Q an honest n-step Q of a move a UV actually makes, which the distance component alone
(hover or fly) or a per-component split (which could not score a direction) would not.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


class PixelControlHead(nn.Module):
    """FC features (B, F) -> Q_aux (B, U, A, z, x, y) with Q_u = V_u + A_u - mean_a A_u per cell.

    A linear layer lays the features out on the coarse grid of the second convolution, a 3D
    transposed convolution (kernel 3, stride 2) brings them to the pixel-control grid (that of the
    first convolution), and 1x1x1 value and advantage streams finish the dueling structure. A 1x1x1
    convolution is one linear map per cell, so the streams are stored as ``nn.Linear`` over the
    channels (the same maths, faster on CPU).
    """

    def __init__(self, in_features: int, channels: int, coarse_grid: Sequence[int], out_grid: Sequence[int],
                 n_uvs: int, n_actions: int) -> None:
        super().__init__()
        self.coarse_grid = tuple(coarse_grid)
        self.out_grid = tuple(out_grid)
        self.n_uvs = n_uvs
        self.n_actions = n_actions
        self.channels = channels
        # a stride-2 transposed conv maps g to 2 g - 1 (+ output_padding): pick the one landing on out_grid
        pz, px, py = (o - (2 * c - 1) for c, o in zip(self.coarse_grid, self.out_grid, strict=True))
        output_padding = (pz, px, py)
        if not all(p in (0, 1) for p in output_padding):
            raise ValueError(f"cannot deconvolve grid {self.coarse_grid} to {self.out_grid} with stride 2")
        self.layout = nn.Linear(in_features, channels * math.prod(self.coarse_grid))
        self.deconv = nn.ConvTranspose3d(channels, channels, kernel_size=3, stride=2, padding=1,
                                         output_padding=output_padding)
        self.value = nn.Linear(channels, n_uvs)
        self.advantage = nn.Linear(channels, n_uvs * n_actions)

    def _cells(self, features: torch.Tensor) -> torch.Tensor:
        """(B, F) -> (B, z * x * y, channels): the deconvolved grid, one row per cell."""
        grid = torch.relu(self.layout(features)).reshape(features.shape[0], self.channels, *self.coarse_grid)
        return torch.relu(self.deconv(grid)).flatten(2).transpose(1, 2)

    def _streams(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Value (B, cells, U, 1) and advantage (B, cells, U, A): moves last, so that reductions over
        them run over contiguous memory."""
        cells = self._cells(features)
        B, n_cells = cells.shape[:2]
        value = self.value(cells).reshape(B, n_cells, self.n_uvs, 1)
        advantage = self.advantage(cells).reshape(B, n_cells, self.n_uvs, self.n_actions)
        return value, advantage

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Every UV's Q for every move: (B, F) -> (B, U, A, z, x, y)."""
        value, advantage = self._streams(features)
        q = (value + advantage - advantage.mean(dim=-1, keepdim=True)).permute(0, 2, 3, 1)
        return q.reshape(*q.shape[:3], *self.out_grid)

    def max_q(self, features: torch.Tensor) -> torch.Tensor:
        """max over moves of ``forward``: (B, F) -> (B, U, z, x, y), without building the full Q."""
        value, advantage = self._streams(features)
        best = value + advantage.amax(dim=-1, keepdim=True) - advantage.mean(dim=-1, keepdim=True)
        return best.squeeze(-1).transpose(1, 2).reshape(best.shape[0], self.n_uvs, *self.out_grid)

    def q_for_moves(self, features: torch.Tensor, moves: torch.Tensor) -> torch.Tensor:
        """Q of one move per UV: (B, F), moves (B, U) -> (B, U, z, x, y), equal to ``forward`` gathered.

        The advantage stream is linear in the cell features h, so A(a) - mean A = (w_a - mean w) . h +
        (b_a - mean b) needs only the chosen row of weights: the learner's gradient pass then costs
        one channel per UV instead of A (200 for the default scene).
        """
        cells = self._cells(features)  # (B, n_cells, channels)
        B = features.shape[0]
        weight = self.advantage.weight.reshape(self.n_uvs, self.n_actions, self.channels)
        bias = self.advantage.bias.reshape(self.n_uvs, self.n_actions)
        uv = torch.arange(self.n_uvs, device=moves.device).expand(B, self.n_uvs)
        centred_weight = weight[uv, moves] - weight.mean(dim=1)  # (B, U, channels)
        centred_bias = bias[uv, moves] - bias.mean(dim=1)  # (B, U)
        advantage = torch.einsum("buc,bnc->bun", centred_weight, cells)
        q = self.value(cells).transpose(1, 2) + advantage + centred_bias.unsqueeze(-1)
        return q.reshape(B, self.n_uvs, *self.out_grid)
