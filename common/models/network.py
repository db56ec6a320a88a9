"""The attentive 3D CNN of section 4.2 (Figure 1): 3D conv -> MHRA -> 3D conv -> MHRA -> two fully
connected layers -> policy, value and pixel-control heads.

Shapes for the default (2, 10, 50, 50) observation and ``attention_grid`` (5, 5, 5): the first
convolution has kernel = stride = (2, 10, 10) and gives 5 x 5 x 5 cubes (the first MHRA attends
over these 125, and pixel control scores the same cells); the second (kernel 3, stride 2, padding
1) gives 3 x 3 x 3. The tiny scene's (2, 5, 15, 15) gets kernel (1, 3, 3) and the same grids.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import torch

from disastervc.common.models.mhra import MHRA
from disastervc.common.models.pixel_control import PixelControlHead

if TYPE_CHECKING:  # the config lives in algos, which imports this module
    from disastervc.common.algos.config import AlgoConfig
    from disastervc.common.models.ego import EgoNet
from torch import nn


class ModelOutput(NamedTuple):
    hidden: torch.Tensor
    """(B, fc_width) output of the two fully connected layers, shared by the three heads."""
    logits: torch.Tensor
    """(B, U, sum(action_dims)): per UV the polar, azimuth and distance logits side by side."""
    value: torch.Tensor
    """(B,) V(s)."""
    pc_q: torch.Tensor | None
    """(B, U, prod(action_dims), z', x', y') Q_aux per UV, per flattened move, per pixel-control cell
    (see :mod:`disastervc.common.models.pixel_control`); None without PC or when not asked for."""


def stem_stride(obs_grid: Sequence[int], attention_grid: Sequence[int]) -> tuple[int, int, int]:
    """Kernel = stride of the first convolution: ceil(obs dim / attention grid dim) per axis."""
    return tuple(max(1, math.ceil(o / a)) for o, a in zip(obs_grid, attention_grid, strict=True))  # type: ignore[return-value]


class DisasterVCNet(nn.Module):
    """Policy, value and pixel-control network of DRL-DisasterVC(3D); build it with :func:`build_model`."""

    per_move_policy = False
    """Logits are the three components side by side (B, U, sum(action_dims))."""
    return_scale: torch.Tensor

    def __init__(self, obs_shape: Sequence[int], n_uvs: int, action_dims: Sequence[int],
                 config: AlgoConfig) -> None:
        super().__init__()
        if len(obs_shape) != 4:
            raise ValueError(f"obs_shape must be (channels, Z, X, Y), got {tuple(obs_shape)}")
        if n_uvs < 1 or len(action_dims) != 3 or min(action_dims) < 1:
            raise ValueError(f"need n_uvs >= 1 and 3 action dims >= 1, got {n_uvs}, {tuple(action_dims)}")
        self.obs_shape = tuple(int(v) for v in obs_shape)
        self.n_uvs = n_uvs
        self.action_dims = tuple(int(v) for v in action_dims)
        c1, c2 = config.conv_channels
        self.pc_cell_shape = stem_stride(self.obs_shape[1:], config.attention_grid)
        cell = self.pc_cell_shape
        self.pc_grid_shape = tuple(o // s for o, s in zip(self.obs_shape[1:], cell, strict=True))
        self.coarse_grid_shape = tuple((g - 1) // 2 + 1 for g in self.pc_grid_shape)  # conv2's output
        self.conv1 = nn.Conv3d(self.obs_shape[0], c1, kernel_size=cell, stride=cell)
        self.conv2 = nn.Conv3d(c1, c2, kernel_size=3, stride=2, padding=1)
        self.mhra1 = MHRA(c1, config.heads, config.attention_head_dim) if config.use_mhra else nn.Identity()
        self.mhra2 = MHRA(c2, config.heads, config.attention_head_dim) if config.use_mhra else nn.Identity()
        self.fc = nn.Sequential(nn.Linear(c2 * math.prod(self.coarse_grid_shape), config.fc_width), nn.ReLU(),
                                nn.Linear(config.fc_width, config.fc_width), nn.ReLU())
        self.policy = nn.Linear(config.fc_width, n_uvs * sum(self.action_dims))
        self.value = nn.Linear(config.fc_width, 1)
        self.n_pc_actions = math.prod(self.action_dims)
        self.pixel_control = None
        if config.use_pc:
            self.pixel_control = PixelControlHead(config.fc_width, config.pc_channels, self.coarse_grid_shape,
                                                  self.pc_grid_shape, n_uvs, self.n_pc_actions)
        self.register_buffer("return_scale", torch.ones(()))

    def prepare(self, obs: torch.Tensor) -> torch.Tensor:
        """What :meth:`forward` reads of ``obs``: the observation itself (see EgoNet.prepare)."""
        return obs

    def forward(self, obs: torch.Tensor, compute_pc: bool = True, prepared: torch.Tensor | None = None
                ) -> ModelOutput:
        """obs (B, 2, Z, X, Y) -> :class:`ModelOutput`; ``compute_pc=False`` skips the PC head (acting);
        ``prepared`` is ignored (the 3D CNN reads the observation whole)."""
        if tuple(obs.shape[1:]) != self.obs_shape:
            raise ValueError(f"expected observations (B, {', '.join(map(str, self.obs_shape))}), "
                             f"got {tuple(obs.shape)}")
        features = self.mhra1(torch.relu(self.conv1(obs)))
        features = self.mhra2(torch.relu(self.conv2(features)))
        hidden = self.fc(features.flatten(1))
        logits = self.policy(hidden).reshape(obs.shape[0], self.n_uvs, sum(self.action_dims))
        pc_q = self.pixel_control(hidden) if compute_pc and self.pixel_control is not None else None
        return ModelOutput(hidden=hidden, logits=logits, value=self.value(hidden).squeeze(-1), pc_q=pc_q)


def build_model(obs_shape: tuple[int, ...], n_uvs: int, action_dims: tuple[int, int, int],
                config: AlgoConfig) -> DisasterVCNet | EgoNet:
    """The network of ``config.architecture`` for observations of ``obs_shape`` (2, Z, X, Y), ``n_uvs``
    UVs and per-UV ``action_dims`` (n_polar, n_azimuth, n_distance): a :class:`DisasterVCNet` or an
    :class:`~disastervc.common.models.ego.EgoNet`. Both return :class:`ModelOutput` and carry a
    ``return_scale`` buffer (what the learner divided rewards by when the weights were published)."""
    if config.architecture == "ego":
        from disastervc.common.models.ego import EgoNet  # ego builds on this module

        return EgoNet(obs_shape, n_uvs, action_dims, config)
    return DisasterVCNet(obs_shape, n_uvs, action_dims, config)
