"""Evaluation of an acting policy on whole episodes, in a batch of envs.

Sampled by default. The policy is a product of independent categoricals per UV and component
(section 4.1.1), and its argmax can be a joint action the policy almost never takes: a distance
component at (0.3, 0.175, 0.175, 0.175, 0.175) puts 70% on flying, yet its mode hovers. On the tiny
scene a trained CA2C policy collected zeta 0.72 when sampled and 0.42 when greedy; a DRL-DisasterVC
policy 0.6 against 0.08 (hover over the start). So the trainer scores the policy it trained, a
stochastic one, by sampling from it with a fixed seed (reproducible: the same weights, seed and
episodes give the same numbers). ``greedy=True`` keeps the argmax.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.sim.batched import BatchedDisasterSim, FinishedEpisode
from disastervc.common.sim.scene import Scene

EVAL_METRICS = ("zeta", "sigma", "kappa", "xi", "energy_kj", "episode_return")


def run_episodes(policy: ActorPolicy, scene: Scene, episodes: int, sim_params: dict[str, Any],
                 greedy: bool = False, seed: int = 0) -> list[FinishedEpisode]:
    """``episodes`` whole episodes, one per env, with actions sampled from the policy by a torch
    generator seeded with ``seed`` (or its most likely actions, with ``greedy``)."""
    envs = BatchedDisasterSim(scene, n_envs=episodes, copy=False, **sim_params)
    obs = envs.reset(seed=seed)
    first: dict[int, FinishedEpisode] = {}
    generator = torch.Generator().manual_seed(seed)
    while len(first) < episodes:
        actions, _ = policy.act(obs, generator, greedy=greedy)
        obs, *_, info = envs.step(actions)
        for episode in info.finished:
            first.setdefault(episode.env_index, episode)
    return [first[i] for i in range(episodes)]


def evaluate_policy(policy: ActorPolicy, scene: Scene, episodes: int, sim_params: dict[str, Any],
                    greedy: bool = False, seed: int = 0) -> dict[str, float]:
    """Mean final metrics (eqs 4-7, energy, return) of :func:`run_episodes`."""
    finished = run_episodes(policy, scene, episodes, sim_params, greedy=greedy, seed=seed)
    return {name: float(np.mean([getattr(e, name) for e in finished])) for name in EVAL_METRICS}
