"""The acting side: a copy of the network that samples joint UV actions (Algorithm 1)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from disastervc.common.algos.config import AlgoConfig
from disastervc.common.algos.distributions import ActionLayout, RowGenerators, action_triple, sample_actions
from disastervc.common.algos.learner import check_checkpoint_format
from disastervc.common.models.network import build_model


class ActorPolicy:
    """The multi-agent policy pi_act of one actor; weights arrive with :meth:`load_weights`."""

    def __init__(self, obs_shape: Sequence[int], n_uvs: int, action_dims: Sequence[int], config: AlgoConfig,
                 device: str | torch.device = "cpu") -> None:
        self.obs_shape = tuple(int(v) for v in obs_shape)
        self.n_uvs = int(n_uvs)
        self.action_dims = action_triple(action_dims)
        self.config = config
        self.device = torch.device(device)
        self.layout = ActionLayout(self.action_dims, config.per_move_policy)
        self.model = build_model(self.obs_shape, self.n_uvs, self.action_dims, config).to(self.device).eval()
        self.model.requires_grad_(False)
        self.version = 0
        """Version of the weights in use (0: the random initial weights)."""

    def act(self, obs: np.ndarray, rng: np.random.Generator | torch.Generator | RowGenerators | None = None,
            greedy: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """obs (N, 2, Z, X, Y) float32 -> (actions int64 (N, U * 3) UV-major, joint log-prob float32 (N,)).
        ``rng``: see :func:`~disastervc.common.algos.distributions.sample_actions`."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape[1:] != self.obs_shape:
            raise ValueError(f"expected observations (N, {', '.join(map(str, self.obs_shape))}), "
                             f"got {obs.shape}")
        with torch.no_grad():
            logits = self.model(torch.from_numpy(obs).to(self.device), compute_pc=False).logits
            actions, logp = sample_actions(logits, self.layout.dims, rng, greedy=greedy)
            actions = self.layout.env_actions(actions)
        return actions.cpu().numpy(), logp.cpu().numpy().astype(np.float32)

    def value_in_reward_units(self, obs: np.ndarray) -> np.ndarray:
        """V(s) (N,) float32 of obs (N, 2, Z, X, Y) in env reward units: the value head predicts returns
        of rewards divided by the learner's return scale (and multiplied by ``reward_scale``), so it is
        multiplied back by the ``return_scale`` the weights were published with."""
        with torch.no_grad():
            value = self.model(torch.from_numpy(np.asarray(obs, dtype=np.float32)).to(self.device),
                               compute_pc=False).value
            value = value * self.model.return_scale / self.config.reward_scale
        return value.cpu().numpy().astype(np.float32)

    def load_weights(self, version: int, weights: dict[str, np.ndarray]) -> None:
        """Install published weights (:meth:`Learner.publish_weights`); wrong names or shapes raise
        ValueError and leave the current weights in place."""
        current = self.model.state_dict()
        missing = sorted(set(current) - set(weights))
        unexpected = sorted(set(weights) - set(current))
        if missing or unexpected:
            raise ValueError(f"weights do not fit this policy: missing {missing}, unexpected {unexpected}")
        for name, tensor in current.items():
            array = np.asarray(weights[name])
            if tuple(array.shape) != tuple(tensor.shape):
                raise ValueError(f"weight {name!r} has shape {array.shape}, expected {tuple(tensor.shape)}")
            if not np.issubdtype(array.dtype, np.floating):
                raise ValueError(f"weight {name!r} has dtype {array.dtype}, expected a float dtype")
        self.model.load_state_dict({name: torch.from_numpy(np.asarray(weights[name], dtype=np.float32))
                                    for name in current})
        self.version = int(version)

    @classmethod
    def from_learner_state(cls, state: dict[str, Any], device: str | torch.device = "cpu") -> ActorPolicy:
        """The acting model of a :meth:`Learner.state_dict` (a checkpoint file's ``"learner"`` entry), with
        its weight version, for evaluation."""
        check_checkpoint_format(state)
        policy = cls(state["obs_shape"], state["n_uvs"], state["action_dims"],
                     AlgoConfig.from_dict(state["config"]), device=device)
        weights = {name: tensor.detach().cpu().numpy() for name, tensor in state["model"].items()}
        policy.load_weights(int(state["counters"]["weight_version"]), weights)
        return policy
