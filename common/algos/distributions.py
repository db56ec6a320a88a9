"""The factorised multi-agent policy of section 4.1.1: one categorical per UV per action component.

Logits have shape (N, U, sum(action_dims)): for each UV the polar, azimuth and distance logits
side by side. Actions are (N, U * 3) UV-major index triples, the env's layout. The joint
probability is the product over UVs and components, so the joint log-probability and the joint
entropy (eq 14) are sums.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F  # noqa: N812 (the torch convention)


def component_log_probs(logits: torch.Tensor, action_dims: Sequence[int]) -> list[torch.Tensor]:
    """Per component c a (N, U, action_dims[c]) log-softmax."""
    if logits.shape[-1] != sum(action_dims):
        raise ValueError(f"logits end with {logits.shape[-1]} entries, expected sum{tuple(action_dims)}")
    return [F.log_softmax(part, dim=-1) for part in torch.split(logits, list(action_dims), dim=-1)]


def joint_log_prob(logits: torch.Tensor, actions: torch.Tensor, action_dims: Sequence[int]) -> torch.Tensor:
    """log pi(a | s) summed over UVs and components: logits (N, U, sum dims), actions (N, U * 3) -> (N,)."""
    n_uvs = logits.shape[-2]
    triples = actions.reshape(*actions.shape[:-1], n_uvs, len(action_dims))
    total = torch.zeros(logits.shape[:-2], dtype=logits.dtype, device=logits.device)
    for c, log_probs in enumerate(component_log_probs(logits, action_dims)):
        total = total + log_probs.gather(-1, triples[..., c:c + 1]).squeeze(-1).sum(-1)
    return total


def joint_entropy(logits: torch.Tensor, action_dims: Sequence[int]) -> torch.Tensor:
    """Entropy of the joint policy, eq 14, summed over UVs and components: (N, U, sum dims) -> (N,)."""
    total = torch.zeros(logits.shape[:-2], dtype=logits.dtype, device=logits.device)
    for log_probs in component_log_probs(logits, action_dims):
        total = total - (log_probs.exp() * log_probs).sum(-1).sum(-1)
    return total


RowGenerators = Sequence[torch.Generator]
"""One torch Generator per row of a batch: row i draws what a batch of one with generator i would."""


def sample_actions(logits: torch.Tensor, action_dims: Sequence[int],
                   rng: np.random.Generator | torch.Generator | RowGenerators | None, greedy: bool = False
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw one action per row: (N, U * 3) int64 indices and their joint log-prob (N,).

    Inverse-CDF sampling from uniforms drawn by ``rng`` (a numpy Generator or a torch Generator on
    the logits' device), so a seeded actor is reproducible; or by one torch Generator per row, so that
    episodes evaluated together draw exactly what each would alone. ``greedy`` takes each component's
    mode.
    """
    n_rows, n_uvs = logits.shape[0], logits.shape[1]
    picks, picked_log_probs = [], []
    for log_probs in component_log_probs(logits, action_dims):
        if greedy:
            picks.append(log_probs.argmax(-1))
            picked_log_probs.append(log_probs.gather(-1, picks[-1].unsqueeze(-1)).squeeze(-1))
            continue
        if isinstance(rng, np.random.Generator):
            uniform = torch.from_numpy(rng.random((n_rows, n_uvs, 1))).to(logits.device, logits.dtype)
        elif isinstance(rng, Sequence):
            if len(rng) != n_rows:
                raise ValueError(f"one generator per row: got {len(rng)} for {n_rows} rows")
            uniform = torch.cat([torch.rand((1, n_uvs, 1), generator=g, device=logits.device, dtype=logits.dtype)
                                 for g in rng])
        else:
            uniform = torch.rand((n_rows, n_uvs, 1), generator=rng, device=logits.device, dtype=logits.dtype)
        cdf = log_probs.exp().cumsum(-1)
        index = (cdf < uniform).sum(-1).clamp(max=log_probs.shape[-1] - 1)  # rounding can leave cdf[-1] < u
        picks.append(index)
        picked_log_probs.append(log_probs.gather(-1, index.unsqueeze(-1)).squeeze(-1))
    actions = torch.stack(picks, dim=-1).reshape(n_rows, n_uvs * len(action_dims)).to(torch.int64)
    # the joint log-prob of what was drawn, from the log-softmax already at hand (= joint_log_prob)
    return actions, torch.stack(picked_log_probs, dim=-1).sum(dim=(-1, -2))


def action_triple(action_dims: Sequence[int]) -> tuple[int, int, int]:
    """(n_polar, n_azimuth, n_distance) as ints; anything but three of them is a ValueError."""
    dims = tuple(int(v) for v in action_dims)
    if len(dims) != 3:
        raise ValueError(f"action_dims must be (n_polar, n_azimuth, n_distance), got {tuple(action_dims)}")
    return dims[0], dims[1], dims[2]


@dataclass(frozen=True)
class ActionLayout:
    """How a policy's categorical components map onto the env's per-UV (polar, azimuth, distance) triples.

    Factorised (the paper's): the components are the triple itself, dims (n_polar, n_azimuth,
    n_distance). Per move (``per_move``): one categorical per UV over the move-table rows,
    dims (n_polar * n_azimuth * n_distance,), whose index is :func:`flat_move_index` of the triple.
    The functions above take the policy's actions and ``dims``; the env and the wire keep triples."""

    env_dims: tuple[int, int, int]
    per_move: bool

    @property
    def dims(self) -> tuple[int, ...]:
        return (math.prod(self.env_dims),) if self.per_move else self.env_dims

    def policy_actions(self, env_actions: torch.Tensor, n_uvs: int) -> torch.Tensor:
        """(..., U * 3) env triples -> (..., U * len(dims)) the policy's component indices."""
        return flat_move_index(env_actions, n_uvs, self.env_dims) if self.per_move else env_actions

    def env_actions(self, policy_actions: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`policy_actions`: (..., U * len(dims)) -> (..., U * 3) int64."""
        if not self.per_move:
            return policy_actions
        triples = []
        rest = policy_actions
        for size in reversed(self.env_dims):
            triples.append(rest % size)
            rest = torch.div(rest, size, rounding_mode="floor")
        return torch.stack(triples[::-1], dim=-1).reshape(*policy_actions.shape[:-1], -1).to(torch.int64)


def flat_move_index(actions: torch.Tensor, n_uvs: int, action_dims: Sequence[int]) -> torch.Tensor:
    """Per-UV flattened move index (polar * n_azimuth + azimuth) * n_distance + distance, the env's
    move-table row: (..., U * 3) -> (..., U). Indexes the pixel-control head's actions."""
    triples = actions.reshape(*actions.shape[:-1], n_uvs, len(action_dims))
    index = torch.zeros(triples.shape[:-1], dtype=torch.int64, device=actions.device)
    for c, size in enumerate(action_dims):
        index = index * size + triples[..., c]
    return index
