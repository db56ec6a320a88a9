"""An egocentric network for DRL-DisasterVC(3D): each UV's policy sees the workzone from where it is.

Beyond the paper. Section 4.2's 3D CNN (:mod:`~disastervc.common.models.network`) folds 200 x 200 x 40 m
blocks into one feature vector in its first convolution, so a UV (one cube of 25,000) and the PoIs it
could reach this slot are a few numbers among thousands: behaviour cloning of a greedy script through it
reached held-out accuracies near chance. Here the same observation (2, Z, X, Y) is read per UV:

1. Where each UV is, from the binary digits of channel 0 (:func:`~disastervc.common.sim.observation.
   decode_uv_cubes`'s rule, in torch): UV u's cube is the one whose markers hold 2^-u.
2. A **local crop** of (2r + 1) x (2r + 1) cubes around the UV (r = ``ego_radius_cubes``, 5 = 100 m,
   one longest move), every height, with four channels per cube: obstacle, channel 1 (PoI data, plus the
   energy of the UVs there), the UV itself, the other UVs. The heights are stacked as channels of two
   2D convolutions (kernel 3, the second with stride 2).
3. A **global view centred on the UV**: the grid pooled over heights into ``ego_pool_cubes``-cube
   squares (100 m), with channels data, obstacle share and other UVs, cropped to a window centred on
   the UV's square that covers the whole workzone from anywhere in it, then three 2D convolutions
   (two with stride 2).
4. Per UV, the two codes and the UV's one-hot index go through one shared layer to a UV embedding; its
   policy head scores every row of the move table (``n_polar * n_azimuth * n_distance``), with the rows
   that repeat an earlier row's move masked out (:func:`~disastervc.common.sim.physics.canonical_moves`:
   105 distinct moves of 200 by default), so probability is spread over moves, not over rows.
5. The value V(s) and the pixel-control head read one joint vector made from all UV embeddings.

MHRA (eq 15) attends over the cells of the local code (after its second convolution) and of the global
view, as section 4.2.1 attends over the cubes of the 3D CNN; ``use_mhra=False`` drops both, and
``use_pc=False`` drops pixel control, so the ablation of Table 1 keeps its four variants.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the torch convention)

from disastervc.common.models.mhra import MHRA
from disastervc.common.models.network import ModelOutput, stem_stride
from disastervc.common.models.pixel_control import PixelControlHead
from disastervc.common.sim.observation import OBSTACLE_VALUE
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.physics import canonical_moves

if TYPE_CHECKING:
    from disastervc.common.algos.config import AlgoConfig

MASKED_LOGIT = -1e4
"""Logit of a move-table row that repeats an earlier row's move: exp() of it is 0 in float32, and
0 * MASKED_LOGIT is 0, so log-probabilities and entropies stay finite."""

LOCAL_CHANNELS = 4  # obstacle, channel 1, this UV, the other UVs
GLOBAL_CHANNELS = 3  # channel 1 summed over heights, obstacle share, other UVs


def canonical_row_mask(action_dims: Sequence[int]) -> torch.Tensor:
    """(A,) bool: True for the move-table rows that are the first of their move."""
    n_polar, n_azimuth, n_distance = (int(v) for v in action_dims)
    canonical = canonical_moves(SimParams(n_polar=n_polar, n_azimuth=n_azimuth, n_distance=n_distance))
    return torch.from_numpy(canonical == np.arange(canonical.size))


def uv_cube_coordinates(obs: torch.Tensor, n_uvs: int, columns: torch.Tensor | None = None) -> torch.Tensor:
    """(B, U, 3) int64 (z, x, y) cube of every UV, read from channel 0's markers (UV u adds 2^-u).

    First per column (x, y): channel 0 summed over the heights is 2.0 per obstacle cube plus the
    markers of the UVs in the column (< 2), so its remainder modulo 2 names the UVs there (exact in
    float32 while twice the obstacle count and the markers fit its 24-bit significand: up to 19 UVs
    under the paper's 10 heights); then the height within the UV's column. ``columns`` is
    ``obs[:, 0].sum(dim=1)`` where the caller has it. A UV whose marker is nowhere (impossible for an
    observation of the env) reads as cube (0, 0, 0)."""
    B, _, Z, X, Y = obs.shape
    columns = obs[:, 0].sum(dim=1) if columns is None else columns
    flat = torch.remainder(columns, OBSTACLE_VALUE).reshape(B, X * Y)
    rows, cells = flat.nonzero(as_tuple=True)
    digits = uv_digits(flat[rows, cells], n_uvs)  # (K, U)
    cell = torch.zeros((B, n_uvs), dtype=torch.int64, device=obs.device)
    hit_rows, hit_uvs = digits.nonzero(as_tuple=True)
    cell[rows[hit_rows], hit_uvs] = cells[hit_rows]
    x, y = cell // Y, cell % Y
    batch = torch.arange(B, device=obs.device)[:, None]
    column = obs[:, 0].permute(0, 2, 3, 1)[batch, x, y]  # (B, U, Z) channel 0 up each UV's column
    own = uv_digits(column, n_uvs).diagonal(dim1=1, dim2=-1)  # (B, Z, U): UV u's digit at each height
    z = own.to(torch.int64).argmax(dim=1)
    return torch.stack([z, x, y], dim=-1)


def uv_digits(channel0: torch.Tensor, n_uvs: int) -> torch.Tensor:
    """(..., U) bool: which UVs' markers a channel-0 value (...) holds (the binary digits 2^-u)."""
    uv_part = channel0 - OBSTACLE_VALUE * (channel0 >= OBSTACLE_VALUE).to(channel0.dtype)
    scales = 2.0 ** torch.arange(n_uvs, device=channel0.device, dtype=channel0.dtype)
    return torch.remainder(torch.floor(uv_part.unsqueeze(-1) * scales), 2.0) > 0


def crop_around(maps: torch.Tensor, centre_x: torch.Tensor, centre_y: torch.Tensor, radius: int) -> torch.Tensor:
    """Windows of (2 radius + 1)^2 cells centred on each (x, y), zero outside the map.

    maps (B, C, X, Y), shared by the U centres; centre_x, centre_y (B, U) int64. Returns (B, U, C, W, W).
    Indices are clamped into the map and the cells beyond it zeroed, instead of padding (a copy of the
    whole map)."""
    X, Y = maps.shape[-2:]
    offsets = torch.arange(-radius, radius + 1, device=maps.device)
    ix = centre_x[..., None] + offsets  # (B, U, W)
    iy = centre_y[..., None] + offsets
    inside = ((ix >= 0) & (ix < X))[:, :, :, None] & ((iy >= 0) & (iy < Y))[:, :, None, :]  # (B, U, W, W)
    rows = torch.arange(centre_x.shape[0], device=maps.device)[:, None, None, None]
    windows = maps.permute(0, 2, 3, 1)[rows, ix.clamp(0, X - 1)[:, :, :, None], iy.clamp(0, Y - 1)[:, :, None, :]]
    windows = windows * inside.unsqueeze(-1).to(maps.dtype)  # (B, U, W, W, C)
    return windows.permute(0, 1, 4, 2, 3)


class _Encoder(nn.Module):
    """A 2D convolution, ``strided`` more with stride 2 (halving the map each), optional MHRA over the
    cells of the last map, and a linear layer."""

    def __init__(self, in_channels: int, channels: int, width: int, strided: int, out_features: int,
                 config: AlgoConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(in_channels, channels, kernel_size=3, padding=1), nn.ReLU()]
        cells = width
        for _ in range(strided):
            layers += [nn.Conv2d(channels, channels, kernel_size=3, stride=2, padding=1), nn.ReLU()]
            cells = (cells - 1) // 2 + 1
        self.convs = nn.Sequential(*layers)
        self.mhra = MHRA(channels, config.heads, config.attention_head_dim) if config.use_mhra else None
        self.fc = nn.Linear(channels * cells * cells, out_features)

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        features = self.convs(maps)
        if self.mhra is not None:
            features = self.mhra(features.unsqueeze(2)).squeeze(2)  # cells as a one-deep 3D grid
        return torch.relu(self.fc(features.flatten(1)))


class EgoNet(nn.Module):
    """Per-UV egocentric policy, joint value and pixel control; see the module docstring."""

    per_move_policy = True
    """Logits score move-table rows (B, U, A), not the three components side by side."""
    move_mask: torch.Tensor
    uv_one_hot: torch.Tensor
    return_scale: torch.Tensor

    def __init__(self, obs_shape: Sequence[int], n_uvs: int, action_dims: Sequence[int],
                 config: AlgoConfig) -> None:
        super().__init__()
        if len(obs_shape) != 4 or obs_shape[0] != 2:
            raise ValueError(f"obs_shape must be (2, Z, X, Y), got {tuple(obs_shape)}")
        if n_uvs < 1 or len(action_dims) != 3 or min(action_dims) < 1:
            raise ValueError(f"need n_uvs >= 1 and 3 action dims >= 1, got {n_uvs}, {tuple(action_dims)}")
        self.obs_shape = tuple(int(v) for v in obs_shape)
        self.n_uvs = int(n_uvs)
        self.action_dims = tuple(int(v) for v in action_dims)
        self.n_moves = math.prod(self.action_dims)
        z_cubes, x_cubes, y_cubes = self.obs_shape[1:]
        self.radius = config.ego_radius_cubes
        self.pool = config.ego_pool_cubes
        coarse = (math.ceil(x_cubes / self.pool), math.ceil(y_cubes / self.pool))
        self.global_radius = max(coarse) - 1  # the window reaches every square from any square
        width = config.fc_width
        local_width, global_width = 2 * self.radius + 1, 2 * self.global_radius + 1
        global_channels, local_channels = config.ego_channels
        # 11 x 11 local cells -> 6 x 6; 19 x 19 global squares (city-earthquake) -> 5 x 5: attention is
        # quadratic in cells, and over 100 cells it cost more than the rest of the network
        self.local = _Encoder(LOCAL_CHANNELS * z_cubes, local_channels, local_width, 1, width, config)
        self.globe = _Encoder(GLOBAL_CHANNELS, global_channels, global_width, 2, width // 2, config)
        self.embed = nn.Linear(width + width // 2 + self.n_uvs, width)
        self.policy = nn.Linear(width, self.n_moves)
        self.register_buffer("move_mask", torch.where(canonical_row_mask(self.action_dims), 0.0, MASKED_LOGIT),
                             persistent=False)
        self.joint = nn.Linear(self.n_uvs * width, width)
        self.value = nn.Linear(width, 1)
        self.register_buffer("uv_one_hot", torch.eye(self.n_uvs), persistent=False)
        self.pc_cell_shape = stem_stride(self.obs_shape[1:], config.attention_grid)
        self.pc_grid_shape = tuple(o // s for o, s in zip(self.obs_shape[1:], self.pc_cell_shape, strict=True))
        self.pixel_control = None
        if config.use_pc:
            coarse_grid = tuple((g - 1) // 2 + 1 for g in self.pc_grid_shape)
            self.pixel_control = PixelControlHead(width, config.pc_channels, coarse_grid, self.pc_grid_shape,
                                                  self.n_uvs, self.n_moves)
        self.register_buffer("return_scale", torch.ones(()))

    @torch.no_grad()
    def prepare(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What :meth:`forward` reads of ``obs``, without parameters: a learner computes it once for the
        online and the target network."""
        if tuple(obs.shape[1:]) != self.obs_shape:
            raise ValueError(f"expected observations (B, {', '.join(map(str, self.obs_shape))}), "
                             f"got {tuple(obs.shape)}")
        return self._views(obs)

    def _views(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Local crops (B * U, 4 Z, W, W) and global windows (B * U, 3, G, G) of every UV.

        The local channels are computed on the crops (a few hundred cubes per UV), not on the grid."""
        B, _, Z, X, Y = obs.shape
        U = self.n_uvs
        columns = obs.sum(dim=2)  # (B, 2, X, Y): both channels summed over the heights
        obstacle_cubes = torch.floor(columns[:, 0] / OBSTACLE_VALUE)  # per column; the markers add < 2
        cubes = uv_cube_coordinates(obs, U, columns[:, 0])
        x, y = cubes[..., 1], cubes[..., 2]
        crops = crop_around(obs.reshape(B, 2 * Z, X, Y), x, y, self.radius)  # (B, U, 2 Z, W, W)
        channel0, channel1 = crops[:, :, :Z], crops[:, :, Z:]
        obstacle = (channel0 >= OBSTACLE_VALUE).to(obs.dtype)
        digits = uv_digits(channel0, U)  # (B, U, Z, W, W, U)
        itself = digits.diagonal(dim1=1, dim2=-1).movedim(-1, 1)  # crop of UV u, digit u
        others = (digits.sum(dim=-1) - itself.to(torch.int64)) > 0
        local = torch.cat([obstacle, channel1, itself.to(obs.dtype), others.to(obs.dtype)], dim=2)
        # global: squares of pool x pool cubes, summed over heights, centred on the UV's square
        squares = F.avg_pool2d(torch.stack([columns[:, 1], obstacle_cubes / Z], dim=1), self.pool, ceil_mode=True,
                               divisor_override=1)  # sums over each square
        square_x, square_y = x // self.pool, y // self.pool
        uvs = torch.zeros((B, 1, *squares.shape[2:]), dtype=obs.dtype, device=obs.device)
        rows = torch.arange(B, device=obs.device)[:, None].expand(B, U)
        uvs.index_put_((rows, torch.zeros_like(rows), square_x, square_y), torch.ones_like(square_x, dtype=obs.dtype),
                       accumulate=True)  # UVs per square
        globe = crop_around(torch.cat([squares, uvs], dim=1), square_x, square_y, self.global_radius)
        centre = self.global_radius
        globe[:, :, 2, centre, centre] -= 1.0  # the UV itself is not another UV
        return local.flatten(0, 1), globe.flatten(0, 1)

    def forward(self, obs: torch.Tensor, compute_pc: bool = True,
                prepared: tuple[torch.Tensor, torch.Tensor] | None = None) -> ModelOutput:
        """obs (B, 2, Z, X, Y) -> :class:`ModelOutput` with per-move logits (B, U, A); ``prepared`` is
        :meth:`prepare` of the same ``obs`` where the caller has it."""
        local, globe = self.prepare(obs) if prepared is None else prepared
        B, U = obs.shape[0], self.n_uvs
        codes = torch.cat([self.local(local), self.globe(globe), self.uv_one_hot.repeat(B, 1)], dim=1)
        embedding = torch.relu(self.embed(codes))  # (B * U, width)
        logits = (self.policy(embedding) + self.move_mask).reshape(B, U, self.n_moves)
        hidden = torch.relu(self.joint(embedding.reshape(B, U * embedding.shape[1])))
        pc_q = self.pixel_control(hidden) if compute_pc and self.pixel_control is not None else None
        return ModelOutput(hidden=hidden, logits=logits, value=self.value(hidden).squeeze(-1), pc_q=pc_q)
