"""Greedy evaluation of an acting policy on whole episodes, in a batch of envs."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.sim.batched import BatchedDisasterSim, FinishedEpisode
from disastervc.common.sim.scene import Scene

EVAL_METRICS = ("zeta", "sigma", "kappa", "xi", "energy_kj", "episode_return")


def run_greedy_episodes(policy: ActorPolicy, scene: Scene, episodes: int,
                        sim_params: dict[str, Any]) -> list[FinishedEpisode]:
    """``episodes`` whole episodes, one per env, with the policy's most likely actions."""
    envs = BatchedDisasterSim(scene, n_envs=episodes, copy=False, **sim_params)
    obs = envs.reset(seed=0)
    first: dict[int, FinishedEpisode] = {}
    generator = torch.Generator().manual_seed(0)
    while len(first) < episodes:
        actions, _ = policy.act(obs, generator, greedy=True)
        obs, *_, info = envs.step(actions)
        for episode in info.finished:
            first.setdefault(episode.env_index, episode)
    return [first[i] for i in range(episodes)]


def evaluate_greedy(policy: ActorPolicy, scene: Scene, episodes: int, sim_params: dict[str, Any]
                    ) -> dict[str, float]:
    """Mean final metrics (eqs 4-7, energy, return) of greedy episodes."""
    finished = run_greedy_episodes(policy, scene, episodes, sim_params)
    return {name: float(np.mean([getattr(e, name) for e in finished])) for name in EVAL_METRICS}
